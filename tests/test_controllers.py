"""The controllers' laws against the derivation and the design model."""

import casadi as ca
import numpy as np
import pytest

from toolkit.errors import QuadloadError
from toolkit.laws import make_controller
from toolkit.laws.energy import ENERGY_P
from toolkit.model.design import DesignModel, design_model
from toolkit.model.kinematics import obs_from_design
from toolkit.model.layouts import DESIGN, DESIGN_PARAMS
from toolkit.model.linearise import closed_loop_linearisation
from toolkit.simulation.run import system_for
from toolkit.simulation.scenario import load_scenario
from verification.lyapunov import design_closed_loop, vdot_design


def _random_inside(rng, k_c, L_bounds):
    x = np.zeros(DESIGN.size)
    x[DESIGN.R_b] = rng.uniform(-0.9, 0.9, 3) * k_c
    x[DESIGN.alpha], x[DESIGN.beta] = rng.uniform(-1.3, 1.3, 2)
    x[DESIGN.R_b_dot] = rng.normal(0.0, 1.0, 3)
    x[DESIGN.alpha_dot], x[DESIGN.beta_dot] = rng.normal(0.0, 1.5, 2)
    L_hat = rng.uniform(L_bounds[0] + 0.05, L_bounds[1] - 0.05)
    return x, np.array([L_hat])


def test_vdot_equals_minus_damping_with_equal_kh(rng):
    """The derivation's check (eq. 35): with k_h equal on all axes, on the design model,
    V_dot = grad V . f = -R_b_dot^T K_d R_b_dot to 1e-9 at 60 seeded states (L_hat != L)."""
    sc = load_scenario("case1", ["controller.k_h=3,3,3"])
    sy = system_for(sc)
    ctl = make_controller("proposed", sc)
    vd = vdot_design(ctl, sy.design)
    k_d = ctl.p[ENERGY_P.k_d]
    worst = 0.0
    for _ in range(60):
        x, z = _random_inside(rng, np.asarray(sc.task.k_c), (ctl.p[ENERGY_P.L_min], ctl.p[ENERGY_P.L_max]))
        pd = DesignModel.params_vector(sy.params, rng.uniform(0.7, 1.2))
        _, vdot = vd(x, z, pd)
        want = -x[DESIGN.R_b_dot] @ (k_d * x[DESIGN.R_b_dot])
        worst = max(worst, abs(float(vdot) - want) / max(1.0, abs(want)))
    assert worst <= 1e-9


def test_vdot_not_sign_definite_with_table1_kh(rng):
    """With Table 1's k_h = (3, 3, 2.6) the payload term does not cancel (the note): V_dot differs
    from -R_b_dot^T K_d R_b_dot, and is positive at some states. This must show up, not be hidden."""
    sc = load_scenario("case1")
    sy = system_for(sc)
    ctl = make_controller("proposed", sc)
    vd = vdot_design(ctl, sy.design)
    gaps, positive = [], 0
    for _ in range(200):
        x, z = _random_inside(rng, np.asarray(sc.task.k_c), (0.5, 1.5))
        _, vdot = vd(x, z, DesignModel.params_vector(sy.params))
        gaps.append(abs(float(vdot) + x[DESIGN.R_b_dot] @ (ctl.p[ENERGY_P.k_d] * x[DESIGN.R_b_dot])))
        positive += float(vdot) > 1e-9
    assert max(gaps) > 1e-3
    assert positive > 0


