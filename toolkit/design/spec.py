"""The ``[design]`` table, validated: the objective's weights and scenarios, the constraints, and
each controller's decision variables (which gains, within which bounds).

A decision vector theta lists, in table order, every element of every tuned gain. ``attitude_k_p``
and ``attitude_k_d`` stand for the inner loop's roll/pitch gains (one value each, applied to both
axes; yaw keeps its scenario value).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from toolkit.errors import QuadloadError

WEIGHTS = ("w_position", "w_swing", "w_effort")
CONSTRAINT_KEYS = ("min_barrier_margin", "max_swing_deg", "max_tilt_deg", "rotor_margin", "stability_margin")
OTHER_KEYS = ("scenarios", "perturbations", "perturbation_seed", "payload_mass", "cable_length", "cable_stiffness",
              "duration_s", "max_iter", "generations", "popsize")
TABLE_OF = {"proposed": "controller", "energy": "controller", "pid": "pid", "lqr": "lqr", "nmpc": "nmpc"}
ATTITUDE = ("attitude_k_p", "attitude_k_d")


@dataclass(frozen=True)
class Variable:
    key: str  # scenario key it sets, e.g. "controller.k_b" or "inner_loop.k_p"
    name: str  # as in the [design.<controller>] table
    size: int
    low: float
    high: float
    start: tuple[float, ...]


@dataclass(frozen=True)
class DesignSpec:
    controller: str
    scenarios: tuple[str, ...]
    perturbations: int
    perturbation_seed: int
    ranges: dict  # payload_mass, cable_length, cable_stiffness -> (low, high)
    duration_s: float
    weights: dict
    constraints: dict
    max_iter: int
    generations: int
    popsize: int
    variables: tuple[Variable, ...]

    @property
    def size(self) -> int:
        return sum(v.size for v in self.variables)

    def start(self) -> np.ndarray:
        return np.concatenate([np.asarray(v.start, float) for v in self.variables])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.concatenate([np.full(v.size, v.low) for v in self.variables])
        hi = np.concatenate([np.full(v.size, v.high) for v in self.variables])
        return lo, hi

    def labels(self) -> list[str]:
        return [f"{v.name}[{i}]" if v.size > 1 else v.name for v in self.variables for i in range(v.size)]

    def overrides(self, theta: np.ndarray) -> list[str]:
        """``--set`` overrides that put theta into a scenario."""
        out, k = [], 0
        for v in self.variables:
            vals = np.asarray(theta[k:k + v.size], float)
            k += v.size
            if v.name in ATTITUDE:
                # roll and pitch take the value; yaw keeps the scenario's
                out.append(("inner_loop." + v.name.split("_", 1)[1], float(vals[0])))
            else:
                out.append((v.key, vals.tolist() if v.size > 1 else float(vals[0])))
        return out

    def as_table(self, theta: np.ndarray, scenario) -> dict:
        """The tuned gains as scenario tables (for a TOML overlay)."""
        tables: dict[str, dict] = {}
        for key, value in self.overrides(theta):
            section, name = key.split(".", 1)
            if section == "inner_loop":
                current = list(scenario.raw["inner_loop"][name])
                current[0] = current[1] = value
                value = current
            tables.setdefault(section, {})[name] = value
        return tables


def _number(table, key, low=-math.inf, high=math.inf, integer=False, strict_low=False):
    v = table.get(key)
    name = f"design.{key}"
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise QuadloadError(f"scenario '{name}' = {v!r} must be a finite number")
    if integer and int(v) != v:
        raise QuadloadError(f"scenario '{name}' = {v!r} must be an integer")
    if not ((v > low) if strict_low else (v >= low)) or v > high:
        lo = f"{'>' if strict_low else '>='} {low:g}"
        raise QuadloadError(f"scenario '{name}' = {v:g} is out of range: must be {lo}" + (f" and <= {high:g}" if high < math.inf else ""))
    return int(v) if integer else float(v)


def design_spec(scenario, controller: str) -> DesignSpec:
    """Validate the scenario's [design] table for ``controller``."""
    t = scenario.tables.get("design")
    if not t:
        raise QuadloadError(f"scenario {scenario.name} has no [design] table")
    if controller not in TABLE_OF:
        raise QuadloadError(f"unknown controller '{controller}' for design; valid: {', '.join(TABLE_OF)}")
    allowed = WEIGHTS + CONSTRAINT_KEYS + OTHER_KEYS + tuple(TABLE_OF)
    for key in t:
        if key not in allowed:
            raise QuadloadError(f"unknown scenario key 'design.{key}'; valid: {', '.join(allowed)}")
    weights = {k: _number(t, k, 0.0) for k in WEIGHTS}
    if not any(weights.values()):
        raise QuadloadError("scenario 'design' weights are all zero: the objective would be empty")
    constraints = {
        "min_barrier_margin": _number(t, "min_barrier_margin", 0.0),
        "max_swing_deg": _number(t, "max_swing_deg", 0.0, 90.0, strict_low=True),
        "max_tilt_deg": _number(t, "max_tilt_deg", 0.0, 85.0, strict_low=True),
        "rotor_margin": _number(t, "rotor_margin", 0.0),
        "stability_margin": _number(t, "stability_margin", 0.0),
    }
    scen = t.get("scenarios")
    if not isinstance(scen, list) or not scen or not all(isinstance(s, str) for s in scen):
        raise QuadloadError(f"scenario 'design.scenarios' = {scen!r} must be a list of case names")
    ranges = {}
    for key in ("payload_mass", "cable_length", "cable_stiffness"):
        r = t.get(key)
        if not (isinstance(r, list) and len(r) == 2 and all(isinstance(x, (int, float)) for x in r) and 0 < r[0] <= r[1]):
            raise QuadloadError(f"scenario 'design.{key}' = {r!r} must be [low, high] with 0 < low <= high")
        ranges[key] = (float(r[0]), float(r[1]))
    table = t.get(controller)
    if not isinstance(table, dict) or not table:
        raise QuadloadError(f"scenario has no [design.{controller}] table of decision variables")
    variables = []
    gains_table = scenario.tables.get(TABLE_OF[controller], {})
    for name, bounds in table.items():
        if not (isinstance(bounds, list) and len(bounds) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in bounds)):
            raise QuadloadError(f"scenario 'design.{controller}.{name}' = {bounds!r} must be [low, high]")
        low, high = float(bounds[0]), float(bounds[1])
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise QuadloadError(f"scenario 'design.{controller}.{name}' = [{low:g}, {high:g}] is an empty range: need low < high")
        if name in ATTITUDE:
            current = scenario.raw["inner_loop"][name.split("_", 1)[1]]
            start, key = (float(current[0]),), f"inner_loop.{name.split('_', 1)[1]}"
            if current[0] != current[1]:
                raise QuadloadError(f"design.{controller}.{name} tunes roll and pitch together, but the scenario's inner_loop.{name.split('_', 1)[1]} differs between them")
        else:
            if name not in gains_table:
                raise QuadloadError(f"scenario 'design.{controller}.{name}' is not a gain of [{TABLE_OF[controller]}]; valid: {', '.join(gains_table)}")
            current = gains_table[name]
            start = tuple(float(x) for x in (current if isinstance(current, list) else [current]))
            key = f"{TABLE_OF[controller]}.{name}"
        for i, s in enumerate(start):
            if not low <= s <= high:
                raise QuadloadError(f"scenario 'design.{controller}.{name}' = [{low:g}, {high:g}] excludes the starting gain "
                                    f"{name}[{i}] = {s:g}: widen the bounds or start inside them")
        variables.append(Variable(key=key, name=name, size=len(start), low=low, high=high, start=start))
    return DesignSpec(
        controller=controller, scenarios=tuple(scen), perturbations=_number(t, "perturbations", 0, integer=True),
        perturbation_seed=_number(t, "perturbation_seed", 0, integer=True), ranges=ranges,
        duration_s=_number(t, "duration_s", 0.0, strict_low=True), weights=weights, constraints=constraints,
        max_iter=_number(t, "max_iter", 1, integer=True), generations=_number(t, "generations", 1, integer=True),
        popsize=_number(t, "popsize", 1, integer=True),
        variables=tuple(variables),
    )
