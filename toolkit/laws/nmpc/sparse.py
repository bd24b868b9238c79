"""The NMPC's SQP through CasADi's ``conic`` on the sparse QP over the whole decision vector
(qrqp, or CasADi's HPIPM interface: the issue-4 path), and the reference through CasADi's nlpsol;
the soft state constraints as explicit slack variables s >= 0 in v = (w, s)."""

from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np
import scipy.sparse as sp

from toolkit.laws.nmpc.problem import BOXED, ROWS, NmpcProblem
from toolkit.laws.nmpc.sqp import CHECK_TOL, PHASES, SOFT_CURVATURE, NmpcStatus, SqpSolver
from toolkit.model.layouts import DESIGN

def _conic_options(problem: NmpcProblem, solver: str, tight: bool) -> dict:
    """QP solver options: ``tight`` for the converged reference (and the first step), else the
    real-time setting."""
    if solver == "hpipm_conic":
        N = problem.N
        tol = 1e-9 if tight else 1e-6
        # HPIPM boxes every variable; CasADi replaces an infinite bound by ``inf``. At its default
        # (1e8) the interior point does not converge; no step here comes near 1e3 (m, m/s, rad, N).
        return {"error_on_fail": False, "inf": 1e3, "N": N, "nx": [DESIGN.size] * (N + 1), "nu": [3] * N + [0],
                "ng": [ROWS.size - ROWS.size_of("gap")] * N + [0],
                "hpipm": {"mode": "robust" if tight else "speed", "iter_max": 100 if tight else 30,
                          "res_g_max": tol, "res_b_max": tol, "res_d_max": tol, "res_m_max": tol}}
    return {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False,
            "max_iter": 1000}


class _Qp:
    """One conic configuration called through a preallocated buffer on shared arrays."""

    def __init__(self, H_sp: ca.Sparsity, A_sp: ca.Sparsity, problem: NmpcProblem, solver: str, tight: bool,
                 q: dict, r: dict):
        plugin = "hpipm" if solver == "hpipm_conic" else solver
        conic = ca.conic("nmpc_qp_tight" if tight else "nmpc_qp", plugin, {"h": H_sp, "a": A_sp},
                         _conic_options(problem, solver, tight))
        # called through an MX wrapper: HPIPM's own buffer evaluation (CasADi 3.8.2) writes its
        # outputs on the first call only
        ins = [ca.MX.sym(n, conic.sparsity_in(i)) for i, n in enumerate(conic.name_in())]
        self.function = ca.Function(conic.name() + "_call", ins, conic.call(ins), conic.name_in(), conic.name_out())
        self.buffer, self.eval = self.function.buffer()
        self._bound = (q, r)  # the buffer holds raw pointers into these arrays: they live as long as it does
        for i, name in enumerate(self.function.name_in()):
            if name in q:
                self.buffer.set_arg(i, memoryview(q[name]))
        for i, name in enumerate(self.function.name_out()):
            if name in r:
                self.buffer.set_res(i, memoryview(r[name]))

    def success(self) -> bool:
        return bool(self.buffer.stats().get("success", False))


def soft_rows(problem: NmpcProblem) -> tuple[ca.DM, np.ndarray, np.ndarray]:
    """The soft state constraints as linear rows over v = (w, s), s (N x 5, node-major) >= 0:
    y - s <= bound and y + s >= -bound for every boxed state y of nodes 1..N. Returns the rows'
    matrix E (2 * 5N x nv) and their lower and upper bounds."""
    pb = problem
    n_s = BOXED.size * pb.N
    nv = pb.nw + n_s
    Y = pb.ix[1:, :BOXED.size].ravel()
    rows = np.arange(n_s)
    E = ca.DM.triplet(np.r_[rows, rows, rows + n_s, rows + n_s].tolist(), np.r_[Y, pb.nw + rows, Y, pb.nw + rows].tolist(),
                      np.r_[np.ones(n_s), -np.ones(n_s), np.ones(n_s), np.ones(n_s)], 2 * n_s, nv)
    lower = np.r_[np.full(n_s, -np.inf), pb.node_lo.ravel()]
    upper = np.r_[pb.node_hi.ravel(), np.full(n_s, np.inf)]
    return E, lower, upper


