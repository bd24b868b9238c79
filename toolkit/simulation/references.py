"""A scenario's ``[reference]`` and ``[[corridor]]`` tables: the reference trajectory and its
corridor (:mod:`toolkit.model.reference`), validated before anything runs.

    [reference]
    waypoints = [[0, 0, 0.3], [0, 0, 2], [10, 0, 2], ...]   # [m], world frame, z up
    times_s = [0, 3, 8, ...]                                # arrival at each waypoint [s], from 0, increasing
    stop = [true, true, false, ...]                         # optional: velocity, acceleration and jerk
                                                            # zero there (default: the first and the last;
                                                            # both ends of a hold always stop)

    [[corridor]]                                            # boxes lo <= R_b <= hi [m] along the path
    lo = [-1, -1, 0.1]
    hi = [11, 1, 3]
    until_waypoint = 2                                      # active until the reference reaches waypoint 2
    [[corridor]]                                            # the last box: no until_waypoint
    lo = [9, -1, 0.1]
    hi = [11, 11, 3]

Without a [reference] the reference is the set point ``task.set_point`` held in the box
|R_b,i| < task.k_c,i. With one, ``task.set_point`` must be its last waypoint and every corridor box
must lie inside |R_b,i| <= task.k_c,i (the arena: viewers draw it, the set-point checks use it).

Checks, each one line: the waypoints, times and stops; a corridor that excludes the reference
(sampled every :data:`CHECK_DT_S`); an initial position outside the first box; and a reference
that asks more acceleration than the vehicle can give (:func:`acceleration_limit_warning`, a warning).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from toolkit.errors import QuadloadError
from toolkit.model.reference import REFERENCE, Corridor, Reference
from toolkit.validate import Number, Vector, check_keys, check_table

CHECK_DT_S = 0.01  # spacing of the samples the corridor and acceleration checks look at [s]
REFERENCE_KEYS = ("waypoints", "times_s", "stop")
CORRIDOR_SCHEMA = {"lo": Vector(3, broadcast=False, unit="m"), "hi": Vector(3, broadcast=False, unit="m"),
                   "until_waypoint": Number(1, 10_000, integer=True, default=None)}
_POINT = Vector(3, broadcast=False, unit="m")


def _waypoints(table: Mapping) -> np.ndarray:
    w = table.get("waypoints")
    if not (isinstance(w, list) and len(w) >= 2):
        raise QuadloadError(f"scenario 'reference.waypoints' = {w!r} must be a list of at least 2 points [x, y, z] [m]")
    return np.array([_POINT.check(p, f"reference.waypoints[{k}]", "scenario") for k, p in enumerate(w)])


def _times(table: Mapping, n: int) -> np.ndarray:
    t = table.get("times_s")
    if not (isinstance(t, list) and len(t) == n):
        raise QuadloadError(f"scenario 'reference.times_s' = {t!r} must be a list of {n} arrival times [s], one per waypoint")
    times = np.array([Number(0.0, 3600.0, unit="s").check(v, f"reference.times_s[{k}]", "scenario") for k, v in enumerate(t)])
    if times[0] != 0.0:
        raise QuadloadError(f"scenario 'reference.times_s[0]' = {times[0]:g} must be 0 (the reference starts with the run)")
    for k in range(1, n):
        if not times[k] > times[k - 1]:
            raise QuadloadError(f"scenario 'reference.times_s[{k}]' = {times[k]:g} must be > reference.times_s[{k - 1}] = {times[k - 1]:g}")
    return times


def _stops(table: Mapping, W: np.ndarray) -> list[bool]:
    n = len(W)
    given = table.get("stop")
    if given is None:
        stops = [k in (0, n - 1) for k in range(n)]
    elif isinstance(given, list) and len(given) == n and all(isinstance(v, bool) for v in given):
        stops = list(given)
        for k in (0, n - 1):
            if not stops[k]:
                raise QuadloadError(f"scenario 'reference.stop[{k}]' must be true: the reference starts and ends at rest")
    else:
        raise QuadloadError(f"scenario 'reference.stop' = {given!r} must be a list of {n} booleans, one per waypoint")
    for k in range(n - 1):
        if np.array_equal(W[k], W[k + 1]):  # a hold: the reference rests there
            stops[k] = stops[k + 1] = True
    return stops


def _corridor(boxes, n_waypoints: int, times: np.ndarray) -> Corridor:
    if not (isinstance(boxes, list) and boxes and all(isinstance(b, dict) for b in boxes)):
        raise QuadloadError("scenario 'corridor' must be an array of tables ([[corridor]] with lo, hi and until_waypoint)")
    lo, hi, switch = [], [], []
    for k, table in enumerate(boxes):
        b = check_table(table, f"corridor[{k}]", CORRIDOR_SCHEMA)
        for i, axis in enumerate("xyz"):
            if not b["lo"][i] < b["hi"][i]:
                raise QuadloadError(f"scenario 'corridor[{k}].lo[{i}]' = {b['lo'][i]:g} m must be < corridor[{k}].hi[{i}] = {b['hi'][i]:g} m ({axis})")
        last = k == len(boxes) - 1
        u = b["until_waypoint"]
        if last and u is not None:
            raise QuadloadError(f"scenario 'corridor[{k}].until_waypoint' must be absent: the last box holds to the end")
        if not last:
            if u is None:
                raise QuadloadError(f"scenario 'corridor[{k}]' is missing 'until_waypoint' (every box but the last ends at a waypoint)")
            if not (1 <= u <= n_waypoints - 1) or (switch and times[u] <= switch[-1]):
                raise QuadloadError(f"scenario 'corridor[{k}].until_waypoint' = {u} is out of range: must be a waypoint index in "
                                    f"1..{n_waypoints - 1}, after the previous box's")
            switch.append(float(times[u]))
        lo.append(b["lo"])
        hi.append(b["hi"])
    return Corridor(np.array(lo), np.array(hi), np.array(switch))


def reference_of(raw: Mapping, set_point, k_c) -> Reference:
    """The scenario's reference: its [reference] and [[corridor]] tables, or the set point held
    in the box |R_b,i| < k_c,i."""
    table, boxes = raw.get("reference"), raw.get("corridor")
    k_c = np.asarray(k_c, float)
    if table is None:
        if boxes is not None:
            raise QuadloadError("scenario has a [[corridor]] but no [reference]: a corridor runs along a reference's path")
        return Reference.hold(set_point, -k_c, k_c)
    if not isinstance(table, dict):
        raise QuadloadError("scenario 'reference' must be a table")
    check_keys(table, "reference", REFERENCE_KEYS)
    W = _waypoints(table)
    times = _times(table, len(W))
    stops = _stops(table, W)
    corridor = _corridor(boxes, len(W), times) if boxes is not None else Corridor((-k_c)[None], k_c[None], np.zeros(0))
    for k in range(corridor.lo.shape[0]):
        for i, axis in enumerate("xyz"):
            if not (-k_c[i] <= corridor.lo[k, i] and corridor.hi[k, i] <= k_c[i]):
                raise QuadloadError(f"scenario 'corridor[{k}]' leaves the arena on {axis}: [{corridor.lo[k, i]:g}, {corridor.hi[k, i]:g}] m "
                                    f"must lie inside |{axis}| <= task.k_c[{i}] = {k_c[i]:g} m")
    if not np.allclose(set_point, W[-1], rtol=0, atol=1e-12):
        raise QuadloadError(f"scenario 'task.set_point' = {list(set_point)} must be the reference's last waypoint {W[-1].tolist()} "
                            "(the hold the run ends at)")
    ref = Reference.through(W, times, stops, corridor)
    _check_inside(ref)
    return ref


def _check_inside(ref: Reference) -> None:
    """Every sample of R_d strictly inside the box active at its time."""
    t = np.arange(0.0, ref.end_s + CHECK_DT_S, CHECK_DT_S)
    rows = ref.sample(np.r_[t, ref.times_s, ref.corridor.switch_s])
    R, lo, hi = rows[:, REFERENCE.R_d], rows[:, REFERENCE.box_lo], rows[:, REFERENCE.box_hi]
    bad = ~((R > lo) & (R < hi))
    if bad.any():
        k, i = np.argwhere(bad)[0]
        ts = np.r_[t, ref.times_s, ref.corridor.switch_s][k]
        box = int(ref.corridor.index(ts))
        raise QuadloadError(f"scenario 'corridor[{box}]' excludes the reference at t = {ts:.2f} s: {'xyz'[i]}_d = {R[k, i]:.3f} m "
                            f"is not inside [{lo[k, i]:g}, {hi[k, i]:g}] m")


def check_initial_inside(ref: Reference, position) -> None:
    """The initial quad position strictly inside the first corridor box."""
    p = np.asarray(position, float)
    lo, hi = ref.corridor.lo[0], ref.corridor.hi[0]
    for i, axis in enumerate("xyz"):
        if not lo[i] < p[i] < hi[i]:
            raise QuadloadError(f"scenario 'initial.quad_position[{i}]' = {p[i]:g} m is outside the first corridor box: "
                                f"{axis} must be in ({lo[i]:g}, {hi[i]:g}) m")


def acceleration_limit_warning(ref: Reference, params, max_tilt_deg: float) -> str | None:
    """Why the vehicle cannot fly the reference within its limits (None: it can): the peak
    horizontal acceleration asked against g tan(max tilt) (the inner loop's tilt cap), and the
    peak thrust asked, (M + m) |g e3 + a_d|, against the rotors' 4 f_max (the payload hanging
    along g e3 + a_d). A warning, not an error: such a reference still runs (a user may fly it on
    purpose, to see how each controller copes), with the tilt cap or the rotors saturating."""
    if not ref.moving:
        return None
    g = params.gravity

    def peak(value):
        """(t, value) of the largest value: the coarse grid's best sample, refined 1000x around it."""
        t = np.arange(0.0, ref.end_s + CHECK_DT_S, CHECK_DT_S)
        k = int(np.argmax(value(ref.derivative(t, 2))))
        fine = np.clip(np.linspace(t[k] - CHECK_DT_S, t[k] + CHECK_DT_S, 2001), 0.0, ref.end_s)
        v = value(ref.derivative(fine, 2))
        j = int(np.argmax(v))
        return fine[j], float(v[j]), ref.derivative(fine[j:j + 1], 2)[0]

    t_h, a_h, _ = peak(lambda a: np.linalg.norm(a[:, :2], axis=1))
    limit = g * math.tan(math.radians(max_tilt_deg))
    seg = int(np.clip(np.searchsorted(ref.times_s, t_h, side="right") - 1, 0, len(ref.times_s) - 2))
    if a_h > limit:
        return (f"scenario 'reference' asks a peak horizontal acceleration of {a_h:.2f} m/s^2 at t = {t_h:.2f} s, between "
                f"waypoints {seg} and {seg + 1}; the vehicle gives at most g tan(inner_loop.max_tilt_deg = {max_tilt_deg:g}) = "
                f"{limit:.2f} m/s^2: the waypoints are closer than it can turn (it runs tilt-limited; give more time in "
                f"reference.times_s or space them out)")
    t_f, thrust, a = peak(lambda a: params.total_mass * np.linalg.norm(a + np.array([0.0, 0.0, g]), axis=1))
    f_max = 4 * params.thrust_max
    if thrust > f_max:
        return (f"scenario 'reference' asks a peak thrust of {thrust:.2f} N (acceleration {np.linalg.norm(a):.2f} m/s^2 at "
                f"t = {t_f:.2f} s); the rotors give at most 4 rotor.thrust_max = {f_max:.2f} N (it runs saturated; give more time "
                f"in reference.times_s)")
    return None
