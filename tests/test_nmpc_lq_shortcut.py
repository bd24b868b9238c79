"""The LQ shortcut of the direct-HPIPM NMPC (:meth:`toolkit.laws.nmpc.ocp_sqp.OcpSqp._shortcut`):
the QP without its inequalities solved by a compiled Riccati recursion, taken when every
inequality holds strictly at its solution.

Checked against independent computations: the Riccati answer against a dense KKT solve in NumPy
of the same equality-constrained QP, and against HPIPM on the same QP where no inequality is
active; the fallback to HPIPM where one is; HPIPM's slacks t as read in place against the
margins computed from HPIPM's own answer; a closed loop with and without the shortcut.
"""

import functools

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from toolkit.laws.nmpc import make_nmpc, ocp_sqp
from toolkit.laws.nmpc.problem import BOXED, LQ_INPUTS
from toolkit.model.kinematics import obs_from_design
from toolkit.model.layouts import DESIGN
from toolkit.simulation.run import run_scenario, system_for
from toolkit.simulation.scenario import load_scenario

_obs = functools.partial(obs_from_design, L=0.9)
HARD = 'nmpc.constraints="hard"'
TIGHT_BOX = ["task.set_point=4,0,0", "task.k_c=4.05,5,2.5"]


@functools.lru_cache(maxsize=None)
def _controller(constraints: str, path: str = "rti"):
    return make_nmpc(load_scenario("case1", [f'nmpc.constraints="{constraints}"']), path=path)


def _state(offset: np.ndarray) -> np.ndarray:
    """The design state ``offset`` away from Case 1's set point (R_b [m], swing [rad], their rates)."""
    x = np.asarray(offset, dtype=float).copy()
    x[DESIGN.R_b] += load_scenario("case1").task.set_point
    return x


def _lq(s) -> dict[str, np.ndarray]:
    """The compiled LQ Function called on the solver's current QP data (not through its bound buffers)."""
    ins = {"A": s.A, "B": s.B, "b": s.b, "Q": s.Q, "R": s.R, "grad": s.grad, "D": s.D, "ug": s.ug, "lbu": s.lbu,
           "lbx": s.lbx, "ubx": s.ubx}
    out = s.problem.lq(*[ins[k] for k in LQ_INPUTS])
    return dict(zip(("dw", "pi", "t", "margin"), (np.asarray(v).ravel() for v in out)))


def _dense_kkt(s) -> tuple[np.ndarray, np.ndarray]:
    """The equality-constrained QP min 1/2 dw^T H dw + grad^T dw s.t. the linearised dynamics and
    dx_0 = 0, solved as one dense KKT system in NumPy: (dw, pi) with HPIPM's sign of pi
    (stationarity H dw + grad - G^T pi = 0 for the defects G dw = -b, G_k = [A_k B_k -I])."""
    pb = s.problem
    N, nx, nu = pb.N, DESIGN.size, 3
    H = pb.H_dense
    A = s.A.reshape(N - 1, nx, nx).transpose(0, 2, 1)
    B = s.B.reshape(N, nu, nx).transpose(0, 2, 1)
    G = np.zeros((nx * N + nx, pb.nw))
    rhs = np.zeros(nx * N + nx)
    for k in range(N):  # defect k: A_k dx_k + B_k dF_k + b_k - dx_{k+1} = 0
        r = slice(k * nx, (k + 1) * nx)
        if k > 0:
            G[r, pb.ix[k]] = A[k - 1]
        G[r, pb.iu[k]] = B[k]
        G[r, pb.ix[k + 1]] = -np.eye(nx)
        rhs[r] = -s.b[k * nx:(k + 1) * nx]
    G[N * nx:, pb.ix[0]] = np.eye(nx)  # dx_0 = 0
    K = np.block([[H, G.T], [G, np.zeros((G.shape[0], G.shape[0]))]])
    sol = np.linalg.solve(K, np.r_[-s.grad, rhs])
    # stationarity H dw + grad + G^T nu = 0 with defects written A x + B u + b - x_next: HPIPM's
    # Lagrangian f - pi^T (x_next - A x - B u - b) gives pi = nu
    return sol[:pb.nw], sol[pb.nw:pb.nw + nx * N]


def _margins(s, dw: np.ndarray) -> np.ndarray:
    """Every inequality's margin at dw, in the LQ Function's order (NumPy, from the QP's data)."""
    pb = s.problem
    N = pb.N
    U, Y = dw[pb.iu], dw[pb.ix[1:, :BOXED.size]]
    D = s.D.reshape(N, 3, 9).transpose(0, 2, 1)
    return np.r_[U[:, 2] - s.lbu, (s.ug.reshape(N, 9) - np.einsum("kij,kj->ki", D, U)).ravel(),
                 (Y - s.lbx.reshape(N, BOXED.size)).ravel(), (s.ubx.reshape(N, BOXED.size) - Y).ravel()]