def sync_soft_bounds(problem: NmpcProblem, lbg: np.ndarray, ubg: np.ndarray) -> None:
    """The soft rows' bounds in ``lbg``, ``ubg`` (after the problem's ``pb.ng`` rows, in
    :func:`soft_rows`' order) set to the problem's ``node_lo``, ``node_hi``."""
    pb = problem
    n_s = BOXED.size * pb.N
    ubg[pb.ng:pb.ng + n_s] = pb.node_hi.ravel()
    lbg[pb.ng + n_s:pb.ng + 2 * n_s] = pb.node_lo.ravel()


def sync_hard_bounds(problem: NmpcProblem, lbx: np.ndarray, ubx: np.ndarray) -> None:
    """The boxed states of nodes 1..N in ``lbx``, ``ubx`` (over w, or v = (w, s)) set to the
    problem's ``node_lo``, ``node_hi`` (hard constraints)."""
    pb = problem
    Y = pb.ix[1:, :BOXED.size]
    lbx[Y], ubx[Y] = pb.node_lo, pb.node_hi


def extended_bounds(problem: NmpcProblem) -> tuple[np.ndarray, np.ndarray]:
    """Variable bounds of v = (w, s): with soft constraints only F_z >= F_z,min on w, s >= 0."""
    pb = problem
    lbx, ubx = pb.lbx.copy(), pb.ubx.copy()
    if not pb.soft:
        return lbx, ubx
    Y = pb.ix[1:, :BOXED.size].ravel()
    lbx[Y], ubx[Y] = -np.inf, np.inf
    n_s = BOXED.size * pb.N
    return np.r_[lbx, np.zeros(n_s)], np.r_[ubx, np.full(n_s, np.inf)]


