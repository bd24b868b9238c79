"""State and input constraints, each written g(x) <= 0; its margin is -g (>= 0 means satisfied).

| name            | g(x) <= 0                         | holds because / why it matters                        |
|-----------------|-----------------------------------|-------------------------------------------------------|
| barrier_x/y/z   | abs(R_b,i) - k_c,i                | the set the barrier controller claims to keep invariant |
|                 | (a corridor: max(lo_i - R_b,i, R_b,i - hi_i), the box active at each row's time) |  |
| swing_alpha/beta| abs(angle) - pi/2                 | Assumption 1: the payload stays below the quad          |
| <z>_low/high    | z_min - z, z - z_max              | a law's internal state within its bounds (e.g. L_hat, the adaptive law's projection) |
| taut            | -T                                | a cable can only pull (design model: T from eq. 10 may turn negative; multibody: T = 0 when slack) |
| rotor_low/high  | -f_i, f_i - f_max (unclipped demand) | the rotors can deliver the commanded wrench          |
| thrust          | abs(F) - 4 f_max (design model)   | the force command is deliverable at all                 |

The ``<z>`` rows exist for the internal states whose bounds are finite (the law's
``z_lower``/``z_upper``); on the multibody plant only for the ones the law logs. Margins are one
(N, n) array with the names of :func:`design_names` / :func:`multibody_names`; :func:`worst`
finds, per constraint, the smallest margin, when, and the state there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from toolkit.model.barrier import box_margin, corridor_margin
from toolkit.model.layouts import DESIGN, OBS

BOX = ("barrier_x", "barrier_y", "barrier_z")
SWING = ("swing_alpha", "swing_beta")


@dataclass(frozen=True)
class ZBound:
    """A bounded internal state of a law: its name, index in z and bounds."""

    name: str
    index: int
    low: float
    high: float


def z_bounds(controller) -> tuple[ZBound, ...]:
    """The controller's internal states with finite bounds."""
    z_lower, z_upper = getattr(controller, "z_lower", np.zeros(0)), getattr(controller, "z_upper", np.zeros(0))
    names = getattr(controller, "z_names", ())
    return tuple(ZBound(names[i], i, float(z_lower[i]), float(z_upper[i]))
                 for i in range(len(names)) if math.isfinite(z_lower[i]) and math.isfinite(z_upper[i]))


def _z_names(bounds) -> tuple[str, ...]:
    return tuple(n for b in bounds for n in (f"{b.name}_low", f"{b.name}_high"))


def design_names(bounds=()) -> tuple[str, ...]:
    return BOX + SWING + _z_names(bounds) + ("taut", "thrust")


def multibody_names(bounds=()) -> tuple[str, ...]:
    return BOX + SWING + _z_names(bounds) + ("taut", "rotor_low", "rotor_high")


def _z_margins(z_of, bounds, n: int) -> np.ndarray:
    out = np.empty((n, 2 * len(bounds)))
    for k, b in enumerate(bounds):
        z = z_of(b)
        out[:, 2 * k] = z - b.low
        out[:, 2 * k + 1] = b.high - z
    return out


