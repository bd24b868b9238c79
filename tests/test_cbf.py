"""The CBF safety filter (toolkit/laws/cbf.py) and the design model's affine form (toolkit/model/affine.py).

Every formula against an independent computation: the affine terms and the HOCBF rows against the
design-model Function itself (evaluated with several inputs), the QP against Clarabel, the rows
the filter claims to satisfy re-checked with NumPy from the design model's accelerations.
"""

import math

import casadi as ca
import cvxpy as cp
import numpy as np
import pytest

from toolkit.compiled import rollout
from toolkit.errors import QuadloadError
from toolkit.laws import make_controller, spec_of
from toolkit.laws.cbf import (
    CBF_P, N_INPUT, N_SLABS, QP_ITERATIONS, SIGNALS, cbf_filter, cbf_margins, cbf_qp, cbf_rows, corridor_parameters,
    delivered_force,
    input_polytope, polytope_vertices, relaxed_qp, _qp_args,
)
from toolkit.model.affine import design_affine
from toolkit.model.design import DesignModel, design_model
from toolkit.model.kinematics import obs_from_design
from toolkit.model.layouts import DESIGN, DESIGN_PARAMS, OBS
from toolkit.model.reference import REFERENCE
from toolkit.model.linearise import closed_loop_linearisation
from toolkit.simulation.run import run_scenario
from toolkit.simulation.scenario import load_scenario
from verification import sampling
from verification.campaign import CampaignSpec, run_serial

from test_compiled import assert_same

LAWS = ("proposed+cbf", "lqr+cbf", "pid+cbf")


@pytest.fixture(scope="module")
def case2():
    return load_scenario("case2")


@pytest.fixture(scope="module")
def q(case2):
    ctl = make_controller("proposed+cbf", case2)
    return ctl.p[ctl.p.size - CBF_P.size:]


def _design_p(q, L):
    return DESIGN_PARAMS.pack(M=q[CBF_P.M], m=q[CBF_P.m], L=L, g=q[CBF_P.g])


def _random_state(rng, position=0.5, speed=0.5, swing=0.6, rate=1.0):
    x = np.zeros(DESIGN.size)
    x[DESIGN.R_b] = rng.uniform(-position, position, 3)
    x[DESIGN.R_b_dot] = rng.uniform(-speed, speed, 3)
    x[DESIGN.alpha], x[DESIGN.beta] = rng.uniform(-swing, swing, 2)
    x[DESIGN.alpha_dot], x[DESIGN.beta_dot] = rng.uniform(-rate, rate, 2)
    return x


# --- the affine form -------------------------------------------------------------------------

def test_affine_form_matches_the_design_model(rng):
    """a + B F, a_alpha + b_alpha^T F, a_beta + b_beta^T F equal the design-model Function's
    accelerations for two random forces at seeded states (and B is the note's SPD matrix)."""
    f, aff = design_model().f, design_affine()
    for _ in range(50):
        x = _random_state(rng, swing=1.2, rate=3.0)
        p = DESIGN_PARAMS.pack(M=rng.uniform(0.5, 1.0), m=rng.uniform(0.05, 0.2), L=rng.uniform(0.5, 1.5), g=9.81)
        a, B, a_al, b_al, a_be, b_be = (np.asarray(v) for v in aff(x, p))
        for F in rng.normal(0, 5, (2, 3)) + [0, 0, 8]:
            xd = np.asarray(f(x, F, p)).ravel()
            np.testing.assert_allclose(xd[DESIGN.R_b_dot], a.ravel() + B @ F, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(xd[DESIGN.alpha_dot], a_al.item() + b_al.ravel() @ F, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(xd[DESIGN.beta_dot], a_be.item() + b_be.ravel() @ F, rtol=1e-12, atol=1e-12)
        M, m = p[DESIGN_PARAMS.M], p[DESIGN_PARAMS.m]
        np.testing.assert_allclose(B, B.T, atol=1e-15)
        np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(B)), np.sort([1 / M, 1 / M, (1 - m / (M + m)) / M]), rtol=1e-12)