OFFSETS = st.tuples(*[st.floats(-0.3, 0.3)] * 3, *[st.floats(-0.05, 0.05)] * 2, *[st.floats(-0.3, 0.3)] * 3,
                    *[st.floats(-0.1, 0.1)] * 2)


def _compare(constraints: str, offset) -> bool:
    """At ``offset`` from the set point, a real-time step in: the compiled Riccati answer (dw, pi)
    equals the dense KKT solve of the same equality-constrained QP to 1e-9 (relative to its size),
    its margins equal NumPy's. Where every margin is > 1e-6 (returns True), HPIPM (tight, cold) on
    the full QP: its inequality multipliers are <= 1e-8 (an interior point stops at mu > 0, not
    at zero), its dw is the dense KKT solve with those multipliers added to the gradient to 1e-9,
    so the Riccati answer (multipliers exactly zero) is the QP's optimum; the two differ by what
    the leftover multipliers move (<= 1e-6; 2.1e-7 at most along 30 s of Case 1)."""
    ctl = _controller(constraints)
    ctl.reset()
    ctl(0.0, _obs(_state(np.asarray(offset))))
    ctl(ctl.problem.dt, _obs(ctl.plan[0][1]))
    s = ctl.solver
    s.linearise()
    lq = _lq(s)
    dw, pi = _dense_kkt(s)
    scale = max(1.0, np.abs(dw).max())
    assert np.abs(lq["dw"] - dw).max() <= 1e-9 * scale
    assert np.abs(lq["pi"] - pi).max() <= 1e-9 * max(1.0, np.abs(pi).max())
    assert np.allclose(lq["t"], _margins(s, lq["dw"]), rtol=1e-12, atol=1e-12)
    assert lq["margin"][0] == lq["t"].min()
    if not lq["margin"][0] > 1e-6:
        return False
    w0 = s.w.copy()
    s._warm = False
    assert s._solve(s.tight, True)  # HPIPM cold on the same QP
    assert max(np.abs(a).max() for a in (s.lam_lb, s.lam_ub, s.lam_lg, s.lam_ug)) <= 1e-8
    grad = s.grad.copy()
    s.grad += _inequality_terms(s)
    shifted, _ = _dense_kkt(s)
    s.grad[:] = grad
    assert np.abs(s.dw - shifted).max() <= 1e-9 * scale
    assert np.abs(s.dw - lq["dw"]).max() <= 1e-6 * scale
    s.w[:] = w0
    return True


@pytest.mark.parametrize("constraints", ["soft", "hard"])
@settings(max_examples=25, deadline=None)
@given(offset=OFFSETS)
@example(offset=(0.3, -0.3, 0.3, 0.05, -0.05, 0.3, -0.3, 0.3, 0.1, -0.1))
def test_riccati_equals_a_dense_kkt_solve_and_hpipm_when_nothing_is_active(constraints, offset):
    _compare(constraints, offset)


@pytest.mark.parametrize("constraints", ["soft", "hard"])
def test_riccati_equals_hpipm_at_seeded_states(constraints, rng):
    """:func:`_compare` at the set point and at 11 seeded states near it; HPIPM's answer is
    compared on at least 10 of them (near the set point no inequality is active)."""
    scale = np.r_[np.full(3, 0.3), np.full(2, 0.05), np.full(3, 0.3), np.full(2, 0.1)]
    states = [np.zeros(DESIGN.size)] + [rng.uniform(-1.0, 1.0, DESIGN.size) * scale for _ in range(11)]
    assert sum(_compare(constraints, x) for x in states) >= 10


def _inequality_terms(s) -> np.ndarray:
    """The inequalities' part of HPIPM's stationarity in w's order (the re-check's formula): F_z's
    bound and D_k^T lam_g on the inputs, the boxes on the boxed states."""
    pb = s.problem
    N = pb.N
    e = np.zeros(pb.nw)
    lam_b = s.lam_ub - s.lam_lb
    D = s.D.reshape(N, 3, 9).transpose(0, 2, 1)
    lam_g = (s.lam_ug - s.lam_lg).reshape(N, 9)
    e[pb.iu] += np.einsum("kji,kj->ki", D, lam_g)
    e[pb.iu[:, 2]] += lam_b[s._iFz]
    e[pb.ix[1:, :BOXED.size]] += lam_b[s._iY]
    return e


@pytest.mark.parametrize("constraints", ["soft", "hard"])
def test_an_active_inequality_falls_back_to_hpipm(constraints):
    """Near the wall of a tight box, moving towards it: the Riccati answer leaves the box (margin
    < 0), so the step is HPIPM's (iterations counted, no shortcut), and that answer has an active
    box (a multiplier or a slack that is not zero)."""
    ctl = make_nmpc(load_scenario("case1", [*TIGHT_BOX, f'nmpc.constraints="{constraints}"']), path="rti")
    x = np.zeros(DESIGN.size)
    x[0], x[DESIGN.R_b_dot.start] = 3.8, 2.0
    ctl(0.0, _obs(x))
    s = ctl.solver
    s.linearise()
    assert _lq(s)["margin"][0] < 0.0
    its = s.qp_iterations
    s.shortcuts = 0
    assert s.step(tight=False)
    assert s.shortcuts == 0 and s.qp_iterations > its
    active = max(np.abs(s.lam_lb).max(), np.abs(s.lam_ub).max(), s.sl.max(), s.su.max())
    assert active > 1e-3


