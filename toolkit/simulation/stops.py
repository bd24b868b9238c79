"""When a run stops early: the stop rules shared by the reference loop and the compiled loop."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from toolkit.laws.contract import ExitStatus
from toolkit.model.layouts import OBS


@dataclass(frozen=True)
class Limits:
    """When a run stops early. Distances [m] from the set point, speeds [m/s], angles [deg]."""

    max_position_error_m: float = 50.0
    max_speed_m_s: float = 50.0
    max_tilt_deg: float = 80.0  # quad pitch/roll: the ZYX Euler chain locks at 90 deg
    max_swing_deg: float = 90.0  # Assumption 1: payload below the quad


class StopRules:
    """The stopping conditions of a run, in the order both loops apply them at each row.

    ``rules(obs)``: the first violated condition of one observation as (status, reason), or None,
    with plain floats (the reference loop calls it every plant step). :meth:`first` finds the
    first violating row of a whole record (the compiled loop): fast vectorised tests pick the
    candidate rows (a superset, widened by 1e-9 where rounding could differ), and ``rules(obs)``
    itself confirms them and gives the reason.
    """

    def __init__(self, set_point, limits: Limits, min_len: float):
        self.set_point = np.asarray(set_point, dtype=float)
        self.sp = self.set_point.tolist()
        self.limits = limits
        self.max_err2 = limits.max_position_error_m**2
        self.max_v2 = limits.max_speed_m_s**2
        self.max_tilt = math.radians(limits.max_tilt_deg)
        self.max_swing = math.radians(limits.max_swing_deg)
        self.min_len = min_len
        self.i_pos = list(range(OBS.R_b.start, OBS.R_b.stop))
        self.i_vel = list(range(OBS.R_b_dot.start, OBS.R_b_dot.stop))
        self.i_phi, self.i_theta = OBS.euler.start, OBS.euler.start + 1
        self.i_a, self.i_b, self.i_L = OBS.alpha, OBS.beta, OBS.L

    def __call__(self, obs: np.ndarray, R_d: np.ndarray | None = None) -> tuple[ExitStatus, str] | None:
        """``R_d``: the reference position now (None: the set point)."""
        o = obs.tolist()
        if not math.isfinite(math.fsum(o)):
            return ExitStatus.NON_FINITE, "the observation is not finite"
        lim = self.limits
        sp = self.sp if R_d is None else R_d.tolist()
        ex, ey, ez = (o[j] - s for j, s in zip(self.i_pos, sp))
        if ex * ex + ey * ey + ez * ez > self.max_err2:
            where = "the set point" if R_d is None else "its reference"
            return ExitStatus.DIVERGED, f"quad {math.sqrt(ex * ex + ey * ey + ez * ez):.1f} m from {where} (limit {lim.max_position_error_m:g} m)"
        vx, vy, vz = (o[j] for j in self.i_vel)
        if vx * vx + vy * vy + vz * vz > self.max_v2:
            return ExitStatus.DIVERGED, f"quad speed {math.sqrt(vx * vx + vy * vy + vz * vz):.1f} m/s (limit {lim.max_speed_m_s:g} m/s)"
        phi, theta = o[self.i_phi], o[self.i_theta]
        if abs(phi) > self.max_tilt or abs(theta) > self.max_tilt:
            return ExitStatus.DIVERGED, f"quad tilt (phi, theta) = ({math.degrees(phi):.1f}, {math.degrees(theta):.1f}) deg beyond {lim.max_tilt_deg:g} deg"
        a, b = o[self.i_a], o[self.i_b]
        if abs(a) >= self.max_swing or abs(b) >= self.max_swing:
            return ExitStatus.CONSTRAINT_VIOLATED, f"swing (alpha, beta) = ({math.degrees(a):.1f}, {math.degrees(b):.1f}) deg reached {lim.max_swing_deg:g} deg (Assumption 1)"
        if o[self.i_L] < self.min_len:
            return ExitStatus.CONSTRAINT_VIOLATED, f"cable length {o[self.i_L]:.3f} m below cable.min_length = {self.min_len:g} m"
        return None

    def first(self, O: np.ndarray, R_d: np.ndarray | None = None) -> tuple[int, tuple[ExitStatus, str]] | None:
        """(row, (status, reason)) of the first row of ``O`` (observations, one per row) that
        stops the run, or None; ``R_d`` (rows like O): the reference positions (None: the set point)."""
        for i in np.flatnonzero(self.candidates(O, R_d)):
            problem = self(O[i], None if R_d is None else R_d[i])
            if problem is not None:
                return int(i), problem
        return None

    def candidates(self, O: np.ndarray, R_d: np.ndarray | None = None) -> np.ndarray:
        """(rows,) bool: the rows of ``O`` that may stop the run (a superset of those ``rules``
        stops: the limits widened by 1e-9 where rounding could differ); :meth:`first` confirms them."""
        err = O[:, OBS.R_b] - (self.set_point if R_d is None else R_d[:O.shape[0]])
        vel = O[:, OBS.R_b_dot]
        cand = ~np.isfinite(O.sum(axis=1))
        with np.errstate(invalid="ignore", over="ignore"):
            cand |= np.einsum("ij,ij->i", err, err) > self.max_err2 * (1 - 1e-9)
            cand |= np.einsum("ij,ij->i", vel, vel) > self.max_v2 * (1 - 1e-9)
            cand |= (np.abs(O[:, self.i_phi]) > self.max_tilt) | (np.abs(O[:, self.i_theta]) > self.max_tilt)
            cand |= (np.abs(O[:, self.i_a]) >= self.max_swing) | (np.abs(O[:, self.i_b]) >= self.max_swing)
            cand |= O[:, self.i_L] < self.min_len
        return cand

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi): per observation column (:data:`OBS`) bounds such that every row :meth:`__call__`
        stops for the set point has a value outside [lo, hi] (or NaN): a one-pass pre-test of
        many rows before :meth:`candidates`. The distance and the speed limits hold per axis at
        limit / sqrt(3) (a vector within that on every axis is within the limit), every bound
        widened by 1e-9; the columns without a limit at 1e300 (no row of such values sums to a
        non-finite number)."""
        big = 1e300
        lo, hi = np.full(OBS.size, -big), np.full(OBS.size, big)
        e = math.sqrt(self.max_err2 / 3.0) * (1 - 1e-9)
        lo[OBS.R_b], hi[OBS.R_b] = self.set_point - e, self.set_point + e
        v = math.sqrt(self.max_v2 / 3.0) * (1 - 1e-9)
        lo[OBS.R_b_dot], hi[OBS.R_b_dot] = -v, v
        for i in (self.i_phi, self.i_theta):
            lo[i], hi[i] = -self.max_tilt, self.max_tilt
        for i in (self.i_a, self.i_b):
            lo[i], hi[i] = -self.max_swing * (1 - 1e-9), self.max_swing * (1 - 1e-9)
        lo[self.i_L] = self.min_len
        return lo, hi