# --- the rows ---------------------------------------------------------------------------------

def _numpy_face_values(x, F, q, L):
    """Per face (x+, x-, ..., beta-): h'' + (g1 + g2) h' + g1 g2 h - eps |dy''/dF| from the design
    model's accelerations (NumPy; |dy''/dF| by differences, exact for an affine map)."""
    f = design_model().f
    p = _design_p(q, L)
    acc = lambda F: np.asarray(f(x, F, p)).ravel()  # noqa: E731
    xd = acc(F)
    grad = np.array([acc(F + e) - acc(F) for e in np.eye(3)]).T  # columns d x_dot / dF_j
    g1, g2 = q[CBF_P.gamma]
    box = q[CBF_P.k_c] - q[CBF_P.margin]
    coords = [(x[DESIGN.R_b][i], x[DESIGN.R_b_dot][i], xd[DESIGN.R_b_dot][i], grad[DESIGN.R_b_dot][i], box[i]) for i in range(3)]
    coords += [(x[DESIGN.alpha], x[DESIGN.alpha_dot], xd[DESIGN.alpha_dot], grad[DESIGN.alpha_dot], q[CBF_P.swing_max]),
               (x[DESIGN.beta], x[DESIGN.beta_dot], xd[DESIGN.beta_dot], grad[DESIGN.beta_dot], q[CBF_P.swing_max])]
    out = []
    for k, (y, yd, ydd, dydd, Y) in enumerate(coords):
        for sign in (1, -1):  # h = Y - sign y
            out.append((-sign * ydd + (g1 + g2) * (-sign * yd) + g1 * g2 * (Y - sign * y)) / np.linalg.norm(dydd)
                       - q[CBF_P.force_error][k])
    return np.array(out)


def _slab_values(obs, F, q):
    U, hi, lo = (np.asarray(v) for v in cbf_rows()(obs, q))
    UF = U @ F
    return np.column_stack([hi.ravel() - UF, lo.ravel() + UF]).ravel()  # x+, x-, y+, ...


def test_rows_are_the_hocbf_condition(rng, q):
    """Each slab's margin (hi - u^T F, lo + u^T F) is the face's h'' + (g1 + g2) h' + g1 g2 h,
    normalised and tightened by epsilon, computed from the design model at random forces."""
    for _ in range(40):
        x = _random_state(rng)
        L = rng.uniform(0.8, 1.0)
        obs = obs_from_design(x, L)
        for F in rng.normal(0, 4, (2, 3)) + [0, 0, 7.5]:
            np.testing.assert_allclose(_slab_values(obs, F, q), _numpy_face_values(x, F, q, L), rtol=1e-10, atol=1e-9)


def test_margins_are_the_faces(rng, q):
    """cbf_margins: h = Y -/+ y and psi_1 = h' + g1 h for every face."""
    g1 = q[CBF_P.gamma][0]
    for _ in range(10):
        x = _random_state(rng)
        h, psi = (np.asarray(v).ravel() for v in cbf_margins()(obs_from_design(x, 0.9), q))
        box = q[CBF_P.k_c] - q[CBF_P.margin]
        ys = list(zip(x[DESIGN.R_b], x[DESIGN.R_b_dot], box)) + [
            (x[DESIGN.alpha], x[DESIGN.alpha_dot], q[CBF_P.swing_max]), (x[DESIGN.beta], x[DESIGN.beta_dot], q[CBF_P.swing_max])]
        want_h = [Y - s * y for y, _, Y in ys for s in (1, -1)]
        want_psi = [-s * yd + g1 * (Y - s * y) for y, yd, Y in ys for s in (1, -1)]
        np.testing.assert_allclose(h, want_h, atol=1e-14)
        np.testing.assert_allclose(psi, want_psi, atol=1e-13)


# --- the input set ----------------------------------------------------------------------------