def test_hpipms_slacks_as_read_in_place_are_its_answers_margins():
    """HPIPM's t read through :meth:`hpipm.OcpQp.solution_vector` (its own memory, no API):
    after HPIPM solved a QP with soft constraints, t at the places the shortcut writes equals the
    margins computed from HPIPM's answer (with its slacks: y - lbx + sl, ubx + su - y) to 1e-8,
    the slacks' own bounds equal sl and su, and the multipliers read the same way equal
    ``d_ocp_qp_sol_get_all``'s."""
    ctl = make_nmpc(load_scenario("case1", TIGHT_BOX), path="rti")
    x = np.zeros(DESIGN.size)
    x[0], x[DESIGN.R_b_dot.start] = 4.1, 1.0  # beyond the wall (4.04 m), moving out: slacks needed
    ctl(0.0, _obs(x))
    s = ctl.solver
    s.linearise()
    s._warm = False
    assert s._solve(s.tight, True)
    dw = s.dw
    m = _margins(s, dw)
    N, nb = s.problem.N, BOXED.size
    m[N * 10:N * 15] += s.sl
    m[N * 15:] += s.su
    assert s.sl.max() > 1e-3 or s.su.max() > 1e-3  # a slack is active: the test sees its term
    assert np.allclose(s._t_hpipm[s._t_dst], m, rtol=0, atol=1e-8)
    both = np.c_[s.sl.reshape(N, nb), s.su.reshape(N, nb)].ravel()
    assert np.allclose(s._t_hpipm[s._t_slack], both, rtol=0, atol=1e-8)
    lam, start = s.tight.solution_vector("lam")
    nbk = [s.nbx[k] + s.nbu[k] for k in range(N + 1)]
    for k in range(N + 1):
        o, n = s._lam_b_off[k], nbk[k]
        assert np.array_equal(lam[start[k]:start[k] + n], s.lam_lb[o:o + n])
        assert np.array_equal(lam[start[k] + n + s.ng[k]:start[k] + 2 * n + s.ng[k]], s.lam_ub[o:o + n])


def test_a_refused_shortcut_leaves_hpipms_guess_as_it_was(monkeypatch):
    """A shortcut whose answer does not pass the re-check (tolerance made negative) is not taken,
    and the multipliers and slacks HPIPM's next warm start reads are the last QP's again."""
    ctl = make_nmpc(load_scenario("case1"), path="rti")
    ctl(0.0, _obs(_state(np.zeros(DESIGN.size))))  # at the set point, at rest: no inequality active
    s = ctl.solver
    s.linearise()
    assert _lq(s)["margin"][0] > 0.0
    s._lq_duals = False
    for a in s._duals():
        a[:] = np.linspace(0.1, 1.0, a.size)
    before = [a.copy() for a in s._duals()]
    monkeypatch.setattr(ocp_sqp, "CHECK_TOL", {True: -1.0, False: -1.0})
    assert not s._shortcut(False)
    for a, b in zip(s._duals(), before):
        assert np.array_equal(a, b)


def test_closed_loop_with_and_without_the_shortcut(monkeypatch):
    """Case 2, 2 s on the multibody plant (its limits active in the first 1.7 s: HPIPM's steps
    come between shortcut steps, hot-started from the t and multipliers a shortcut left): every
    step SOLVED, both kinds of step many times, and the applied force and the trajectory equal the
    loop without the shortcut to the QP's tolerance (1e-6 N, 1e-7 m; measured 30 s: 2.2e-8 m)."""
    sc = load_scenario("case2", ["duration_s=2"])
    system = system_for(sc)
    taken = {False: 0, True: 0}  # real-time QPs: answered by HPIPM, by the shortcut
    original = ocp_sqp.OcpSqp._shortcut

    def counted(self, tight):
        ok = original(self, tight)
        taken[ok] += not tight
        return ok

    monkeypatch.setattr(ocp_sqp.OcpSqp, "_shortcut", counted)
    with_lq = run_scenario(sc, make_nmpc(sc), system)
    monkeypatch.setattr(ocp_sqp, "QP_LQ_SHORTCUT", False)
    without = run_scenario(sc, make_nmpc(sc), system)
    assert taken[True] >= 100 and taken[False] >= 100, taken  # 233 and 166 when written
    for traj in (with_lq, without):
        assert not np.any(traj.signals["nmpc_status"]) and not np.any(traj.signals["nmpc_fallback"])
    assert np.abs(with_lq.quad_position - without.quad_position).max() <= 1e-7
    assert np.abs(with_lq.force_command - without.force_command).max() <= 1e-6
