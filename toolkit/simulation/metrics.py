"""Metrics: pure functions of a :class:`toolkit.simulate.Trajectory`. SI units; angles reported in
degrees where the name says ``_deg``.

Definitions (stated once, and again in every ``metrics.json`` under ``definitions``):

* settling ("adjusting") time of axis i: the first time after which |R_b,i - R_d,i| stays within
  the band b_i = max(2 % of |R_d,i - R_b,i(0)|, 0.02 m) until the end; ``all`` is the largest.
* peak of axis i (what the paper's tables call "overshoot"): the extreme value of R_b,i in the
  direction of the step; for a zero step, the largest |R_b,i - R_d,i|.
* percent overshoot: 100 * max(0, (peak - R_d,i) * sign(step)) / |step| (None for a zero step).
* swing settling time: the first time after which |alpha| (|beta|) stays within 1 deg.
* ISE: integral of (R_b,i - R_d,i)^2 dt [m^2 s]; control effort: integral of |F - (M+m) g e3|^2 dt [N^2 s].
* barrier margin: min over time and axes of k_c,i - |R_b,i| [m] (negative = the box was left).
"""

from __future__ import annotations

import math

import numpy as np

from toolkit.model.barrier import box_margin
from toolkit.simulation.trajectory import Trajectory

SWING_BAND_DEG = 1.0
POSITION_BAND_FRACTION = 0.02
POSITION_BAND_FLOOR_M = 0.02
SETTLED_BEFORE_END_S = 1.0  # a settling time within this of the run's end is flagged "not settled"

DEFINITIONS = {
    "settling_time_s": f"first time after which |R_b,i - R_d,i| stays within max({POSITION_BAND_FRACTION:.0%} of |R_d,i - R_b,i(0)|, {POSITION_BAND_FLOOR_M} m)",
    "peak": "extreme R_b,i in the direction of the step (zero step: max |R_b,i - R_d,i|)",
    "percent_overshoot": "100 max(0, (peak - R_d,i) sign(step)) / |step|",
    "swing_settling_time_s": f"first time after which |alpha|, |beta| stay within {SWING_BAND_DEG} deg",
    "swing_overshoot_deg": "largest |alpha|, |beta| after the angle first crosses zero",
    "ise_m2s": "integral of (R_b,i - R_d,i)^2 dt",
    "control_effort_N2s": "integral of |F - (M+m) g e3|^2 dt",
    "settled": f"the settling time is more than {SETTLED_BEFORE_END_S:g} s before the run's end (else the run may only be passing through the band)",
    "min_barrier_margin": "min over t, i of k_c,i - |R_b,i| [m]",
    "nmpc": "NMPC runs: control steps whose solve failed, and how many each fallback served (last plan, LQR); with soft "
            "state constraints, the steps whose plan used a slack and the largest violations of the plans and of the state",
}


def settle_time(t: np.ndarray, err: np.ndarray, band: float) -> float | None:
    """First time after which |err| <= band for good; None if it never settles."""
    outside = np.nonzero(np.abs(err) > band)[0]
    if outside.size == 0:
        return float(t[0])
    k = outside[-1] + 1
    return float(t[k]) if k < t.size else None


def _integral(t: np.ndarray, y: np.ndarray) -> float:
    return float(np.trapezoid(y, t)) if t.size > 1 else 0.0


def position_band(traj: Trajectory) -> np.ndarray:
    step = traj.set_point - traj.quad_position[0]
    return np.maximum(POSITION_BAND_FRACTION * np.abs(step), POSITION_BAND_FLOOR_M)


def settling_times(traj: Trajectory) -> dict[str, float | None]:
    band = position_band(traj)
    out = {axis: settle_time(traj.t, traj.quad_position[:, i] - traj.set_point[i], band[i]) for i, axis in enumerate("xyz")}
    out["all"] = None if any(v is None for v in out.values()) else max(out.values())
    return out