def test_input_polytope_is_inside_the_limits():
    """Every vertex of the polytope lies in {F_z >= f_min, tilt <= theta, |F| <= f_total}; it
    reaches full tilt along the axes and 85 % of f_total straight up (the docstring's figures)."""
    for tilt_deg, f_min, f_total in ((45.0, 3.7, 15.3), (30.0, 0.0, 18.0), (60.0, 1.0, 10.0)):
        theta = math.radians(tilt_deg)
        A, b = input_polytope(theta, f_min, f_total)
        assert A.shape == (N_INPUT, 3)
        np.testing.assert_allclose(np.linalg.norm(A, axis=1), 1.0, atol=1e-15)
        V = polytope_vertices(A, b)
        assert np.all(V[:, 2] >= f_min - 1e-9)
        assert np.all(np.hypot(V[:, 0], V[:, 1]) <= math.tan(theta) * V[:, 2] + 1e-9)
        assert np.all(np.linalg.norm(V, axis=1) <= f_total * (1 + 1e-12))
        up = min(b[j] / A[j, 2] for j in range(N_INPUT) if A[j, 2] > 0)  # largest F_z on the axis
        if tilt_deg == 45.0:
            assert up / f_total == pytest.approx(0.854, abs=0.002)
        on_axis = np.array([math.sin(theta), 0.0, math.cos(theta)]) * 0.5 * f_total  # full tilt along x
        assert np.all(A @ on_axis <= b + 1e-9)


# --- the QP -------------------------------------------------------------------------------------

def _clarabel(F_t, U, hi, lo, A, b, rho):
    F, s = cp.Variable(3), cp.Variable(U.shape[0])
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(F - F_t) + rho * cp.sum(s)),
                      [U @ F - s <= hi, -U @ F - s <= lo, s >= 0, A @ F <= b])
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    return F.value, s.value


def _objective(F, F_t, U, hi, lo, rho):
    UF = U @ F
    return 0.5 * np.sum((F - F_t) ** 2) + rho * np.sum(np.maximum(0, np.maximum(UF - hi, -UF - lo)))


def _random_qp(rng, trial):
    """(F_t, U, hi, lo, rho) of a random slab set for the polytope of input_polytope(45 deg, 3.7,
    15.3): every seventh far infeasible, every fourth with a nominal force ten times too large."""
    U = rng.normal(size=(N_SLABS, 3))
    U /= np.linalg.norm(U, axis=1)[:, None]
    centre = rng.normal(size=N_SLABS) * 4 * (10 if trial % 7 == 0 else 1)
    width = np.abs(rng.normal(size=N_SLABS)) * 3
    F_t = rng.normal(size=3) * 5 + [0, 0, 7.5]
    if trial % 4 == 0:
        F_t *= 10
    return F_t, U, centre + width, -centre + width, 1e3 * (15.3 + np.linalg.norm(F_t))


def test_qp_matches_clarabel_on_random_problems(rng):
    """The fixed-iteration interior point against Clarabel on 300 random slab sets (some far
    infeasible, some nominal forces ten times too large): the same optimum (objective to 1e-9
    relative, F to 1e-5 N: the optimum is only defined that well in double precision when rho
    reaches 1e5), inside the input polytope, and converged: residual <= 1e-8 in every instance
    with QP_ITERATIONS steps and with four fewer (the iteration count's margin)."""
    A, b = input_polytope(math.radians(45), 3.7, 15.3)
    args = _qp_args()
    short = ca.Function("qp_short", args, list(relaxed_qp(*args, iterations=QP_ITERATIONS - 4)))
    worst = 0.0
    for trial in range(300):
        F_t, U, hi, lo, rho = _random_qp(rng, trial)
        for fn in (cbf_qp(), short):
            F, s, res = (np.asarray(v).ravel() for v in fn(F_t, U, hi, lo, A, b, rho, [0, 0, 7.46]))
            assert res[0] <= 1e-8
            assert np.all(A @ F <= b + 1e-9)
        F_ref, _ = _clarabel(F_t, U, hi, lo, A, b, rho)
        J, J_ref = _objective(F, F_t, U, hi, lo, rho), _objective(F_ref, F_t, U, hi, lo, rho)
        assert J <= J_ref * (1 + 1e-9) + 1e-9
        worst = max(worst, float(np.abs(F - F_ref).max()))
    assert worst <= 1e-5


