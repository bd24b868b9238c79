"""Kinematics of the quad and the cable (the note's conventions: z up, ZYX Euler angles).

Each equation is one function here, used everywhere it applies. Every function takes CasADi
symbols (SX, MX, DM: the result is a CasADi column) or NumPy arrays / floats (vectorised:
the components stack along a new last axis), so the laws, the plants, the verification and the
reports compute the same formula.

    eta(alpha, beta)     = (sin a cos b, sin b, -cos a cos b)           paper eq. (7): quad -> payload
    eta_alpha            = d eta / d alpha = (cos a cos b, 0, sin a cos b),  |eta_alpha| = cos b
    eta_beta             = d eta / d beta  = (-sin a sin b, cos b, cos a sin b), unit length
    |eta_dot|^2          = alpha_dot^2 cos^2 b + beta_dot^2
    R(phi, theta, psi)   = Rz(psi) Ry(theta) Rx(phi), body -> world
    omega (body)         = E(phi, theta) Lambda_dot,  and its inverse (Euler rates from body rates)

:func:`design_from_obs` and :func:`obs_from_design` are the one pair of maps between the
observation (:data:`toolkit.model.layouts.OBS`) and the design-model state
(:data:`toolkit.model.layouts.DESIGN`).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from toolkit.model.layouts import DESIGN, OBS

_SYMBOLIC = (ca.SX, ca.MX, ca.DM)
# the observation fields that are design-state fields too (same name, same meaning)
SHARED_FIELDS = ("R_b", "alpha", "beta", "R_b_dot", "alpha_dot", "beta_dot")


def _symbolic(*xs) -> bool:
    return any(isinstance(x, _SYMBOLIC) for x in xs)


def _stack(*components):
    if _symbolic(*components):
        return ca.vertcat(*components)
    return np.stack(np.broadcast_arrays(*components), axis=-1)


def _sin_cos(x):
    if _symbolic(x):
        return ca.sin(x), ca.cos(x)
    return np.sin(x), np.cos(x)


def eta(alpha, beta):
    """Unit vector from quad to payload (paper eq. 7)."""
    sa, ca_ = _sin_cos(alpha)
    sb, cb = _sin_cos(beta)
    return _stack(sa * cb, sb, -ca_ * cb)


def eta_alpha(alpha, beta):
    """d eta / d alpha = (cos a cos b, 0, sin a cos b); |eta_alpha| = cos b."""
    sa, ca_ = _sin_cos(alpha)
    _, cb = _sin_cos(beta)
    return _stack(ca_ * cb, 0.0 * sa, sa * cb)


def eta_beta(alpha, beta):
    """d eta / d beta = (-sin a sin b, cos b, cos a sin b); unit length."""
    sa, ca_ = _sin_cos(alpha)
    sb, cb = _sin_cos(beta)
    return _stack(-sa * sb, cb, ca_ * sb)


def eta_dot_sq(beta, alpha_dot, beta_dot):
    """|eta_dot|^2 = alpha_dot^2 cos^2 beta + beta_dot^2 [1/s^2]."""
    _, cb = _sin_cos(beta)
    return alpha_dot**2 * cb**2 + beta_dot**2


def rotation_zyx(phi, theta, psi):
    """R = Rz(psi) Ry(theta) Rx(phi), body -> world (CasADi, 3 x 3)."""
    cf, sf, ct, st, cp, sp = ca.cos(phi), ca.sin(phi), ca.cos(theta), ca.sin(theta), ca.cos(psi), ca.sin(psi)
    return ca.vertcat(
        ca.horzcat(cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf),
        ca.horzcat(sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf),
        ca.horzcat(-st, ct * sf, ct * cf),
    )


def body_rates(euler, euler_dot):
    """omega (body) = E(phi, theta) Lambda_dot for ZYX Euler angles (CasADi)."""
    phi, theta = euler[0], euler[1]
    fd, td, pd = euler_dot[0], euler_dot[1], euler_dot[2]
    return ca.vertcat(
        fd - ca.sin(theta) * pd,
        ca.cos(phi) * td + ca.sin(phi) * ca.cos(theta) * pd,
        -ca.sin(phi) * td + ca.cos(phi) * ca.cos(theta) * pd,
    )


def euler_rates_from_body_rates(phi, theta, omega):
    """ZYX Euler-angle rates (phi_dot, theta_dot, psi_dot) from body rates (p, q, r) [rad/s] (CasADi)."""
    sp, cp, ct, tt = ca.sin(phi), ca.cos(phi), ca.cos(theta), ca.tan(theta)
    p_, q_, r_ = omega[0], omega[1], omega[2]
    return ca.vertcat(
        p_ + sp * tt * q_ + cp * tt * r_,
        cp * q_ - sp * r_,
        (sp * q_ + cp * r_) / ct,
    )


def _design_from_obs_index() -> np.ndarray:
    """Per DESIGN entry, the observation entry :func:`design_from_obs` copies into it."""
    idx = np.full(DESIGN.size, -1, dtype=np.intp)
    for name in SHARED_FIELDS:
        idx[DESIGN[name]] = np.arange(OBS.size)[OBS[name]]
    assert (idx >= 0).all()  # every design field is an observation field
    return idx


# design_from_obs(obs) == obs[DESIGN_FROM_OBS] for one observation vector (a controller's per-step copy)
DESIGN_FROM_OBS = _design_from_obs_index()


def design_from_obs(obs):
    """The design-model state seen through the observation map.

    NumPy: rows are samples (or one vector); CasADi: one column."""
    if _symbolic(obs):
        return ca.vertcat(*[obs[OBS[name]] for name in DESIGN.fields])
    obs = np.asarray(obs, dtype=float)
    out = np.empty(obs.shape[:-1] + (DESIGN.size,))
    for name in SHARED_FIELDS:
        out[..., DESIGN[name]] = obs[..., OBS[name]]
    return out


def obs_from_design(x, L):
    """The observation a controller sees when the plant is the design model (level quad, no
    attitude motion, cable of length ``L`` [m] at rest in length).

    NumPy: rows of ``x`` are samples; CasADi: one column."""
    if _symbolic(x, L):
        o = ca.MX.zeros(OBS.size) if isinstance(x, ca.MX) or isinstance(L, ca.MX) else ca.SX.zeros(OBS.size)
        for name in SHARED_FIELDS:
            o[OBS[name]] = x[DESIGN[name]]
        o[OBS.L] = L
        return o
    x = np.asarray(x, dtype=float)
    out = np.zeros(x.shape[:-1] + (OBS.size,))
    for name in SHARED_FIELDS:
        out[..., OBS[name]] = x[..., DESIGN[name]]
    out[..., OBS.L] = L
    return out


def swing_of_acceleration(a, g):
    """The swing angles (alpha, beta) [rad] at which the payload hangs along the effective gravity
    g e3 + a of a frame accelerating at ``a`` [m/s^2]: eta = -(g e3 + a) / |g e3 + a|, so
    alpha = atan2(-a_x, g + a_z) and beta = asin(-a_y / |g e3 + a|) (zero for a = 0). The swing a
    reference asks for while it accelerates. CasADi (a column) or NumPy (components on the last axis)."""
    if _symbolic(a, g):
        n = ca.sqrt(a[0] ** 2 + a[1] ** 2 + (g + a[2]) ** 2)
        return ca.atan2(-a[0], g + a[2]), ca.asin(-a[1] / n)
    a = np.asarray(a, float)
    n = np.sqrt(a[..., 0] ** 2 + a[..., 1] ** 2 + (g + a[..., 2]) ** 2)
    return np.arctan2(-a[..., 0], g + a[..., 2]), np.arcsin(-a[..., 1] / n)
