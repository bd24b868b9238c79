"""Optimisation-based design: known answers, gradients, and bad input."""

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

from toolkit.controllers.lqr import hover_point, linearise
from toolkit.design.optimise import gradient_tune
from toolkit.errors import QuadloadError
from toolkit.scenario import load_scenario


def _rollout_cost(A, B, Q, R, x0s, T, dt):
    """J(K) = sum over x0 of the integral of x^T Q x + u^T R u, u = -K x, RK4 (cost as a state)."""
    n, m = B.shape
    k = ca.MX.sym("K", m * n)
    K = ca.reshape(k, m, n)
    x, c = ca.MX.sym("x", n), ca.MX.sym("c")

    def f(xx):
        u = -K @ xx
        return ca.vertcat(A @ xx + B @ u, ca.bilin(Q, xx, xx) + ca.bilin(R, u, u))

    s = ca.vertcat(x, c)
    k1 = f(s[:n])
    k2 = f(s[:n] + dt / 2 * k1[:n])
    k3 = f(s[:n] + dt / 2 * k2[:n])
    k4 = f(s[:n] + dt * k3[:n])
    nxt = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    step = ca.Function("step", [s, k], [nxt])
    roll = step.mapaccum(int(round(T / dt)))
    total = 0
    for x0 in x0s:
        out = roll(ca.vertcat(ca.DM(x0), 0), k)
        total += out[-1, -1]
    return ca.Function("J", [k], [total])


def test_tuning_a_state_feedback_recovers_the_lqr_gain():
    """Known answer: on a linear plant (the design model's x-alpha subsystem linearised at hover)
    with a quadratic cost, summed over initial states that span the state space, the tuned static
    gain is the Riccati gain, to 1 %."""
    from toolkit.design_model import design_model
    from toolkit.params import load_plant_params
    from toolkit.state import DESIGN

    p = load_plant_params()
    d = design_model()
    x_ref, F_ref, pd = hover_point(d, p, np.zeros(3))
    A, B = linearise(d, x_ref, F_ref, pd)
    idx = [DESIGN.R_b.start, DESIGN.alpha, DESIGN.R_b_dot.start, DESIGN.alpha_dot]
    A, B = A[np.ix_(idx, idx)], B[idx, :1]
    Q, R = np.diag([1.0, 5.0, 0.5, 0.2]), np.array([[0.5]])
    K_lqr = np.linalg.solve(R, B.T @ scipy.linalg.solve_continuous_are(A, B, Q, R))
    J = _rollout_cost(ca.DM(A), ca.DM(B), ca.DM(Q), ca.DM(R), list(np.eye(4)), T=25.0, dt=0.01)
    K0 = 0.5 * K_lqr.ravel(order="F") + np.array([0.3, -0.5, 0.2, 0.1])
    res = gradient_tune(J, None, K0, np.full(4, -50.0), np.full(4, 50.0), max_iter=200, tol=1e-12)
    K = res.theta.reshape(1, 4, order="F")
    assert np.abs(K - K_lqr).max() <= 0.01 * np.abs(K_lqr).max(), (K, K_lqr)
    assert res.iterations > 0 and res.evaluations > 0


@pytest.mark.parametrize("override, message", [
    ("design.proposed.k_b=[0.8, 0.9]", "excludes the starting gain k_b\\[0\\] = 0.7"),
    ("design.proposed.k_d=[1.0, 1.0]", "empty range"),
    ("design.w_swing=-1", "'design.w_swing' = -1 is out of range: must be >= 0"),
])
def test_bad_design_tables(override, message):
    from toolkit.design.spec import design_spec

    with pytest.raises(QuadloadError, match=message):
        design_spec(load_scenario("case1", [override]), "proposed")
