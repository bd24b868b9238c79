"""The NMPC's SQP on HPIPM called directly (:mod:`.hpipm`) on its OCP stage layout: the real-time
default. The soft state constraints are HPIPM's own slacks with L1 weights; a QP none of whose
inequalities is active is answered without HPIPM, by an exact Riccati solve of its equality part
(:meth:`OcpSqp._shortcut`); every answer is re-checked by a compiled Function from the QP's data."""

from __future__ import annotations

import math
import time

import numpy as np

from toolkit.buffers import bind
from toolkit.laws.nmpc import hpipm
from toolkit.laws.nmpc.problem import BOXED, CHECK_INPUTS, F_Z, LQ_INPUTS, N_INPUT_ROWS, NmpcProblem
from toolkit.laws.nmpc.sqp import CHECK_TOL, SqpSolver
from toolkit.model.layouts import DESIGN

# HPIPM (mode, tolerance on its four residuals, iteration limit): tight (converged reference,
# first step) and real-time. SPEED hit its iteration limit on 200 of 6,000 steps of Case 3 near
# the wall (soft constraints active), ROBUST on none: a real-time QP that fails is solved again
# with the tight settings. 1e-10, not 1e-8: at 1e-8 the soft and hard real-time inputs differed by
# up to 1e-5 N at seeded states.
QP_SETTINGS = {True: (hpipm.Mode.ROBUST, 1e-10, 100), False: (hpipm.Mode.SPEED, 1e-10, 30)}
# The warm start, both QPs: hot start (3: the last answer's primal and dual guess and the slacks t
# HPIPM's solution holds, each multiplier and slack floored at QP_HOT_START_FLOOR). Warm start 2
# lifts every multiplier and slack to >= 0.1 (HPIPM's fixed threshold), which costs a second
# interior-point iteration on almost every step: on 30 s of Case 1 (multibody plant) the real-time
# QP took 1 iteration on 5,922 of 5,999 steps hot (mean 1.01) against 2 or more on all of them at
# level 2 (mean 2.10), Case 2 1.04 against 2.15, Case 3 1.01 against 2.17, and no more QPs failed
# (none on Cases 1-3; 13 against 16 on Case 3 in the tight box). Floors of 1e-6 and 1e-4 gave
# means of 1.16 and 1.62 on Case 1. Both answers pass the same re-check: along Case 3 every
# real-time QP solved both ways from one guess gave inputs equal to 2e-7 N (median 5e-16). A QP
# whose hot start fails is solved again cold (the tight QP; the real-time one falls back to the
# tight QP as before). docs/nmpc-speed.md has the measurements.
QP_WARM_START = 3
QP_HOT_START_FLOOR = 1e-9  # HPIPM's lam0_min and t0_min (its own default, set here so it is stated)
# Before HPIPM, every QP is first solved without its inequalities (OcpSqp._shortcut): on 30 s of
# Cases 1, 2 and 3 (multibody plant) 99.2 %, 97.2 % and 99.2 % of the real-time QPs have no active
# inequality and are answered so, without an interior-point iteration; the answers differ from
# HPIPM's by what its leftover multipliers (mu > 0) move, 2.4e-7 at most (docs/nmpc-speed.md).
# False: HPIPM on every QP (as before; the tests of HPIPM's own hot start use it).
QP_LQ_SHORTCUT = True
QP_GUARD_BYTES = 0  # > 0: guard bytes around HPIPM's blocks (tests check HPIPM writes only its own memory)


def _stage_offsets(sizes) -> list[int]:
    return hpipm.offsets(sizes)


