"""Linearisations of the design model, open and closed loop (one of each, used everywhere).

* :func:`design_jacobians`: A = df/dx, B = df/dF of the design model at (x, F) (the LQR's plant).
* :func:`closed_loop_linearisation`: the design model under a law ``law(obs, z, p) -> (F, z_dot)``
  at its equilibrium (x*, z*), in continuous time (the law evaluated at every instant, the
  observation that of a level quad: :func:`toolkit.model.kinematics.obs_from_design`):

      d/dt dw = A dw,   w = (x, z_free),   dF = K_F dw

  where z_free are the internal states that evolve; the others stay at z* (an estimate that is
  neutral to first order, such as the adaptive L_hat at the true length, or a fixed one). Used by
  the tuning's stability constraint, the verification's certificate and its reports.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from toolkit.model.design import DesignModel
from toolkit.model.kinematics import obs_from_design
from toolkit.model.layouts import DESIGN, DESIGN_PARAMS


def design_jacobians(design: DesignModel, x, F, p) -> tuple[np.ndarray, np.ndarray]:
    """A = df/dx, B = df/dF of the design model at (x, F) with parameters p, by CasADi's AD."""
    xs, Fs = ca.SX.sym("x", DESIGN.size), ca.SX.sym("F", 3)
    f = design.f(xs, Fs, p)
    jac = ca.Function("design_jacobians", [xs, Fs], [ca.jacobian(f, xs), ca.jacobian(f, Fs)])
    A, B = jac(x, F)
    return np.asarray(A), np.asarray(B)


@lru_cache(maxsize=32)
def _closed_loop_jacobian(law: ca.Function, design: DesignModel, free: tuple[int, ...], nz: int) -> ca.Function:
    """``(w, p, z_ref, p_design) -> (A, K_F, F, rhs)`` of :func:`closed_loop_linearisation` for one
    law and pattern of evolving internal states, built once (a tuning's stability constraint
    asks for it at every gain it tries; building the graph and its Jacobian each time cost about
    ten times the evaluation)."""
    x, zf = ca.SX.sym("x", DESIGN.size), ca.SX.sym("z_free", len(free))
    p, zr, pd = ca.SX.sym("p", law.size1_in(2)), ca.SX.sym("z_ref", nz), ca.SX.sym("p_design", DESIGN_PARAMS.size)
    z = ca.vertcat(*[zf[free.index(i)] if i in free else zr[i] for i in range(nz)]) if nz else ca.SX(0, 1)
    F, z_dot = law(obs_from_design(x, pd[DESIGN_PARAMS.L]), z, p)
    w = ca.vertcat(x, zf)
    rhs = ca.vertcat(design.f(x, F, pd), *[z_dot[i] for i in free])
    return ca.Function("closed_loop_jacobian", [w, p, zr, pd], [ca.jacobian(rhs, w), ca.jacobian(F, w), F, rhs])


@dataclass(frozen=True)
class ClosedLoopLinearisation:
    """d/dt dw = A dw about w* = (x*, z*_free); dF = K_F dw; ``residual`` = max |f(w*)| (zero at an equilibrium)."""

    A: np.ndarray
    K_F: np.ndarray
    x_ref: np.ndarray
    z_ref: np.ndarray
    free: tuple[int, ...]  # indices of z that are part of w
    F_ref: np.ndarray
    residual: float

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def w_ref(self) -> np.ndarray:
        return np.concatenate([self.x_ref, self.z_ref[list(self.free)]])

    def physical_modes(self) -> tuple[np.ndarray, np.ndarray]:
        """Eigenvalues of A and whether each mode moves a physical (design) state: a mode purely in
        the internal states (two integrators whose weighted sum alone acts) is neutral, not unstable."""
        lam, vec = np.linalg.eig(self.A)
        physical = np.linalg.norm(vec[:DESIGN.size], axis=0) > 1e-9 * np.linalg.norm(vec, axis=0)
        return lam, physical


def closed_loop_linearisation(law: ca.Function, p: np.ndarray, x_ref: np.ndarray, z_ref: np.ndarray,
                              frozen, design: DesignModel, p_design: np.ndarray) -> ClosedLoopLinearisation:
    """The closed loop of ``law`` (parameters ``p``) on the design model (parameters ``p_design``,
    :data:`toolkit.model.layouts.DESIGN_PARAMS`) linearised at (x*, z*); ``frozen[i]`` holds z_i at z*."""
    z_ref = np.asarray(z_ref, dtype=float)
    free = tuple(i for i, f in enumerate(frozen) if not f)
    jac = _closed_loop_jacobian(law, design, free, z_ref.size)
    w_ref = np.concatenate([np.asarray(x_ref, float), z_ref[list(free)]])
    A, KF, F_ref, f_ref = (np.asarray(v) for v in jac(w_ref, np.asarray(p, float), z_ref, np.asarray(p_design, float)))
    return ClosedLoopLinearisation(A=A, K_F=KF, x_ref=np.asarray(x_ref, float), z_ref=z_ref, free=free, F_ref=F_ref.ravel(),
                                   residual=float(np.abs(f_ref).max()) if f_ref.size else 0.0)