def test_qp_skipping_converged_steps_is_the_fixed_iteration_solver_to_the_bit(rng):
    """cbf_qp (the steps after convergence skipped: Switches) returns what relaxed_qp's
    QP_ITERATIONS straight-line steps return, bit for bit, on 200 random slab sets (far infeasible
    ones and ten-times-too-large nominal forces among them); most of them converge early, so the
    skip is taken (counted: the residual after QP_ITERATIONS - 4 steps is already below TOL)."""
    from toolkit.laws.cbf import TOL
    A, b = input_polytope(math.radians(45), 3.7, 15.3)
    args = _qp_args()
    fixed = ca.Function("qp_fixed", args, list(relaxed_qp(*args)))
    early = ca.Function("qp_early", args, [relaxed_qp(*args, iterations=QP_ITERATIONS - 4)[2]])
    skipped = 0
    for trial in range(200):
        F_t, U, hi, lo, rho = _random_qp(rng, trial)
        x = (F_t, U, hi, lo, A, b, rho, [0, 0, 7.46])
        for got, want in zip(cbf_qp()(*x), fixed(*x)):
            assert np.array_equal(np.asarray(got), np.asarray(want)), trial
        skipped += float(early(*x)) <= TOL
    assert skipped >= 100


# --- the filter -----------------------------------------------------------------------------------

def _nominal_force(name, scenario, obs):
    ctl = make_controller(name, scenario)
    return np.asarray(ctl.law(obs, ctl.z0, ctl.p)[0]).ravel()


@pytest.mark.parametrize("nominal", ["proposed", "lqr", "pid"])
def test_filter_is_inactive_when_the_nominal_is_safe(rng, case2, nominal):
    """Near the set point (small speeds and swing) every row holds at F_nom: F = F_nom to 1e-9
    (exactly: no QP is solved) and the signals say inactive, for the wrapped law as a whole."""
    wrapped = make_controller(nominal + "+cbf", case2)
    bare = make_controller(nominal, case2)
    nz = bare.z0.size
    for _ in range(30):
        x = _random_state(rng, position=0.2, speed=0.1, swing=0.1, rate=0.1)
        obs = obs_from_design(x, 0.9)
        F_nom = np.asarray(bare.law(obs, bare.z0, bare.p)[0]).ravel()
        F, z_dot = (np.asarray(v).ravel() for v in wrapped.law(obs, wrapped.z0, wrapped.p))
        assert np.abs(F - F_nom).max() <= 1e-9
        np.testing.assert_array_equal(F, F_nom)
        assert np.all(z_dot[nz:] == 0.0)  # every signal stays 0: cbf_active, slack, correction, residual


def _near_wall(rng, q, axis, sign):
    """A state 0.12-0.18 m inside a wall of the filter's box, moving outward at 0.4-0.6 m/s (inside
    {psi_1 >= 0}: the rows can hold)."""
    x = _random_state(rng, position=0.1, speed=0.05, swing=0.1, rate=0.1)
    Y = q[CBF_P.k_c][axis] - q[CBF_P.margin][axis]
    x[DESIGN.R_b.start + axis] = sign * (Y - rng.uniform(0.12, 0.18))
    x[DESIGN.R_b_dot.start + axis] = sign * rng.uniform(0.4, 0.6)
    return x