def test_adaptive_law_stops_at_projection_bounds():
    sc = load_scenario("case1", ["controller.L_hat0=0.5", "controller.L_min=0.5"])
    sy = system_for(sc)
    ctl = make_controller("proposed", sc)
    cl = design_closed_loop(ctl, sy.design)
    # a state where the unprojected law would push L_hat down: find one by sampling
    rng = np.random.default_rng(7)
    pd = DesignModel.params_vector(sy.params)
    for _ in range(200):
        x, _ = _random_inside(rng, np.asarray(sc.task.k_c), (0.6, 1.4))
        _, zd_inside = cl(x, np.array([0.9]), pd)
        if float(zd_inside) < -1e-6:
            _, zd_at_bound = cl(x, np.array([0.5]), pd)
            assert float(zd_at_bound) == 0.0  # stopped at L_min
            break
    else:
        pytest.fail("no state with a decreasing L_hat found")
    # and the controller clips a forward-Euler step that would cross the bound: just above L_min,
    # at that state, a fast law steps below it unclipped
    sc = load_scenario("case1", ["controller.L_hat0=0.500001", "controller.L_min=0.5", "controller.lambda=1000"])
    ctl = make_controller("proposed", sc)
    obs = np.asarray(ca.Function("o", [xs := ca.SX.sym("x", DESIGN.size)], [obs_from_design(xs, pd[2])])(x)).ravel()
    _, z_dot = ctl.law(obs, ctl.z0, ctl.p)
    assert ctl.z0[0] + ctl.dt * float(z_dot) < 0.5  # unclipped, the step would cross L_min
    ctl.reset()
    ctl(0.0, obs)
    assert ctl.z[0] == 0.5


def _design_rollout(ctl, design, pd, x0, duration, dt):
    """RK4 on the design model with the force held over each control period (as the plant sees it)."""
    import casadi as ca

    from toolkit.model.kinematics import obs_from_design

    f = design.f
    x = x0.copy()
    ctl.reset()
    xs = ca.SX.sym("x", DESIGN.size)
    obs_fn = ca.Function("o", [xs], [obs_from_design(xs, pd[2])])
    Ls = []
    for k in range(int(round(duration / dt))):
        F = ctl(k * dt, np.asarray(obs_fn(x)).ravel())
        k1 = np.asarray(f(x, F, pd)).ravel()
        k2 = np.asarray(f(x + dt / 2 * k1, F, pd)).ravel()
        k3 = np.asarray(f(x + dt / 2 * k2, F, pd)).ravel()
        k4 = np.asarray(f(x + dt * k3, F, pd)).ravel()
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        Ls.append(ctl.z[0])
    return x, np.array(Ls)


def test_adaptive_length_from_a_wrong_guess_on_design_model():
    """L_hat from a wrong guess (0.5 m for the true 0.904 m), Case 1, design model: it moves toward
    the truth and never past it, but with Table 1's lambda = 1.1 it closes only a small part of the
    gap in 30 s (Case 1 barely excites the swing: |eta_dot|^2 stays tiny). A larger lambda shows
    the law is not an estimator: it keeps V_dot <= 0 but overshoots the true length (no
    persistent excitation). Both facts are in the README's findings."""
    sy = None
    results = {}
    for lam in (1.1, 1000.0):
        sc = load_scenario("case1", ["controller.L_hat0=0.5", "controller.L_min=0.3", f"controller.lambda={lam}"])
        sy = sy or system_for(sc)
        ctl = make_controller("proposed", sc)
        pd = DesignModel.params_vector(sy.params)
        x_end, L_hat = _design_rollout(ctl, sy.design, pd, np.zeros(DESIGN.size), 30.0, 1.0 / sc.rates.position_hz)
        assert np.abs(x_end[DESIGN.R_b] - np.asarray(sc.task.set_point)).max() < 0.05
        results[lam] = (L_hat, pd[2])
    L_hat, L = results[1.1]
    assert L_hat.min() >= 0.5 - 1e-12 and L_hat.max() < L and L_hat[-1] > 0.5  # toward the truth, never past it
    assert abs(L_hat[-1] - L) < abs(0.5 - L)
    assert abs(L_hat[-1] - L) > 0.9 * abs(0.5 - L)  # ...but it closes less than 10 % of the gap
    L_hat, L = results[1000.0]
    assert L_hat.max() > L + 0.3  # a faster law overshoots the truth by more than 0.3 m


@pytest.mark.parametrize("case", ["case1", "case2"])
@pytest.mark.parametrize("name", ["proposed", "energy", "pid", "lqr"])
def test_every_controller_reaches_its_set_point_on_the_multibody(case, name):
    from toolkit.simulation.run import run_scenario

    sc = load_scenario(case)
    traj = run_scenario(sc, name)
    assert traj.finished, traj.reason
    err = np.abs(traj.quad_position[-1000:] - np.asarray(sc.task.set_point)).max()
    assert err < 0.15, f"{name} on {case}: last second within {err:.3f} m of the set point"


