"""State and input constraints, each written g(x) <= 0; its margin is -g (>= 0 means satisfied).

| name            | g(x) <= 0                         | holds because / why it matters                        |
|-----------------|-----------------------------------|-------------------------------------------------------|
| barrier_x/y/z   | abs(R_b,i) - k_c,i                | the set the barrier controller claims to keep invariant |
| swing_alpha/beta| abs(angle) - pi/2                 | Assumption 1: the payload stays below the quad          |
| L_hat_low/high  | L_min - L_hat, L_hat - L_max      | the adaptive law's projection bounds                    |
| taut            | -T                                | a cable can only pull (design model: T from eq. 10 may turn negative; multibody: T = 0 when slack) |
| rotor_low/high  | -f_i, f_i - f_max (unclipped demand) | the rotors can deliver the commanded wrench          |
| thrust          | abs(F) - 4 f_max (design model)   | the force command is deliverable at all                 |

Margins are returned as one (N, n) array with these column names; :func:`worst` finds, per
constraint, the smallest margin, when, and the state there.
"""

from __future__ import annotations

import math

import numpy as np

from toolkit.state import DESIGN, OBS

MULTIBODY_CONSTRAINTS = ("barrier_x", "barrier_y", "barrier_z", "swing_alpha", "swing_beta", "L_hat_low", "L_hat_high",
                         "taut", "rotor_low", "rotor_high")
DESIGN_CONSTRAINTS = ("barrier_x", "barrier_y", "barrier_z", "swing_alpha", "swing_beta", "L_hat_low", "L_hat_high",
                      "taut", "thrust")


def multibody_margins(traj, k_c, thrust_max: float, L_bounds: tuple[float, float] | None) -> np.ndarray:
    """(N, len(MULTIBODY_CONSTRAINTS)) margins along a multibody :class:`Trajectory`."""
    R_b = traj.quad_position
    n = R_b.shape[0]
    out = np.empty((n, len(MULTIBODY_CONSTRAINTS)))
    out[:, 0:3] = np.asarray(k_c)[None, :] - np.abs(R_b)
    out[:, 3] = math.pi / 2 - np.abs(traj.alpha)
    out[:, 4] = math.pi / 2 - np.abs(traj.beta)
    if L_bounds is not None and "L_hat" in traj.signals:
        out[:, 5] = traj.signals["L_hat"] - L_bounds[0]
        out[:, 6] = L_bounds[1] - traj.signals["L_hat"]
    else:
        out[:, 5:7] = np.inf
    out[:, 7] = traj.cable_tension
    demand = traj.signals["rotor_demand"]
    out[:, 8] = demand.min(axis=1)
    out[:, 9] = thrust_max - demand.max(axis=1)
    return out


def design_margins(x: np.ndarray, z: np.ndarray, F: np.ndarray, T: np.ndarray, k_c, thrust_max: float,
                   L_bounds: tuple[float, float] | None) -> np.ndarray:
    """(N, len(DESIGN_CONSTRAINTS)) margins along a design-model rollout (rows of x, z, F, T)."""
    n = x.shape[0]
    out = np.empty((n, len(DESIGN_CONSTRAINTS)))
    out[:, 0:3] = np.asarray(k_c)[None, :] - np.abs(x[:, DESIGN.R_b])
    out[:, 3] = math.pi / 2 - np.abs(x[:, DESIGN.alpha])
    out[:, 4] = math.pi / 2 - np.abs(x[:, DESIGN.beta])
    if L_bounds is not None and z.shape[1]:
        out[:, 5] = z[:, 0] - L_bounds[0]
        out[:, 6] = L_bounds[1] - z[:, 0]
    else:
        out[:, 5:7] = np.inf
    out[:, 7] = T
    out[:, 8] = 4 * thrust_max - np.linalg.norm(F, axis=1)
    return out


def worst(margins: np.ndarray, names, t: np.ndarray, states: np.ndarray | None = None, state_labels=None) -> dict:
    """Per constraint: the smallest margin, when, whether it was violated, and the state there."""
    out = {}
    for j, name in enumerate(names):
        col = margins[:, j]
        if not np.isfinite(col).any():
            continue
        k = int(np.nanargmin(col))
        entry = {"min_margin": float(col[k]), "t_s": float(t[k]), "violated": bool(col[k] < 0)}
        if col[k] < 0:
            entry["first_violation_t_s"] = float(t[int(np.argmax(col < 0))])
        if states is not None:
            entry["state"] = dict(zip(state_labels, np.round(states[k], 6).tolist())) if state_labels else states[k].tolist()
        out[name] = entry
    return out


OBS_LABELS = OBS.labels()
DESIGN_LABELS = DESIGN.labels()