def test_filter_near_the_walls_satisfies_its_rows(rng, case2, q):
    """At seeded states near each wall, moving outward: the nominal force ('energy', no barrier)
    violates a row, the
    filter changes it, and its F satisfies every HOCBF row (re-checked with NumPy from the design
    model) and the inner loop's limits (tilt, F_z, |F|) to 1e-8, unrelaxed, and is the QP's
    optimum (Clarabel on the same rows, to 1e-6 N)."""
    theta, f_min, f_total = q[CBF_P.max_tilt], None, q[CBF_P.f_total]
    A = np.asarray(q[CBF_P.A_u]).reshape(N_INPUT, 3, order="F")
    b = q[CBF_P.b_u]
    f_min = -b[8]
    active = 0
    for axis in range(3):
        for sign in (1, -1):
            for _ in range(3):
                x = _near_wall(rng, q, axis, sign)
                obs = obs_from_design(x, 0.9)
                F_nom = _nominal_force("energy", case2, obs)
                F, sig = (np.asarray(v).ravel() for v in cbf_filter()(obs, F_nom, q))
                active += sig[SIGNALS.index("cbf_active")] == 1
                assert sig[SIGNALS.index("cbf_slack")] <= 1e-9
                assert np.all(_numpy_face_values(x, F, q, 0.9) >= -1e-8)
                assert F[2] >= f_min - 1e-8
                assert math.hypot(F[0], F[1]) <= math.tan(theta) * F[2] + 1e-8
                assert np.linalg.norm(F) <= f_total + 1e-8
                if sig[0] == 1:
                    U, hi, lo = (np.asarray(v) for v in cbf_rows()(obs, q))
                    F_t = np.asarray(delivered_force(F_nom, q)).ravel()
                    F_ref, _ = _clarabel(F_t, U, hi.ravel(), lo.ravel(), A, b, q[CBF_P.rho0] * (f_total + np.linalg.norm(F_t)))
                    assert np.abs(F - F_ref).max() <= 1e-6
    assert active == 18  # every state engages the filter (the test is not vacuous)


def _least_violating(F_t, U, hi, lo, A, b):
    """The smallest total row violation over the input polytope (an LP), then the force nearest
    F_t among those (independent of the filter's penalty formulation)."""
    F, s = cp.Variable(3), cp.Variable(U.shape[0])
    rows = [U @ F - s <= hi, -U @ F - s <= lo, s >= 0, A @ F <= b]
    v = cp.Problem(cp.Minimize(cp.sum(s)), rows).solve(solver="CLARABEL")
    cp.Problem(cp.Minimize(cp.sum_squares(F - F_t)), rows + [cp.sum(s) <= v + 1e-9]).solve(solver="CLARABEL")
    return v, F.value


@pytest.mark.parametrize("conflict", ["input", "rows"])
def test_conflicting_rows_fall_back_to_the_least_violating_force(case2, q, conflict):
    """Rows that cannot all hold never raise: the filter returns the input-feasible force of least
    total violation (equal to an LP's minimum), nearest the nominal's among those, and reports the
    relaxation (cbf_slack > 0). 'input': rising fast at the top wall needs less than F_z,min;
    'rows': braking at the x wall swings the payload past alpha_max."""
    x = np.zeros(DESIGN.size)
    if conflict == "input":
        x[DESIGN.R_b] = [0.0, 0.0, 0.6]
        x[DESIGN.R_b_dot] = [0.0, 0.0, 1.5]
    else:
        x[DESIGN.R_b] = [0.6, 0.0, 0.0]
        x[DESIGN.R_b_dot] = [1.0, 0.0, 0.0]
        x[DESIGN.alpha], x[DESIGN.alpha_dot] = math.radians(50), 3.0  # the rows conflict even without input limits
    obs = obs_from_design(x, 0.9)
    F_nom = _nominal_force("lqr", case2, obs)
    F, sig = (np.asarray(v).ravel() for v in cbf_filter()(obs, F_nom, q))
    U, hi, lo = (np.asarray(v) for v in cbf_rows()(obs, q))
    hi, lo = hi.ravel(), lo.ravel()
    A = np.asarray(q[CBF_P.A_u]).reshape(N_INPUT, 3, order="F")
    b = q[CBF_P.b_u]
    v, F_ref = _least_violating(np.asarray(delivered_force(F_nom, q)).ravel(), U, hi, lo, A, b)
    assert v > 0.1  # the rows really conflict
    assert np.all(np.isfinite(F))
    assert np.all(A @ F <= b + 1e-9)  # the inner loop's limits stay hard
    UF = U @ F
    violation = np.maximum(0, np.maximum(UF - hi, -UF - lo))
    assert violation.sum() == pytest.approx(v, rel=1e-7)
    assert sig[SIGNALS.index("cbf_active")] == 1
    assert sig[SIGNALS.index("cbf_slack")] == pytest.approx(violation.max(), rel=1e-6)
    assert np.abs(F - F_ref).max() <= 1e-5