def test_lqr_closed_loop_linearisation_is_stable():
    sc = load_scenario("case1")
    ctl = make_controller("lqr", sc)
    pd = DesignModel.params_vector(sc.plant)
    eq = ctl.spec.equilibrium(ctl.params, pd)
    A = closed_loop_linearisation(ctl.law, ctl.p, eq.x, eq.z, eq.frozen, design_model(), pd).A
    assert np.all(np.linalg.eigvals(A).real < -0.1)


@pytest.mark.parametrize("name", ["proposed", "pid", "lqr"])
def test_closed_loop_linearisation_equals_central_differences_of_the_closed_loop(name):
    """A and K_F (the Jacobian Function is built once per law and reused) against central
    differences of the closed loop evaluated numerically, f(x, law(obs(x), z, p)) and z_dot, at
    the law's equilibrium and at a seeded state beside it, twice each (the cached Function
    serves a second controller with other gains): 1e-6 relative to the largest entry."""
    sc = load_scenario("case1")
    pd = DesignModel.params_vector(sc.plant)
    rng = np.random.default_rng(4)
    for gains in ([], [{"proposed": "controller.k_b=0.8,0.7,0.9", "pid": "pid.k_p=0.7,0.7,1.0", "lqr": "lqr.R=0.3,0.3,0.3"}[name]]):
        ctl = make_controller(name, load_scenario("case1", gains))
        eq = ctl.spec.equilibrium(ctl.params, pd)
        free = [i for i, f in enumerate(eq.frozen) if not f]
        for shift in (np.zeros(DESIGN.size), 0.05 * rng.standard_normal(DESIGN.size)):
            x_ref = eq.x + shift
            lin = closed_loop_linearisation(ctl.law, ctl.p, x_ref, eq.z, eq.frozen, design_model(), pd)

            def closed_loop(w):
                x, z = w[:DESIGN.size], np.array(eq.z, float)
                z[free] = w[DESIGN.size:]
                F, z_dot = (np.asarray(v).ravel() for v in ctl.law(obs_from_design(x, pd[DESIGN_PARAMS.L]), z, ctl.p))
                return np.concatenate([np.asarray(design_model().f(x, F, pd)).ravel(), z_dot[free]]), F

            w0 = np.concatenate([x_ref, np.asarray(eq.z, float)[free]])
            A, K = np.zeros_like(lin.A), np.zeros_like(lin.K_F)
            for j in range(w0.size):
                h = 1e-6 * max(1.0, abs(w0[j]))
                up, down = w0.copy(), w0.copy()
                up[j] += h
                down[j] -= h
                (fu, Fu), (fd, Fd) = closed_loop(up), closed_loop(down)
                A[:, j], K[:, j] = (fu - fd) / (2 * h), (Fu - Fd) / (2 * h)
            assert np.abs(lin.A - A).max() <= 1e-6 * np.abs(A).max(), (name, np.abs(lin.A - A).max())
            assert np.abs(lin.K_F - K).max() <= 1e-6 * np.abs(K).max(), (name, np.abs(lin.K_F - K).max())


@pytest.mark.parametrize(
    "override, message",
    [
        ("controller.k_b=-0.7,0.6,0.85", "'controller.k_b[0]' = -0.7 is out of range: must be > 0"),
        ("controller.k_f=0,0.1,0.1", "'controller.k_f[0]' = 0 is out of range: must be > 0"),
        ("controller.lambda=0", "'controller.lambda[0]' = 0 is out of range: must be > 0"),
        ("controller.L_hat0=2.0", "'controller.L_hat0' = 2 is out of range: must be in [L_min, L_max]"),
        ("pid.k_p=0.6,-1,0.95", "'pid.k_p[1]' = -1 is out of range: must be > 0"),
        ("lqr.R=0.25,0,0.25", "'lqr.R[1]' = 0 is out of range: must be > 0"),
    ],
)
def test_bad_gains_are_rejected(override, message):
    """Before anything runs: a law's table is checked when the scenario loads, cross-field rules
    (L_hat0 within the projection bounds) when the controller is built."""
    name = {"controller": "proposed", "pid": "pid", "lqr": "lqr"}[override.split(".")[0]]
    with pytest.raises(QuadloadError) as err:
        make_controller(name, load_scenario("case1", [override]))
    assert message in str(err.value)