class SparseSqp(SqpSolver):
    """The SQP through CasADi's conic on the sparse QP in v = (w, s) (s: the soft constraints'
    slacks, absent with hard constraints), through preallocated CasADi buffers. Every QP answer is
    re-checked against its own constraints."""

    def __init__(self, problem: NmpcProblem, qp_solver: str, real_time: bool):
        super().__init__(problem, real_time)
        pb = problem
        n_s = BOXED.size * pb.N if pb.soft else 0
        nv, m = pb.nw + n_s, pb.ng + 2 * n_s
        self.n_s = n_s
        self.v = np.zeros(nv)
        self.w = self.v[:pb.nw]
        self._p = pb.p.copy()
        self.g = np.zeros(m)
        if pb.soft:
            E, lo, hi = soft_rows(pb)
            v, p = ca.MX.sym("v", nv), ca.MX.sym("p", pb.p.size)
            g, J = pb.qp_data(v[:pb.nw], p)
            J = ca.vertcat(ca.horzcat(J, ca.MX(pb.ng, n_s)), ca.MX(E))
            lin = ca.Function("nmpc_soft_qp_data", [v, p], [ca.vertcat(g, ca.mtimes(ca.MX(E), v)), J])
            self.lbg, self.ubg = np.r_[pb.lbg, lo], np.r_[pb.ubg, hi]
            r_h, c_h = pb.H_sparsity.get_triplet()
            diag = list(range(pb.nw, nv))
            H_sp = ca.Sparsity.triplet(nv, nv, r_h + diag, c_h + diag)
        else:
            lin, self.lbg, self.ubg, H_sp = pb.qp_data, pb.lbg, pb.ubg, pb.H_sparsity
        self.J_sparsity = lin.sparsity_out(1)
        self.J_nz = np.zeros(self.J_sparsity.nnz())
        b, self._lin = lin.buffer()
        b.set_arg(0, memoryview(self.v)); b.set_arg(1, memoryview(self._p))
        b.set_res(0, memoryview(self.g)); b.set_res(1, memoryview(self.J_nz))
        self._lin_buf = b
        r_nz, c_nz = H_sp.get_triplet()
        # the slacks' Hessian: SOFT_CURVATURE, not 0 (qrqp's active set stalls on a singular one);
        # it leaves the exact penalty exact: its gradient vanishes at s = 0
        Hv = np.zeros((nv, nv))
        Hv[:pb.nw, :pb.nw] = pb.H_dense
        Hv[np.arange(pb.nw, nv), np.arange(pb.nw, nv)] = SOFT_CURVATURE
        self.q = {"h": np.array([Hv[i, j] for i, j in zip(r_nz, c_nz)]), "g": np.zeros(nv), "a": self.J_nz,
                  "lba": np.zeros(m), "uba": np.zeros(m), "lbx": np.zeros(nv), "ubx": np.zeros(nv)}
        self.r = {"x": np.zeros(nv), "lam_a": np.zeros(m), "lam_x": np.zeros(nv)}
        self.tight = _Qp(H_sp, self.J_sparsity, pb, qp_solver, True, self.q, self.r)
        self.fast = _Qp(H_sp, self.J_sparsity, pb, qp_solver, False, self.q, self.r) if real_time else self.tight
        self.lbx, self.ubx = extended_bounds(pb)
        self._J_colptr = np.array(self.J_sparsity.colind())
        self._J_row = np.array(self.J_sparsity.row())
        self._grad = np.zeros(nv)
        self._curvature = SOFT_CURVATURE

    def sync_bounds(self) -> None:
        if self.problem.soft:
            sync_soft_bounds(self.problem, self.lbg, self.ubg)
        else:
            sync_hard_bounds(self.problem, self.lbx, self.ubx)

    def fix_initial_state(self, x_meas: np.ndarray) -> None:
        x0 = self.problem.ix[0]
        self.w[x0] = x_meas
        self.lbx[x0] = x_meas
        self.ubx[x0] = x_meas

    def J_matrix(self) -> sp.csc_matrix:
        return sp.csc_matrix((self.J_nz, self._J_row, self._J_colptr), shape=(self.g.size, self.v.size))

    def linearise(self) -> None:
        t0 = time.perf_counter()
        self._lin()
        self._tick("linearise", t0)

    def gradient(self) -> np.ndarray:
        """The cost's gradient in v: H (w - w_ref), and soft_weight + SOFT_CURVATURE s."""
        pb = self.problem
        pb.gradient(self.w, self._grad[:pb.nw])
        np.multiply(self.v[pb.nw:], self._curvature, out=self._grad[pb.nw:])
        self._grad[pb.nw:] += pb.soft_weight
        return self._grad

    def residuals(self) -> tuple[float, float]:
        """(primal, dual) KKT residuals at self.v with the last QP's multipliers (needs linearise()):
        max constraint violation, and |grad f + J^T lam_g + lam_x|_inf."""
        g, v = self.g, self.v
        primal = max(float(np.max(np.maximum(self.lbg - g, g - self.ubg), initial=0.0)),
                     float(np.max(np.maximum(self.lbx - v, v - self.ubx), initial=0.0)))
        grad = self.gradient() + self.J_matrix().T @ self.r["lam_a"] + self.r["lam_x"]
        return primal, float(np.max(np.abs(grad[:self.problem.nw])))

    def step(self, tight: bool) -> bool:
        """Solve the QP at the current linearisation and take the full step; False if the QP failed
        (solver status, non-finite answer, or an answer that violates the QP's constraints)."""
        q, v = self.q, self.v
        qp = self.tight if tight else self.fast
        t = time.perf_counter()
        q["g"][:] = self.gradient()
        np.subtract(self.lbg, self.g, out=q["lba"])
        np.subtract(self.ubg, self.g, out=q["uba"])
        np.subtract(self.lbx, v, out=q["lbx"])
        np.subtract(self.ubx, v, out=q["ubx"])
        t = self._tick("qp_set", t)
        qp.eval()  # CasADi's conic: its own QP assembly and the solve (not separable from here)
        t = self._tick("qp_solve", t)
        dv = self.r["x"]
        if not (qp.success() and math.isfinite(float(dv.sum()))):
            return False
        Adv = self.J_matrix() @ dv
        self.qp_violation = max(float(np.max(np.maximum(q["lba"] - Adv, Adv - q["uba"]))),
                                float(np.max(np.maximum(q["lbx"] - dv, dv - q["ubx"]))), 0.0)
        self._tick("recheck", t)
        if self.qp_violation > CHECK_TOL[tight]:
            return False
        v[self.problem.nw:] += dv[self.problem.nw:]  # the slacks in full: they are the plan's violation
        v[:self.problem.nw] += self.step_scale(tight, dv[:self.problem.nw]) * dv[:self.problem.nw]
        return True

    def slacks(self) -> np.ndarray:
        return self.v[self.problem.nw:].reshape(self.problem.N, BOXED.size) if self.n_s else \
            np.zeros((self.problem.N, BOXED.size))