# --- the wrapped law --------------------------------------------------------------------------------

def test_wrapped_spec_keeps_what_still_holds(case2):
    """proposed+cbf: the nominal's domain margin and V on its own part of (s, p), the signals in
    z (frozen at 0 at the equilibrium), and the same linearisation at the set point (the filter is
    inactive in a neighbourhood of it)."""
    base, spec = spec_of("proposed"), spec_of("proposed+cbf")
    assert spec.name == "proposed+cbf" and spec.z_names == base.z_names + SIGNALS
    assert spec.logged_signals == base.logged_signals + SIGNALS
    assert not spec.gradient_tuning and not spec.tunable
    bare, ctl = make_controller("proposed", case2), make_controller("proposed+cbf", case2)
    np.testing.assert_array_equal(ctl.p[:bare.p.size], bare.p)
    obs = obs_from_design(np.r_[0.7, -0.2, 0.1, np.zeros(7)], 0.9)
    np.testing.assert_array_equal(np.asarray(ctl.domain_margin(obs, ctl.p)), np.asarray(bare.domain_margin(obs, bare.p)))
    pd = DesignModel.params_vector(case2.plant)
    x = np.r_[0.3, -0.2, 0.1, 0.2, -0.1, 0.1, 0.2, -0.3, 0.4, 0.1]
    s_bare, s_wrapped = np.r_[x, 0.9, 0.85], np.r_[x, 0.9, 0.85, 1.0, 2.0, 3.0, 4.0]
    assert spec.lyapunov().value(s_wrapped, ctl.p, pd) == base.lyapunov().value(s_bare, bare.p, pd)
    eq0, eq = base.equilibrium(bare.params, pd), spec.equilibrium(ctl.params, pd)
    assert eq.frozen == eq0.frozen + (True,) * len(SIGNALS)
    lin0 = closed_loop_linearisation(bare.law, bare.p, eq0.x, eq0.z, eq0.frozen, design_model(), pd)
    lin = closed_loop_linearisation(ctl.law, ctl.p, eq.x, eq.z, eq.frozen, design_model(), pd)
    np.testing.assert_allclose(lin.A, lin0.A, atol=1e-12)


@pytest.mark.parametrize("law", LAWS)
def test_compiled_matches_reference(law):
    """The wrapped laws run everywhere a law runs: the compiled loop (the QP inside its C) and the
    pin.aba reference loop agree <= 1e-8 on every array and signal, on a Case 2 start near the x
    wall moving outward, where the filter acts."""
    sc = load_scenario("case2", ["duration_s=3", "initial.quad_position=[0.55,0.0,0.0]", "initial.quad_velocity=[0.6,0.0,0.3]"])
    r = rollout(sc, law)
    assert r.engine == "compiled"
    ref = run_scenario(sc, law)
    assert_same(ref, r.trajectory)
    assert ref.signals["cbf_active"].max() == 1.0  # the filter acted
    assert ref.signals["cbf_residual"].max() <= 1e-8  # and its QP converged


