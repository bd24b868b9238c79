"""Lyapunov candidates as CasADi Functions, and V_dot two ways.

The Lyapunov state is s = (x, L, z): the design state x (:data:`toolkit.state.DESIGN`), the cable
length L [m] (constant on the design model, measured from geometry on the multibody) and the
controller's internal state z (L_hat for ``proposed``). V(s; p) with p the controller's parameter
vector (gains, set point, masses).

``proposed`` (the note's eq. 32):
    V = 1/2 M R_b_dot^T K_b R_b_dot + 1/2 m R_h_dot^T K_h R_h_dot + k_h,z m g L (1 - cos a cos b)
        + sum_i k_f,i B_i(e_i) + (L - L_hat)^2 / (2 lambda)
``energy``: the same with B_i = e_i^2 / 2 and no estimation term (L_hat is fixed).
``lqr``: V = (x - x*)^T P (x - x*), P the Riccati solution.

Along any motion, V_dot = grad V . s_dot, with s_dot supplied by a plant (the design model here,
:func:`vdot_design`; the multibody plant in :mod:`verification.rollout`); the second computation,
the finite difference of V along the trajectory, is :func:`verification.rollout.step_gap`.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from toolkit.controllers.energy_blf import ENERGY_P, barrier_potential
from toolkit.design_model import eta_alpha, eta_beta
from toolkit.errors import QuadloadError
from toolkit.state import DESIGN, OBS, Layout


@dataclass(frozen=True)
class Lyapunov:
    """V and its gradient over s = (x, L, z), for one controller (parameters are an input)."""

    name: str
    layout: Layout  # of s
    V: ca.Function  # (s, p) -> V
    grad: ca.Function  # (s, p) -> dV/ds (row)

    def value(self, s: np.ndarray, p: np.ndarray) -> float:
        return float(self.V(s, p))


def s_layout(nz: int) -> Layout:
    return Layout(f"lyapunov_state_{nz}", [("x", DESIGN.size), ("L", 1)] + ([("z", nz)] if nz else []))


def _energy_terms(s, p, layout, barrier: bool, adaptive: bool):
    x, L = s[layout.x], s[layout.L]
    M, m, g = p[ENERGY_P.M], p[ENERGY_P.m], p[ENERGY_P.g]
    k_b, k_h, k_f = p[ENERGY_P.k_b], p[ENERGY_P.k_h], p[ENERGY_P.k_f]
    R_d, k_c = p[ENERGY_P.R_d], p[ENERGY_P.k_c]
    a, b = x[DESIGN.alpha], x[DESIGN.beta]
    V_b = x[DESIGN.R_b_dot]
    V_h = V_b + L * (x[DESIGN.alpha_dot] * eta_alpha(a, b) + x[DESIGN.beta_dot] * eta_beta(a, b))
    e = x[DESIGN.R_b] - R_d
    B = barrier_potential(e, R_d, k_c) if barrier else 0.5 * e**2
    V = (0.5 * M * ca.dot(V_b, k_b * V_b) + 0.5 * m * ca.dot(V_h, k_h * V_h)
         + k_h[2] * m * g * L * (1 - ca.cos(a) * ca.cos(b)) + ca.dot(k_f, B))
    if adaptive:
        V = V + (L - s[layout.z][0]) ** 2 / (2 * p[ENERGY_P.lam])
    return V


def energy_lyapunov(barrier: bool, adaptive: bool) -> Lyapunov:
    """V of ``proposed`` (barrier, adaptive) or ``energy`` (neither)."""
    lay = s_layout(1)
    s, p = ca.SX.sym("s", lay.size), ca.SX.sym("p", ENERGY_P.size)
    V = _energy_terms(s, p, lay, barrier, adaptive)
    name = "proposed" if barrier else "energy"
    return Lyapunov(
        name=name, layout=lay,
        V=ca.Function(f"V_{name}", [s, p], [V], ["s", "p"], ["V"]),
        grad=ca.Function(f"dV_{name}", [s, p], [ca.jacobian(V, s)], ["s", "p"], ["dV_ds"]),
    )


def quadratic_lyapunov(P: np.ndarray, x_ref: np.ndarray, name: str = "lqr") -> Lyapunov:
    """V = (x - x*)^T P (x - x*) (the controller state z is empty)."""
    lay = s_layout(0)
    s, p = ca.SX.sym("s", lay.size), ca.SX.sym("p", 0)
    dx = s[lay.x] - ca.DM(x_ref)
    V = ca.bilin(ca.DM(P), dx, dx)
    return Lyapunov(
        name=name, layout=lay,
        V=ca.Function(f"V_{name}", [s, p], [V], ["s", "p"], ["V"]),
        grad=ca.Function(f"dV_{name}", [s, p], [ca.jacobian(V, s)], ["s", "p"], ["dV_ds"]),
    )


def lyapunov_for(controller) -> tuple[Lyapunov, np.ndarray]:
    """The candidate V of a built controller and the parameter vector to evaluate it with."""
    if controller.name == "proposed":
        return energy_lyapunov(True, True), controller.p
    if controller.name == "energy":
        return energy_lyapunov(False, False), controller.p
    if controller.name == "lqr":
        d = controller.design
        return quadratic_lyapunov(d.P, d.x_ref), np.zeros(0)
    raise QuadloadError(f"no Lyapunov candidate for controller '{controller.name}'; valid: proposed, energy, lqr")


def obs_from_design(x, L):
    """The observation a controller sees when the plant is the design model (level quad)."""
    o = ca.SX.zeros(OBS.size) if isinstance(x, ca.SX) else ca.MX.zeros(OBS.size)
    for name in ("R_b", "R_b_dot", "alpha", "beta", "alpha_dot", "beta_dot"):
        o[getattr(OBS, name)] = x[getattr(DESIGN, name)]
    o[OBS.L] = L
    return o


def design_closed_loop(controller, design) -> ca.Function:
    """``cl(x, z, p_design) -> (x_dot, z_dot)``: the design model under the controller's law
    (continuous time: the force is the law's output at the current state)."""
    nz = controller.z0.size
    x, z, pd = ca.SX.sym("x", DESIGN.size), ca.SX.sym("z", nz), ca.SX.sym("p_design", 4)
    F, z_dot = controller.law(obs_from_design(x, pd[2]), z, ca.DM(controller.p))
    return ca.Function("design_closed_loop", [x, z, pd], [design.f(x, F, pd), z_dot], ["x", "z", "p_design"], ["x_dot", "z_dot"])


def vdot_design(controller, design) -> ca.Function:
    """``vdot(x, z, p_design) -> (V, V_dot)`` on the design model: V_dot = grad V . (x_dot, 0, z_dot)."""
    lyap, p = lyapunov_for(controller)
    cl = design_closed_loop(controller, design)
    nz = controller.z0.size
    x, z, pd = ca.SX.sym("x", DESIGN.size), ca.SX.sym("z", nz), ca.SX.sym("p_design", 4)
    s = ca.vertcat(x, pd[2], z)
    xd, zd = cl(x, z, pd)
    s_dot = ca.vertcat(xd, 0, zd)
    # V_dot = grad V . s_dot
    vdot = lyap.grad(s, ca.DM(p)) @ s_dot
    return ca.Function("vdot_design", [x, z, pd], [lyap.V(s, ca.DM(p)), vdot], ["x", "z", "p_design"], ["V", "V_dot"])