def box_margins(R_b: np.ndarray, k_c, corridor=None, out: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) barrier margins: k_c - |R_b| (the set point's box), or min(R_b - lo, hi - R_b) with
    ``corridor`` = (lo, hi) rows, the corridor box at each row's time; into ``out`` (N, 3) when
    given (a column-major margins array's first columns), else a new array."""
    R_b = np.asarray(R_b)
    out = np.empty(R_b.shape, order="F") if out is None else out
    if corridor is None:  # column by column: NumPy takes three times as long over a strided (N, 3) view
        k_c = np.broadcast_to(np.asarray(k_c, dtype=float), (R_b.shape[1],))
        for i in range(R_b.shape[1]):
            out[:, i] = box_margin(R_b[:, i], k_c[i])
    else:
        out[...] = corridor_margin(R_b, corridor[0], corridor[1])
    return out


def multibody_margins(traj, k_c, thrust_max: float, bounds=(), corridor=None) -> np.ndarray:
    """(N, len(multibody_names(bounds))) margins along a multibody :class:`Trajectory`; a bounded
    z the law does not log has no margin there (its columns are inf); ``corridor``: (lo, hi) rows
    (see :func:`box_margins`)."""
    R_b = traj.quad_position
    n = R_b.shape[0]
    inf = np.full(n, np.inf)
    z = _z_margins(lambda b: traj.signals.get(b.name, inf), bounds, n)
    demand = traj.signals["rotor_demand"]
    return np.column_stack([
        box_margins(R_b, k_c, corridor), math.pi / 2 - np.abs(traj.alpha), math.pi / 2 - np.abs(traj.beta), z,
        traj.cable_tension, demand.min(axis=1), thrust_max - demand.max(axis=1)])


def multibody_row_margins(R_b: np.ndarray, alpha: np.ndarray, beta: np.ndarray, signals, tension: np.ndarray,
                          demand: np.ndarray, k_c, thrust_max: float, bounds=(), corridor=None) -> np.ndarray:
    """:func:`multibody_margins` from a record's rows, the same values, column by column into one
    column-major (N, len(multibody_names(bounds))) array (each constraint's column contiguous,
    and no reduction along the short rotor axis: the two are most of the time on 20,000 rows).
    R_b (N, 3) quad position [m], alpha, beta (N,) swing angles [rad], ``signals`` name -> (N,)
    the logged internal states the bounds name, tension (N,) cable tension [N], demand (N, 4)
    the unclipped rotor demand [N]."""
    n = R_b.shape[0]
    names = multibody_names(bounds)
    out = np.empty((n, len(names)), order="F")
    box_margins(R_b, k_c, corridor, out=out[:, :len(BOX)])
    out[:, len(BOX)] = math.pi / 2 - np.abs(alpha)
    out[:, len(BOX) + 1] = math.pi / 2 - np.abs(beta)
    j = len(BOX) + len(SWING)
    for b in bounds:  # a bound the law does not log: z = inf, as multibody_margins has it
        z = signals.get(b.name, np.inf)
        out[:, j], out[:, j + 1] = z - b.low, b.high - z
        j += 2
    out[:, j] = tension
    lo, hi = demand[:, 0].copy(), demand[:, 0].copy()
    for i in range(1, demand.shape[1]):  # np.minimum / np.maximum keep NaN, as min / max along the axis do
        np.minimum(lo, demand[:, i], out=lo)
        np.maximum(hi, demand[:, i], out=hi)
    out[:, j + 1] = lo
    out[:, j + 2] = thrust_max - hi
    return out


def design_margins(x: np.ndarray, z: np.ndarray, F: np.ndarray, T: np.ndarray, k_c, thrust_max: float,
                   bounds=()) -> np.ndarray:
    """(N, len(design_names(bounds))) margins along a design-model rollout (rows of x, z, F, T)."""
    n = x.shape[0]
    zm = _z_margins(lambda b: z[:, b.index], bounds, n)
    return np.column_stack([
        box_margin(x[:, DESIGN.R_b], k_c), math.pi / 2 - np.abs(x[:, DESIGN.alpha]), math.pi / 2 - np.abs(x[:, DESIGN.beta]),
        zm, T, 4 * thrust_max - np.linalg.norm(F, axis=1)])


def worst(margins: np.ndarray, names, t: np.ndarray, states: np.ndarray | None = None, state_labels=None) -> dict:
    """Per constraint: the smallest margin, when, whether it was violated, and the state there."""
    out = {}
    for j, name in enumerate(names):
        col = margins[:, j]
        k = int(np.argmin(col))  # the first smallest, or the first NaN (then nanargmin below, which skips them)
        if not math.isfinite(col[k]):  # a NaN, or an infinite minimum: is any margin finite at all?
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