def test_design_model_campaign_keeps_the_box():
    """Case 2 on the design model without mismatch (the proof's setting, continuous time): the
    same 8 samples leave the barrier box under 'energy' (no barrier) and never under
    'proposed+cbf'; every sample starts inside the filter's invariant set (h >= 0, psi_1 >= 0)."""
    overrides = ("verify.duration_s=4",)
    out = {}
    for law in ("energy", "proposed+cbf"):
        spec = CampaignSpec(case="case2", controller=law, plant="design", seed=0, samples=8, overrides=overrides)
        out[law] = run_serial(spec)
    assert [r["sample"] for r in out["energy"]] == [r["sample"] for r in out["proposed+cbf"]]
    assert sum(r["barrier_min_margin"] < 0 for r in out["energy"]) >= 3
    assert all(r["status"] == "finished" and r["barrier_min_margin"] > 0 for r in out["proposed+cbf"])
    sc = load_scenario("case2", list(overrides))
    ctl = make_controller("proposed+cbf", sc)
    q = ctl.p[ctl.p.size - CBF_P.size:]
    box = sampling.SamplingBox.from_scenario(sc)
    for smp in sampling.samples(sc, box, "design", 0, 8):
        x = np.zeros(DESIGN.size)
        x[DESIGN.R_b], x[DESIGN.R_b_dot] = smp.quad_position, smp.quad_velocity
        x[DESIGN.alpha], x[DESIGN.beta] = smp.swing
        x[DESIGN.alpha_dot], x[DESIGN.beta_dot] = smp.swing_rate
        h, psi = cbf_margins()(obs_from_design(x, smp.plant["cable.rest_length"]), q)
        assert np.all(np.asarray(h) >= 0) and np.all(np.asarray(psi) >= 0)


# --- bad input ---------------------------------------------------------------------------------------

def test_unknown_or_unwrappable_law_is_refused():
    with pytest.raises(QuadloadError, match="unknown controller 'nope'"):
        spec_of("nope+cbf")
    with pytest.raises(QuadloadError, match="CasADi law"):
        spec_of("nmpc+cbf")


@pytest.mark.parametrize("override, match", [
    ("cbf.box_margin_m=[0.0,0.01,0.01]", r"cbf.box_margin_m\[0\]' = 0 is out of range: must be > 0"),
    ("cbf.gamma=[-1,5]", r"cbf.gamma\[0\]' = -1 is out of range: must be > 0"),
    ("cbf.force_error_N=[0.3,0.3,-1,0.3,0.3]", r"cbf.force_error_N\[2\]' = -1 is out of range"),
])
def test_bad_table_is_refused_at_load(override, match):
    with pytest.raises(QuadloadError, match=match):
        load_scenario("case2", [override])


@pytest.mark.parametrize("override, match", [
    ("cbf.thrust_fraction=0.4", "thrust limit .* cannot hold the hover force"),
    ("cbf.force_error_N=[0.3,0.3,20,0.3,0.3]", r"force_error_N\[2\]' = 20 N: at hover over the set point the filter's z\+ row"),
    ("cbf.box_margin_m=[0.85,0.01,0.01]", r"box_margin_m\[0\]' = 0.85 m leaves the set point outside"),
    ("inner_loop.min_vertical_force=8", "minimum vertical force 8 N .* must be below the hover force"),
])
def test_limits_the_filter_cannot_meet_at_the_set_point_are_refused(override, match):
    """Refused when the controller is built (before anything runs), naming the limit."""
    sc = load_scenario("case2", [override])
    with pytest.raises(QuadloadError, match=match):
        make_controller("proposed+cbf", sc)


# --- along a reference ------------------------------------------------------------------------

def test_the_filters_box_follows_the_corridor(rng):
    """A wrapped law that tracks through its reference slot (proposed) is filtered in the active
    corridor box: its faces are hi - delta - R_b and R_b - lo - delta, computed here from the box
    directly (not from the centre and half-width the filter uses), at seeded states and boxes."""
    sc = load_scenario("transport")
    ctl = make_controller("proposed+cbf", sc)
    inner = spec_of("proposed")
    n_p = ctl.p.size - CBF_P.size
    q0 = ctl.p[n_p:]
    delta = q0[CBF_P.margin]
    p_sym = ca.MX.sym("p", ctl.p.size)
    q_sym = corridor_parameters(p_sym[n_p:], p_sym[:n_p][inner.reference])
    obs_sym = ca.MX.sym("obs", OBS.size)
    h_sym, _ = cbf_margins()(obs_sym, q_sym)
    faces = ca.Function("faces", [obs_sym, p_sym], [h_sym])
    for _ in range(20):
        lo, hi = rng.uniform(-3, 2, 3), None
        hi = lo + rng.uniform(1.0, 4.0, 3)
        r = np.zeros(REFERENCE.size)
        r[REFERENCE.R_d] = (lo + hi) / 2
        r[REFERENCE.box_lo], r[REFERENCE.box_hi] = lo, hi
        p = ctl.p.copy()
        p[inner.reference] = r
        x = np.zeros(DESIGN.size)
        x[DESIGN.R_b] = lo + rng.uniform(0, 1, 3) * (hi - lo)
        x[DESIGN.alpha], x[DESIGN.beta] = rng.uniform(-0.5, 0.5, 2)
        h = np.asarray(faces(obs_from_design(x, 0.9), p)).ravel()
        R_b = x[DESIGN.R_b]
        for i in range(3):
            assert h[2 * i] == pytest.approx(hi[i] - delta[i] - R_b[i], abs=1e-12)
            assert h[2 * i + 1] == pytest.approx(R_b[i] - lo[i] - delta[i], abs=1e-12)