def settled(traj: Trajectory) -> bool:
    """Whether the run settled with room to spare: a settling time more than
    :data:`SETTLED_BEFORE_END_S` before the end (one within it may only be passing through the band)."""
    st = settling_times(traj)["all"]
    return st is not None and st <= float(traj.t[-1]) - SETTLED_BEFORE_END_S


def peaks(traj: Trajectory) -> dict[str, float]:
    out = {}
    step = traj.set_point - traj.quad_position[0]
    for i, axis in enumerate("xyz"):
        x = traj.quad_position[:, i]
        if abs(step[i]) > 1e-12:
            out[axis] = float(x.max() if step[i] > 0 else x.min())
        else:
            out[axis] = float(np.abs(x - traj.set_point[i]).max())
    return out


def percent_overshoot(traj: Trajectory) -> dict[str, float | None]:
    step = traj.set_point - traj.quad_position[0]
    pk = peaks(traj)
    return {
        axis: (100.0 * max(0.0, (pk[axis] - traj.set_point[i]) * math.copysign(1.0, step[i])) / abs(step[i])
               if abs(step[i]) > 1e-12 else None)
        for i, axis in enumerate("xyz")
    }


def peak_swing_deg(traj: Trajectory) -> dict[str, float]:
    return {"alpha": float(np.degrees(np.abs(traj.alpha).max())), "beta": float(np.degrees(np.abs(traj.beta).max()))}


def swing_overshoot_deg(traj: Trajectory) -> dict[str, float]:
    """Largest |angle| after the angle first crosses zero [deg] (0 if it never does): the
    overshoot of a swing released from an offset, which excludes the initial offset itself."""
    out = {}
    for name, x in (("alpha", traj.alpha), ("beta", traj.beta)):
        crossings = np.nonzero(np.sign(x[1:]) * np.sign(x[:-1]) <= 0)[0] if x.size > 1 else np.zeros(0, int)
        out[name] = float(np.degrees(np.abs(x[crossings[0] + 1:]).max())) if crossings.size and crossings[0] + 1 < x.size else 0.0
    return out


def swing_settling_times(traj: Trajectory, band_deg: float = SWING_BAND_DEG) -> dict[str, float | None]:
    band = math.radians(band_deg)
    out = {"alpha": settle_time(traj.t, traj.alpha, band), "beta": settle_time(traj.t, traj.beta, band)}
    out["all"] = None if None in out.values() else max(out.values())
    return out


def ise(traj: Trajectory) -> dict[str, float]:
    e = traj.quad_position - traj.set_point
    return {axis: _integral(traj.t, e[:, i] ** 2) for i, axis in enumerate("xyz")}


def control_effort(traj: Trajectory, hover_force: float) -> float:
    dF = traj.force_command - np.array([0.0, 0.0, hover_force])
    return _integral(traj.t, np.sum(dF**2, axis=1))


def barrier_margin(traj: Trajectory, k_c) -> dict[str, object]:
    """min_t min_i (k_c,i - |R_b,i|), when and on which axis."""
    margin = box_margin(traj.quad_position, k_c)
    k, i = np.unravel_index(np.argmin(margin), margin.shape)
    return {"min": float(margin[k, i]), "t_s": float(traj.t[k]), "axis": "xyz"[i]}


