"""The paper's position controller (energy method + integral barrier Lyapunov function + adaptive
cable length, eqs. 18-29) and its energy-only ablation, in the note's closed form.

Gains: K_b = diag(k_b), K_h = diag(k_h) (energy weights), K_d = diag(k_d) (damping, Table 1's
k_x, k_y, k_z), K_f = diag(k_f) (barrier weight), k_c (barrier half-widths), lambda (adaptation
gain), set point R_d, e = R_b - R_d, c = m/(M+m), D = K_b - K_h, A = K_b - c D eta eta^T:

    grad B_i = e_i k_c,i^2 / (k_c,i^2 - R_b,i^2)                  (integral barrier, eq. 22)
    W = (M k_b,z + m k_h,z) g e3 - K_f grad B - K_d R_b_dot
    F = A^-1 (W - c M L_hat |eta_dot|^2 D eta)                      (eqs. 19, 27, solved explicitly)
    dL_hat/dt = Proj[L_min, L_max](lambda c M |eta_dot|^2 R_b_dot^T D eta)    (eqs. 20-21)

``energy`` (the family of the paper's reference [27]): the same law with B_i = e_i^2 / 2
(grad B = e) and L_hat fixed at ``L_nominal``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from toolkit.controllers.base import CasadiLawController, check_keys, gains
from toolkit.design_model import eta
from toolkit.errors import QuadloadError
from toolkit.state import OBS, Layout

ENERGY_P = Layout(
    "energy_law_params",
    [("k_b", 3), ("k_h", 3), ("k_d", 3), ("k_f", 3), ("k_c", 3), ("lam", 1), ("R_d", 3),
     ("M", 1), ("m", 1), ("g", 1), ("L_min", 1), ("L_max", 1)],
)
CONTROLLER_KEYS = ("k_b", "k_h", "k_d", "k_f", "lambda", "L_hat0", "L_min", "L_max", "L_nominal")


def barrier_gradient(e, R_d, k_c):
    """d B_i / d e_i = e_i k_c,i^2 / (k_c,i^2 - (e_i + R_d,i)^2), elementwise."""
    R_b = e + R_d
    return e * k_c**2 / (k_c**2 - R_b**2)


def barrier_potential(e, R_d, k_c):
    """B_i(e_i) = integral_0^{e_i} s k^2 / (k^2 - (s + R_d)^2) ds in closed form, elementwise:
    P(R_d + e) - P(R_d), P(x) = -(k^2/2) ln(k^2 - x^2) - (R_d k / 2) ln((k + x)/(k - x))."""
    def P(x):
        return -(k_c**2 / 2) * ca.log(k_c**2 - x**2) - (R_d * k_c / 2) * ca.log((k_c + x) / (k_c - x))

    return P(R_d + e) - P(R_d)


def build_energy_law(barrier: bool, adaptive: bool, name: str) -> ca.Function:
    """``name(obs, z = [L_hat], p) -> (F, dL_hat/dt)`` with p in the :data:`ENERGY_P` layout."""
    obs, z, p = ca.SX.sym("obs", OBS.size), ca.SX.sym("z", 1), ca.SX.sym("p", ENERGY_P.size)
    k_b, k_h, k_d, k_f = p[ENERGY_P.k_b], p[ENERGY_P.k_h], p[ENERGY_P.k_d], p[ENERGY_P.k_f]
    k_c, lam, R_d = p[ENERGY_P.k_c], p[ENERGY_P.lam], p[ENERGY_P.R_d]
    M, m, g = p[ENERGY_P.M], p[ENERGY_P.m], p[ENERGY_P.g]
    L_hat = z[0]
    R_b, V_b = obs[OBS.R_b], obs[OBS.R_b_dot]
    a, b, ad, bd = obs[OBS.alpha], obs[OBS.beta], obs[OBS.alpha_dot], obs[OBS.beta_dot]
    n = eta(a, b)
    eta_dot_sq = ad**2 * ca.cos(b) ** 2 + bd**2
    c = m / (M + m)
    D = k_b - k_h  # diagonal of K_b - K_h
    e = R_b - R_d
    grad_B = barrier_gradient(e, R_d, k_c) if barrier else e
    W = ca.vertcat(0, 0, (M * k_b[2] + m * k_h[2]) * g) - k_f * grad_B - k_d * V_b
    A = ca.diag(k_b) - c * (D * n) @ n.T  # K_b - c D eta eta^T
    F = ca.solve(A, W - c * M * L_hat * eta_dot_sq * (D * n))
    rate = lam * c * M * eta_dot_sq * ca.dot(V_b, D * n)
    if adaptive:
        # projection: no update that would cross a bound
        rate = ca.if_else(ca.logic_and(L_hat <= p[ENERGY_P.L_min], rate < 0), 0,
                          ca.if_else(ca.logic_and(L_hat >= p[ENERGY_P.L_max], rate > 0), 0, rate))
    else:
        rate = ca.SX(0)
    return ca.Function(name, [obs, z, p], [F, rate], ["obs", "z", "p"], ["F", "z_dot"])


_LAWS: dict[tuple[bool, bool], ca.Function] = {}


def energy_law(barrier: bool, adaptive: bool) -> ca.Function:
    """The law Function (built once per variant)."""
    key = (barrier, adaptive)
    if key not in _LAWS:
        _LAWS[key] = build_energy_law(barrier, adaptive, "proposed_law" if barrier else "energy_law")
    return _LAWS[key]


def energy_params(scenario, system) -> tuple[np.ndarray, dict[str, float]]:
    """(p vector, scalar settings) of the [controller] table, validated."""
    t = scenario.table("controller")
    check_keys(t, "controller", CONTROLLER_KEYS)
    P = system.params
    k_c = np.asarray(scenario.task.k_c)
    p = ENERGY_P.pack(
        k_b=gains(t, "controller", "k_b", 3), k_h=gains(t, "controller", "k_h", 3),
        k_d=gains(t, "controller", "k_d", 3), k_f=gains(t, "controller", "k_f", 3),
        k_c=k_c, lam=gains(t, "controller", "lambda", 1)[0], R_d=np.asarray(scenario.task.set_point),
        M=P.quad_mass, m=P.payload_mass, g=P.gravity,
        L_min=gains(t, "controller", "L_min", 1)[0], L_max=gains(t, "controller", "L_max", 1)[0],
    )
    L_hat0 = gains(t, "controller", "L_hat0", 1)[0]
    L_nominal = gains(t, "controller", "L_nominal", 1)[0]
    lo, hi = p[ENERGY_P.L_min], p[ENERGY_P.L_max]
    if not lo < hi:
        raise QuadloadError(f"scenario 'controller.L_min' = {lo:g} must be < 'controller.L_max' = {hi:g}")
    if not lo <= L_hat0 <= hi:
        raise QuadloadError(f"scenario 'controller.L_hat0' = {L_hat0:g} is out of range: must be in [L_min, L_max] = [{lo:g}, {hi:g}]")
    return p, {"L_hat0": L_hat0, "L_nominal": L_nominal}


def barrier_domain(k_c: np.ndarray):
    """The barrier law is defined only inside the box |R_b,i| < k_c,i."""
    def check(obs: np.ndarray) -> str | None:
        R_b = obs[OBS.R_b]
        for i, axis in enumerate("xyz"):
            if not abs(R_b[i]) < k_c[i]:
                return f"barrier box left: |{axis}| = {abs(R_b[i]):.4f} m >= k_c,{axis} = {k_c[i]:g} m (the barrier law is undefined there)"
        return None

    return check


_DOMAIN: list[ca.Function] = []


def barrier_domain_margin() -> ca.Function:
    """``barrier_domain_margin(obs, p) -> k_c - |R_b|`` [m] (3): the barrier law's domain
    (:func:`barrier_domain`) as a Function, k_c from p (:data:`ENERGY_P`); inside iff all > 0."""
    if not _DOMAIN:
        obs, p = ca.SX.sym("obs", OBS.size), ca.SX.sym("p", ENERGY_P.size)
        margin = p[ENERGY_P.k_c] - ca.fabs(obs[OBS.R_b])
        _DOMAIN.append(ca.Function("barrier_domain_margin", [obs, p], [margin], ["obs", "p"], ["margin"]))
    return _DOMAIN[0]


def make_proposed(scenario, system) -> CasadiLawController:
    p, s = energy_params(scenario, system)
    return CasadiLawController(
        "proposed", energy_law(True, True), p, np.array([s["L_hat0"]]), 1.0 / scenario.rates.position_hz,
        z_names=("L_hat",), z_lower=np.array([p[ENERGY_P.L_min]]), z_upper=np.array([p[ENERGY_P.L_max]]),
        domain=barrier_domain(np.asarray(scenario.task.k_c)), domain_margin=barrier_domain_margin(),
    )


def make_energy(scenario, system) -> CasadiLawController:
    p, s = energy_params(scenario, system)
    return CasadiLawController(
        "energy", energy_law(False, False), p, np.array([s["L_nominal"]]), 1.0 / scenario.rates.position_hz,
        z_names=("L_hat",), logged=(),
    )