def test_the_filter_acts_at_a_corridor_wall_the_set_points_box_does_not_have():
    """Heading for the wall of the transport's second box (x <= 12.6 m) at 2 m/s, 0.15 m inside
    its tightened face: the filtered law steps in (cbf_active, the command changed), and its
    command is the filter's in that box; the task's box |x| < k_c,x lets the nominal through."""
    sc = load_scenario("transport")
    ctl, bare = make_controller("proposed+cbf", sc), make_controller("proposed", sc)
    n_p = ctl.p.size - CBF_P.size
    q0 = ctl.p[n_p:].copy()
    t = 15.0
    r = sc.reference.sample(t)[0]
    lo, hi = r[REFERENCE.box_lo], r[REFERENCE.box_hi]
    assert hi[0] == 12.6 and sc.task.k_c[0] > hi[0] + 1
    x = np.zeros(DESIGN.size)
    x[DESIGN.R_b] = r[REFERENCE.R_d]
    x[DESIGN.R_b.start] = hi[0] - q0[CBF_P.margin][0] - 0.15
    x[DESIGN.R_b_dot.start] = 2.0
    obs = np.asarray(obs_from_design(x, sc.plant.static_cable_length)).ravel()
    for c in (ctl, bare):
        c.reset()
        c.track(t, r)
    F, F_nom = ctl(t, obs), bare(t, obs)
    assert ctl.signals()[list(ctl.signal_names).index("cbf_active")] == 1.0 and np.abs(F - F_nom).max() > 0.1
    q_box = q0.copy()
    q_box[CBF_P.k_c], q_box[CBF_P.box_centre] = (hi - lo) / 2, (hi + lo) / 2
    F_box, sig = cbf_filter()(obs, F_nom, q_box)
    np.testing.assert_allclose(np.asarray(F_box).ravel(), F, rtol=0, atol=1e-12)
    _, sig_static = cbf_filter()(obs, F_nom, q0)  # the task's box, centred on the origin
    assert float(sig[0]) == 1.0 and float(sig_static[0]) == 0.0


def test_proposed_cbf_tracks_the_transport_reference():
    """Through the turn (14 s, no air) on the pin.aba loop: the filtered law finishes, follows the
    reference like the bare law, and keeps inside every corridor box."""
    sc = load_scenario("transport", ["duration_s=14", "wind.drag=false"])
    traj = run_scenario(sc, "proposed+cbf")
    assert traj.status.value == "finished", traj.reason
    R = sc.reference.sample(traj.t)
    err = np.linalg.norm(traj.quad_position - R[:, REFERENCE.R_d], axis=1)
    assert err.max() < 0.3, err.max()
    margin = np.minimum(traj.quad_position - R[:, REFERENCE.box_lo], R[:, REFERENCE.box_hi] - traj.quad_position)
    assert margin.min() > 0


def test_a_filter_box_that_excludes_the_reference_is_refused():
    with pytest.raises(QuadloadError, match=r"cbf.box_margin_m\[1\]' = 0.5 m: the filter's box excludes the reference at t = "):
        make_controller("proposed+cbf", load_scenario("transport", ["cbf.box_margin_m=0.1,0.5,0.1"]))
