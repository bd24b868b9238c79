"""Infinite-horizon LQR on the design model linearised (by CasADi) at hover over R_d.

x* = (R_d, 0, 0, 0, 0, 0), F* = (M + m) g e3; A = df/dx, B = df/dF at (x*, F*) from the one
design-model Function; P solves the continuous algebraic Riccati equation (scipy), K = R^-1 B^T P,
and F = F* - K (x - x*), x the design state seen through the observation map. Q and R are the
scenario's [lqr] table (diagonals).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.linalg

from toolkit.controllers.base import CasadiLawController, check_keys, gains
from toolkit.design_model import DesignModel
from toolkit.errors import QuadloadError
from toolkit.state import DESIGN, OBS, Layout

LIN_P = Layout("linear_feedback_params", [("x_ref", DESIGN.size), ("F_ref", 3), ("K", 3 * DESIGN.size)])
LQR_KEYS = ("Q", "R")


@dataclass(frozen=True)
class LqrDesign:
    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray
    K: np.ndarray
    x_ref: np.ndarray
    F_ref: np.ndarray

    @property
    def closed_loop_eigenvalues(self) -> np.ndarray:
        return np.linalg.eigvals(self.A - self.B @ self.K)


def hover_point(design: DesignModel, params, set_point) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x*, F*, p) of the design model at hover over ``set_point``."""
    x_ref = np.zeros(DESIGN.size)
    x_ref[DESIGN.R_b] = set_point
    F_ref = np.array([0.0, 0.0, params.total_mass * params.gravity])
    return x_ref, F_ref, DesignModel.params_vector(params)


def linearise(design: DesignModel, x_ref, F_ref, p) -> tuple[np.ndarray, np.ndarray]:
    """A = df/dx, B = df/dF at (x_ref, F_ref), by CasADi's automatic differentiation."""
    x, F = ca.SX.sym("x", DESIGN.size), ca.SX.sym("F", 3)
    f = design.f(x, F, p)
    jac = ca.Function("design_jacobians", [x, F], [ca.jacobian(f, x), ca.jacobian(f, F)])
    A, B = jac(x_ref, F_ref)
    return np.asarray(A), np.asarray(B)


def lqr_design(design: DesignModel, params, set_point, Q: np.ndarray, R: np.ndarray) -> LqrDesign:
    x_ref, F_ref, p = hover_point(design, params, set_point)
    A, B = linearise(design, x_ref, F_ref, p)
    try:
        P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise QuadloadError(f"LQR: the Riccati equation has no stabilising solution for these Q, R ({exc})") from None
    K = np.linalg.solve(R, B.T @ P)
    d = LqrDesign(A=A, B=B, Q=Q, R=R, P=P, K=K, x_ref=x_ref, F_ref=F_ref)
    if not np.all(d.closed_loop_eigenvalues.real < 0):
        raise QuadloadError("LQR: the closed-loop linearisation is not stable for these Q, R")
    return d


def lqr_weights(scenario) -> tuple[np.ndarray, np.ndarray]:
    t = scenario.table("lqr")
    check_keys(t, "lqr", LQR_KEYS)
    Q = np.diag(gains(t, "lqr", "Q", DESIGN.size, strict=False))
    R = np.diag(gains(t, "lqr", "R", 3))
    return Q, R


_LAW: list[ca.Function] = []


def linear_feedback_law() -> ca.Function:
    """``linear_feedback_law(obs, z, p) -> (F, z_dot)``: F = F_ref - K (x - x_ref), no internal state."""
    if _LAW:
        return _LAW[0]
    obs, z, p = ca.SX.sym("obs", OBS.size), ca.SX.sym("z", 0), ca.SX.sym("p", LIN_P.size)
    x = ca.vertcat(obs[OBS.R_b], obs[OBS.alpha], obs[OBS.beta], obs[OBS.R_b_dot], obs[OBS.alpha_dot], obs[OBS.beta_dot])
    K = ca.reshape(p[LIN_P.K], 3, DESIGN.size)
    F = p[LIN_P.F_ref] - K @ (x - p[LIN_P.x_ref])
    _LAW.append(ca.Function("linear_feedback_law", [obs, z, p], [F, ca.SX.zeros(0)], ["obs", "z", "p"], ["F", "z_dot"]))
    return _LAW[0]


def make_lqr(scenario, system) -> CasadiLawController:
    Q, R = lqr_weights(scenario)
    d = lqr_design(system.design, system.params, np.asarray(scenario.task.set_point), Q, R)
    p = LIN_P.pack(x_ref=d.x_ref, F_ref=d.F_ref, K=d.K.reshape(-1, order="F"))
    ctl = CasadiLawController("lqr", linear_feedback_law(), p, np.zeros(0), 1.0 / scenario.rates.position_hz)
    ctl.design = d
    return ctl