def compute(traj: Trajectory, k_c, hover_force: float) -> dict[str, object]:
    """Every metric, JSON-ready."""
    band = position_band(traj)
    ctl_t = traj.signals.get("controller_time_s", np.zeros(0))
    ctl_t = ctl_t[ctl_t > 0]
    out = {
        "status": traj.status.value,
        "reason": traj.reason,
        "duration_s": float(traj.t[-1]),
        "settling_time_s": settling_times(traj),
        "settled": settled(traj),
        "settling_band": {"x": float(band[0]), "y": float(band[1]), "z": float(band[2]), "rule": DEFINITIONS["settling_time_s"]},
        "peak": peaks(traj),
        "percent_overshoot": percent_overshoot(traj),
        "peak_swing_deg": peak_swing_deg(traj),
        "swing_overshoot_deg": swing_overshoot_deg(traj),
        "swing_settling_time_s": swing_settling_times(traj),
        "swing_band_deg": SWING_BAND_DEG,
        "ise_m2s": ise(traj),
        "control_effort_N2s": control_effort(traj, hover_force),
        "min_barrier_margin": barrier_margin(traj, k_c)["min"],
        "barrier": barrier_margin(traj, k_c),
        "cable_tension_N": {"min": float(traj.cable_tension.min()), "max": float(traj.cable_tension.max()),
                            "slack_fraction": float(np.mean(traj.cable_tension <= 0.0))},
        "cable_length_m": {"min": float(traj.cable_length.min()), "max": float(traj.cable_length.max())},
        "peak_tilt_deg": float(np.degrees(np.abs(traj.quad_euler[:, :2]).max())),
        "rotor_saturation_fraction": float(np.mean(traj.signals["saturated_rotors"] > 0)) if "saturated_rotors" in traj.signals else 0.0,
        "tilt_limited_fraction": float(np.mean(traj.signals["tilt_limited"] > 0)) if "tilt_limited" in traj.signals else 0.0,
        "controller_time_ms": {
            "median": float(np.median(ctl_t) * 1e3) if ctl_t.size else None,
            "p95": float(np.percentile(ctl_t, 95) * 1e3) if ctl_t.size else None,
        },
        "final_position": traj.quad_position[-1].tolist(),
        "definitions": DEFINITIONS,
    }
    sig = traj.signals
    if "nmpc_failures" in sig:
        out["nmpc"] = {"failed_steps": int(sig["nmpc_failures"][-1]),
                       "plan_fallbacks": int(sig["nmpc_plan_fallbacks"][-1]),
                       "lqr_fallbacks": int(sig["nmpc_lqr_fallbacks"][-1])}
        if "nmpc_softened_steps" in sig:  # soft state constraints: how often and how much they gave
            out["nmpc"].update({
                "softened_steps": int(sig["nmpc_softened_steps"][-1]),
                "max_plan_box_violation_m": float(np.max(sig["nmpc_plan_box_violation"])),
                "max_plan_swing_violation_deg": float(np.degrees(np.max(sig["nmpc_plan_swing_violation"]))),
                "max_state_box_violation_m": float(np.max(sig["nmpc_state_box_violation"])),
                "max_state_swing_violation_deg": float(np.degrees(np.max(sig["nmpc_state_swing_violation"]))),
            })
    if "L_hat" in traj.signals:
        out["L_hat_final_m"] = float(traj.signals["L_hat"][-1])
        out["cable_length_final_m"] = float(traj.cable_length[-1])
    return out


def after_disturbance(traj: Trajectory, t0: float) -> dict[str, object]:
    """Robustness after a disturbance at ``t0`` [s] (Case 3): peak |R_b,i - R_d,i| and peak swing
    after t0, and the recovery time: from t0 until position (band of :func:`position_band`) and
    swing (1 deg) have settled for good."""
    k = int(np.searchsorted(traj.t, t0))
    if k >= traj.t.size:
        return {"t0_s": t0, "peak_deviation": None, "peak_swing_deg": None, "recovery_time_s": None}
    band = position_band(traj)
    t = traj.t[k:]
    e = traj.quad_position[k:] - traj.set_point
    settles = [settle_time(t, e[:, i], band[i]) for i in range(3)]
    settles += [settle_time(t, traj.alpha[k:], math.radians(SWING_BAND_DEG)), settle_time(t, traj.beta[k:], math.radians(SWING_BAND_DEG))]
    return {
        "t0_s": t0,
        "peak_deviation": {axis: float(np.abs(e[:, i]).max()) for i, axis in enumerate("xyz")},
        "peak_swing_deg": {"alpha": float(np.degrees(np.abs(traj.alpha[k:]).max())), "beta": float(np.degrees(np.abs(traj.beta[k:]).max()))},
        "recovery_time_s": None if None in settles else float(max(settles) - t0),
    }