class OcpSqp(SqpSolver):
    """The SQP on HPIPM's OCP QP (delta form: the QP's variables are dw = w_new - w).

    Stages k = 0..N: stage 0 has no state (x_0 is the measurement, dx_0 = 0) and input dF_0;
    stages 1..N-1 have dx_k, dF_k; stage N has dx_N. Boxes: F_z >= F_z,min (k < N), the five
    :data:`BOXED` states (k >= 1: hard, or soft with HPIPM's slacks and L1 weight
    ``soft_weight`` on each side, no quadratic term); general rows D_k dF_k <= ug_k (thrust and tilt,
    one-sided: their lower bounds are masked out). The compiled ``ocp_data`` Function writes A, B,
    b, D, ug straight into the arrays HPIPM reads; the solution lands in ``dw`` in w's own order.
    """

    def __init__(self, problem: NmpcProblem, real_time: bool):
        super().__init__(problem, real_time)
        pb = problem
        N, nx, nu, nb = pb.N, DESIGN.size, 3, BOXED.size
        ng = N_INPUT_ROWS
        self.w = np.zeros(pb.nw)
        self.dw = np.zeros(pb.nw)
        self.grad = np.zeros(pb.nw)
        self._p = pb.p.copy()
        # HPIPM's dimensions per stage
        self.nx = [0] + [nx] * N
        self.nu = [nu] * N + [0]
        self.nbx = [0] + [nb] * N
        self.nbu = [1] * N + [0]
        self.ng = [ng] * N + [0]
        self.ns = ([0] + [nb] * N) if pb.soft else [0] * (N + 1)
        nbk = [self.nbx[k] + self.nbu[k] for k in range(N + 1)]
        # QP data written by the compiled Function (stage blocks, column-major)
        self.A = np.zeros(nx * nx * (N - 1))
        self.B = np.zeros(nx * nu * N)
        self.b = np.zeros(nx * N)
        self.D = np.zeros(ng * nu * N)
        self.ug = np.zeros(ng * N)
        self._keep: list = []  # the CasADi buffers behind the bound calls
        self._lin = bind(pb.ocp_data, [self.w, self._p], [self.A, self.B, self.b, self.D, self.ug], self._keep)
        # constant data: the cost's stage blocks (H is block diagonal), zero cross terms and C
        Hd = pb.H_dense
        self.Q = np.concatenate([Hd[np.ix_(pb.ix[k], pb.ix[k])].ravel(order="F") for k in range(1, N + 1)])
        self.R = np.concatenate([Hd[np.ix_(pb.iu[k], pb.iu[k])].ravel(order="F") for k in range(N)])
        self.S = np.zeros(nu * nx * N)
        self.C = np.zeros(ng * nx * N)
        self.lg = np.zeros(ng * N)
        # bounds (delta form): updated at each linearisation
        self.lbx, self.ubx = np.zeros(nb * N), np.zeros(nb * N)
        self.lbxv, self.ubxv = self.lbx.reshape(N, nb), self.ubx.reshape(N, nb)
        self.lbu, self.ubu = np.zeros(N), np.zeros(N)
        self.idxbx = np.tile(np.arange(nb, dtype=np.int32), N)
        self.idxbu = np.full(N, F_Z, dtype=np.int32)
        # soft constraints: every boxed state of stages 1..N; in [bu; bx; g] order they sit after
        # the one input box (k < N) or first (k = N)
        self.Z = np.zeros(nb * N)
        self.z = np.full(nb * N, pb.soft_weight)
        self.idxs = np.concatenate([np.arange(nb, dtype=np.int32) + self.nbu[k] for k in range(1, N + 1)])
        rev = [np.full(nbk[k] + self.ng[k], -1, dtype=np.int32) for k in range(N + 1)]
        for k in range(1, N + 1) if pb.soft else ():
            rev[k][self.nbu[k]:self.nbu[k] + nb] = np.arange(nb)
        self.idxs_rev = np.concatenate(rev)
        self.slack_lb = np.zeros(nb * N)
        # solution
        self.sl, self.su = np.zeros(nb * N), np.zeros(nb * N)
        self.slv, self.suv = self.sl.reshape(N, nb), self.su.reshape(N, nb)
        self.pi = np.zeros(nx * N)
        self.lam_lb, self.lam_ub = np.zeros(sum(nbk)), np.zeros(sum(nbk))
        self.lam_lg, self.lam_ug = np.zeros(ng * N), np.zeros(ng * N)
        self.lam_ls, self.lam_us = np.zeros(nb * N), np.zeros(nb * N)
        self._lam_b_off = np.array(_stage_offsets(nbk))
        # index arrays into the box multipliers: F_z of stages 0..N-1, the boxed states of 1..N
        self._iFz = self._lam_b_off[:N]
        self._iY = np.array([self._lam_b_off[k] + self.nbu[k] + j for k in range(1, N + 1) for j in range(nb)]).reshape(N, nb)

        sx = lambda size, first=0: [0] * first + _stage_offsets([size] * (N + 1 - first))  # noqa: E731
        per_stage = {  # field -> (array, stage offsets)
            "A": (self.A, [0, 0] + [nx * nx * k for k in range(1, N)]),
            "B": (self.B, sx(nx * nu)), "b": (self.b, sx(nx)),
            "Q": (self.Q, [0] + sx(nx * nx)[:N]), "S": (self.S, [0] + sx(nu * nx)[:N]), "R": (self.R, sx(nu * nu)),
            "q": (self.grad, [0] + [int(pb.ix[k][0]) for k in range(1, N + 1)]),
            "r": (self.grad, [int(pb.iu[k][0]) for k in range(N)] + [0]),
            "idxbx": (self.idxbx, [0] + sx(nb)[:N]), "lbx": (self.lbx, [0] + sx(nb)[:N]), "ubx": (self.ubx, [0] + sx(nb)[:N]),
            "idxbu": (self.idxbu, sx(1)), "lbu": (self.lbu, sx(1)), "ubu": (self.ubu, sx(1)),
            "C": (self.C, [0] + sx(ng * nx)[:N]), "D": (self.D, sx(ng * nu)), "lg": (self.lg, sx(ng)), "ug": (self.ug, sx(ng)),
            "u": (self.dw, [int(pb.iu[k][0]) for k in range(N)] + [0]),
            "x": (self.dw, [0] + [int(pb.ix[k][0]) for k in range(1, N + 1)]),
            "pi": (self.pi, sx(nx)), "lam_lb": (self.lam_lb, list(self._lam_b_off)), "lam_ub": (self.lam_ub, list(self._lam_b_off)),
            "lam_lg": (self.lam_lg, sx(ng)), "lam_ug": (self.lam_ug, sx(ng)),
            "sl": (self.sl, [0] + sx(nb)[:N]), "su": (self.su, [0] + sx(nb)[:N]),
            "lam_ls": (self.lam_ls, [0] + sx(nb)[:N]), "lam_us": (self.lam_us, [0] + sx(nb)[:N]),
            "idxs_rev": (self.idxs_rev, _stage_offsets([nbk[k] + self.ng[k] for k in range(N + 1)])),
        }
        if pb.soft:
            soft_off = [0] + sx(nb)[:N]
            per_stage.update({"Zl": (self.Z, soft_off), "Zu": (self.Z, soft_off), "zl": (self.z, soft_off),
                              "zu": (self.z, soft_off), "idxs": (self.idxs, soft_off),
                              "lls": (self.slack_lb, soft_off), "lus": (self.slack_lb, soft_off)})
        self.per_stage = per_stage
        # the re-check of every answer (compiled, outside the solver): at dw (the QP) and at dw = 0 (the NLP)
        self._qp_res, self._nlp_res, self._no_step = np.zeros(2), np.zeros(2), np.zeros(pb.nw)
        data = {"A": self.A, "B": self.B, "b": self.b, "D": self.D, "ug": self.ug, "lbx": self.lbx, "ubx": self.ubx,
                "lbu": self.lbu, "sl": self.sl, "su": self.su, "Q": self.Q, "R": self.R, "grad": self.grad, "pi": self.pi,
                "lam_lb": self.lam_lb, "lam_ub": self.lam_ub, "lam_lg": self.lam_lg, "lam_ug": self.lam_ug}
        self._check_qp = bind(pb.qp_check, [{**data, "dw": self.dw}[k] for k in CHECK_INPUTS], [self._qp_res[:1], self._qp_res[1:]], self._keep)
        self._check_nlp = bind(pb.qp_check, [{**data, "dw": self._no_step}[k] for k in CHECK_INPUTS], [self._nlp_res[:1], self._nlp_res[1:]], self._keep)
        self._warm = False  # the next QP starts from the last one's answer
        # one HPIPM solution for both QPs: a warm start reads the constraints' slacks t from it,
        # which set_solution() does not write, so they must be the last QP's (whichever solved it)
        self.tight = self._qp(per_stage, *QP_SETTINGS[True])
        self.fast = self._qp(per_stage, *QP_SETTINGS[False], solution=self.tight) if real_time else self.tight
        # the LQ shortcut: the QP without its inequalities, solved exactly (compiled Riccati
        # recursion); it writes its answer into dw, its dynamics' multipliers and every
        # inequality's margin t (F_z, input rows, box lower and upper sides) aside
        self._lq_pi, self._lq_t, self._lq_margin = np.zeros(nx * N), np.zeros(N * (1 + ng + 2 * nb)), np.zeros(1)
        lq_in = {"A": self.A, "B": self.B, "b": self.b, "Q": self.Q, "R": self.R, "grad": self.grad, "D": self.D,
                 "ug": self.ug, "lbu": self.lbu, "lbx": self.lbx, "ubx": self.ubx}
        self._lq = bind(pb.lq, [lq_in[k] for k in LQ_INPUTS], [self.dw, self._lq_pi, self._lq_t, self._lq_margin], self._keep)
        # where those margins go in HPIPM's slacks t (per stage [lb, lg, ub, ug, ls, us]; the
        # masked sides, lg and F_z's ub, are left as HPIPM holds them): a hot start after a
        # shortcut step starts from this step's t, as after a step HPIPM solved
        self._t_hpipm, t0 = self.tight.solution_vector("t")
        self._t_dst = np.concatenate([
            t0[:N],  # F_z >= lbu: the first lower box of stages 0..N-1
            [t0[k] + 2 * nbk[k] + ng + i for k in range(N) for i in range(ng)],  # D dF <= ug
            [t0[k] + self.nbu[k] + j for k in range(1, N + 1) for j in range(nb)],  # lbx <= y
            [t0[k] + nbk[k] + self.ng[k] + self.nbu[k] + j for k in range(1, N + 1) for j in range(nb)]])  # y <= ubx
        # the slacks' own bounds sl, su >= 0 (soft): active at sl = su = 0, t = 0
        self._t_slack = np.array([t0[k] + 2 * (nbk[k] + self.ng[k]) + j for k in range(1, N + 1) for j in range(2 * self.ns[k])],
                                 dtype=np.intp)
        self._lq_duals = False  # the multiplier arrays hold a shortcut's (zero inequality multipliers)

    def _qp(self, per_stage: dict, mode: hpipm.Mode, tol: float, iter_max: int, solution: hpipm.OcpQp | None = None) -> hpipm.OcpQp:
        N = self.problem.N
        # var_init_scheme 1: HPIPM's initial point tailored to soft constraints (5 iterations instead
        # of 15 on Case 1's first steps, cold); the absolute formulation (SPEED_ABS) stalls with slacks
        qp = hpipm.OcpQp(self.nx, self.nu, self.nbx, self.nbu, self.ng, self.ns, mode, tol, iter_max,
                         options={"var_init_scheme": 1, "lam0_min": QP_HOT_START_FLOOR, "t0_min": QP_HOT_START_FLOOR},
                         solution=solution, guard=QP_GUARD_BYTES)
        for field, (arr, off) in per_stage.items():
            qp.bind(field, arr, off)
        for k in range(N):  # one-sided: thrust and tilt rows have no lower bound, F_z no upper one
            qp.set_mask("lg", k, np.zeros(N_INPUT_ROWS))
            qp.set_mask("ubu", k, np.zeros(1))
        return qp

    # -- the backend ---------------------------------------------------------------------------

    def linearise(self) -> None:
        """QP data at self.w: the stage blocks (compiled), the cost gradient and the bounds."""
        pb = self.problem
        t0 = time.perf_counter()
        self._lin()
        pb.gradient(self.w, self.grad)
        Y = self.w[pb.ix[1:, :BOXED.size]]
        np.subtract(pb.node_lo, Y, out=self.lbxv)
        np.subtract(pb.node_hi, Y, out=self.ubxv)
        np.subtract(pb.F_z_min, self.w[pb.iu[:, F_Z]], out=self.lbu)
        self._tick("linearise", t0)

    def step(self, tight: bool) -> bool:
        """Solve the QP (first without its inequalities: :meth:`_shortcut`; then HPIPM: the fast
        configuration on the real-time path, and the tight one again, cold, if that fails; the
        tight one hot-started and failing: the tight one cold) and take the step; False if no
        answer passed the re-check."""
        if QP_LQ_SHORTCUT and self._shortcut(tight):
            return True
        warm = self._warm
        if self._solve(self.tight if tight else self.fast, tight):
            return True
        if tight:  # a failed solve leaves self._warm False: the second try is cold
            return warm and self._solve(self.tight, True)
        return self.fast is not self.tight and self._solve(self.tight, False)

    def _shortcut(self, tight: bool) -> bool:
        """The QP's answer without HPIPM when no inequality is active: the equality-constrained
        LQ problem (same cost, dynamics, dx_0 = 0) solved exactly; if every inequality holds
        strictly at its solution (margin > 0), that solution with zero inequality multipliers,
        zero slacks and the slack bounds' multipliers at the L1 weight (lam_ls = zl - lam_lb)
        satisfies the QP's KKT conditions, so it is the QP's optimum (the QP is convex). Taken
        only if it also passes the compiled re-check; else (or when an inequality is active)
        HPIPM solves the QP from the guess it would have had (the multipliers are only written
        once the answer is accepted)."""
        t = time.perf_counter()
        self._lq()
        t = self._tick("lq", t)
        # `not >`: a NaN margin is no shortcut
        if not self._lq_margin[0] > 0.0 or not math.isfinite(float(self.dw.sum() + self._lq_pi.sum())):
            return False
        # what HPIPM's guess would be, put back if the re-check refuses (the inequality part is
        # already the shortcut's zeros when the last QP was answered by a shortcut too)
        saved = self._duals()[:1] if self._lq_duals else self._duals()
        saved = [(a, a.copy()) for a in saved]
        self.pi[:] = self._lq_pi
        if not self._lq_duals:
            for a in self._duals()[1:]:
                a[:] = 0.0
            if self.problem.soft:
                self.lam_ls[:] = self.problem.soft_weight
                self.lam_us[:] = self.problem.soft_weight
        self._check_qp()
        self.qp_violation = float(self._qp_res.max())
        self._tick("recheck", t)
        if not self.qp_violation <= CHECK_TOL[tight]:
            for a, v in saved:
                a[:] = v
            return False
        self._lq_duals = True
        self.shortcuts += 1
        # HPIPM's t: this answer's margins (a later hot start reads them; see __init__)
        self._t_hpipm[self._t_dst] = self._lq_t
        self._t_hpipm[self._t_slack] = 0.0
        self._warm = True
        self.w += self.step_scale(tight, self.dw) * self.dw
        return True

    def _duals(self) -> list[np.ndarray]:
        """What a shortcut writes of the solution besides dw: pi, then the inequality multipliers and slacks."""
        return [self.pi, self.lam_lb, self.lam_ub, self.lam_lg, self.lam_ug, self.lam_ls, self.lam_us, self.sl, self.su]

    def _solve(self, qp: hpipm.OcpQp, tight: bool) -> bool:
        t = time.perf_counter()
        qp.set_all()
        # the guess: dw = 0 (the plan itself), the last QP's slacks and multipliers (the plan moved
        # on by 5 ms of 51 ms intervals: they are nearly the new QP's); cold after a failed QP or
        # a restart from a rollout
        self.dw[:] = 0.0
        if self._warm:
            qp.set_solution()
        qp.set_warm_start(QP_WARM_START if self._warm else 0)
        t = self._tick("qp_set", t)
        status, its = qp.solve()
        t = self._tick("qp_solve", t)
        self.qp_iterations += its
        qp.get_all()
        self._lq_duals = False
        t = self._tick("qp_get", t)
        dw = self.dw
        self._warm = False
        if status is not hpipm.Status.SUCCESS or not math.isfinite(float(dw.sum())):
            return False
        self._check_qp()
        self.qp_violation = float(self._qp_res.max())
        self._tick("recheck", t)
        if self.qp_violation > CHECK_TOL[tight]:
            return False
        self._warm = True
        self.w += self.step_scale(tight, dw) * dw
        return True

    def restart(self) -> None:
        self._warm = False

    def reset(self) -> None:
        """As built: HPIPM's solution and workspace created again (so a cold start does not
        depend on earlier solves), the solution arrays zeroed, no warm start."""
        super().reset()
        for qp in {id(q): q for q in (self.tight, self.fast)}.values():
            qp.reset()
        for a in (self.w, self.dw, self.sl, self.su, self.pi, self.lam_lb, self.lam_ub, self.lam_lg, self.lam_ug,
                  self.lam_ls, self.lam_us, self._qp_res, self._nlp_res, self._lq_pi, self._lq_t, self._lq_margin):
            a[:] = 0.0
        self._lq_duals = False

    def residuals(self) -> tuple[float, float]:
        """(primal, dual) KKT residuals of the NLP at self.w (needs linearise()), with the last QP's
        multipliers: :func:`toolkit.laws.nmpc.problem.qp_check_function` at dw = 0."""
        self._check_nlp()
        return float(self._nlp_res[0]), float(self._nlp_res[1])

    def slacks(self) -> np.ndarray:
        """(N, 5): the slacks HPIPM returned (both sides: at most one is nonzero at an optimum)."""
        return np.maximum(self.slv, self.suv) if self.problem.soft else np.zeros_like(self.slv)

    def box_multipliers(self) -> np.ndarray:
        """(N, 5): |multiplier| of each state constraint in the last QP (the exact-penalty bound)."""
        return np.abs(self.lam_ub[self._iY] - self.lam_lb[self._iY])