class NlpsolSolver:
    """The reference through CasADi's nlpsol (IPOPT or sqpmethod) on the same NLP (SX-expanded),
    in v = (w, s) with soft constraints."""

    def __init__(self, problem: NmpcProblem, plugin: str, tol: float, max_iter: int):
        pb = self.problem = problem
        n_s = BOXED.size * pb.N if pb.soft else 0
        nv = pb.nw + n_s
        v, w_ref = ca.MX.sym("v", nv), ca.MX.sym("w_ref", pb.nw)  # the reference moves: a parameter
        w = v[:pb.nw]
        g = pb.qp_data_mx(w, ca.DM(pb.p))[0]
        d = w - w_ref
        H = ca.DM(pb.H_sparsity, pb.H_nz)
        f = 0.5 * ca.bilin(H, d, d)
        self.lbg, self.ubg = pb.lbg, pb.ubg
        if n_s:
            E, lo, hi = soft_rows(pb)
            g = ca.vertcat(g, ca.mtimes(ca.MX(E), v))
            f = f + pb.soft_weight * ca.sum1(v[pb.nw:])
            self.lbg, self.ubg = np.r_[pb.lbg, lo], np.r_[pb.ubg, hi]
        if plugin == "ipopt":
            opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.tol": tol,
                    "ipopt.constr_viol_tol": tol, "ipopt.max_iter": max_iter}
        else:
            opts = {"qpsol": "qrqp", "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
                    "convexify_strategy": "none", "print_time": False, "print_header": False, "print_iteration": False,
                    "print_status": False, "tol_pr": tol, "tol_du": tol, "max_iter": max_iter}
        opts["expand"] = True
        self.solver = ca.nlpsol("nmpc_reference", plugin, {"x": v, "p": w_ref, "f": f, "g": g}, opts)
        self.n_s = n_s
        self.v = np.zeros(nv)
        self.w = self.v[:pb.nw]
        self.lam_g, self.lam_x = np.zeros(self.lbg.size), np.zeros(nv)
        self.lbx, self.ubx = extended_bounds(pb)
        self.iterations = 0
        self.qp_iterations = 0
        self.phases = dict.fromkeys(PHASES, 0.0)  # not separable inside nlpsol: only the shift is timed

    def iterate(self, x_meas: np.ndarray, max_iter: int, tol: float | None) -> NmpcStatus:
        pb = self.problem
        x0 = pb.ix[0]
        self.w[x0] = x_meas
        self.lbx[x0] = x_meas
        self.ubx[x0] = x_meas
        r = self.solver(x0=self.v, p=pb.w_ref, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg, lam_x0=self.lam_x,
                        lam_g0=self.lam_g)
        st = self.solver.stats()
        self.iterations = int(st.get("iter_count", 0))
        v = np.asarray(r["x"]).ravel()
        if not (st.get("success", False) and np.all(np.isfinite(v))):
            return NmpcStatus.NOT_CONVERGED
        self.v[:] = v
        self.lam_g[:] = np.asarray(r["lam_g"]).ravel()
        self.lam_x[:] = np.asarray(r["lam_x"]).ravel()
        return NmpcStatus.SOLVED

    def slacks(self) -> np.ndarray:
        return self.v[self.problem.nw:].reshape(self.problem.N, BOXED.size) if self.n_s else \
            np.zeros((self.problem.N, BOXED.size))

    def sync_bounds(self) -> None:
        if self.n_s:
            sync_soft_bounds(self.problem, self.lbg, self.ubg)
        else:
            sync_hard_bounds(self.problem, self.lbx, self.ubx)

    def restart(self) -> None:
        self.lam_g[:] = 0.0
        self.lam_x[:] = 0.0

    def reset(self) -> None:
        """As built: no warm start (nlpsol keeps nothing between calls but what is passed in)."""
        self.restart()
        self.v[:] = 0.0
        self.iterations = self.qp_iterations = 0
        self.phases = dict.fromkeys(PHASES, 0.0)
