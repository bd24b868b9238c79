"""Scenarios are data: TOML files in ``examples/scenarios/``, overridden with ``--set key=value``.

A scenario file may name a ``base`` file (relative to itself) whose tables it extends; tables
merge key by key, the child winning. ``--set section.key=value`` overrides any existing key
(values parse as TOML, and ``1,2,3`` as a list of numbers); an unknown key is an error that lists
the valid ones. Everything is validated here, before anything runs, with errors that name the
field and its allowed range.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from toolkit.errors import QuadloadError, warn_once
from toolkit.laws import specs, wrappers
from toolkit.model.params import PlantParams, load_plant_params
from toolkit.model.reference import Reference
from toolkit.plant.inner_loop import InnerLoopGains
from toolkit.plant.wind import Wind
from toolkit.simulation.disturbances import BODIES, Disturbance
from toolkit.simulation.loop import Rates
from toolkit.simulation.overrides import (  # noqa: F401 (re-exported: the scenario's editing API)
    PLANT_TABLES,
    apply_gains,
    apply_overrides,
    flatten,
    parse_value,
    robot_override,
    set_key,
)
from toolkit.simulation.references import acceleration_limit_warning, check_initial_inside, reference_of
from toolkit.simulation.stops import Limits
from toolkit.validate import MISSING, Choice, Either, Flag, Number, Text, Vector, check_keys, check_table

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "examples" / "scenarios"
TOP_LEVEL_KEYS = ("name", "description", "base", "duration_s", "robot")


def available_cases() -> list[str]:
    """Scenario names in :data:`SCENARIO_DIR` (files that are not only a base for others)."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml") if p.stem != "base")


def case_description(case: str) -> str:
    """The one-line ``description`` of a scenario in :data:`SCENARIO_DIR` (its base's, if it has none)."""
    return str(_read(_resolve(case)).get("description", ""))


def _resolve(case: str | Path) -> Path:
    path = Path(case)
    if path.suffix == ".toml" and path.is_file():
        return path
    candidate = SCENARIO_DIR / f"{case}.toml"
    if candidate.is_file():
        return candidate
    raise QuadloadError(f"unknown case '{case}'; valid: {', '.join(available_cases())} (or a path to a .toml file)")


def _read(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    if path in seen:
        raise QuadloadError(f"scenario {path}: 'base' files form a cycle")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise QuadloadError(f"scenario {path} is not valid TOML: {exc}") from None
    base = raw.pop("base", None)
    if base is None:
        return raw
    base_path = (path.parent / base).resolve()
    if not base_path.is_file():
        raise QuadloadError(f"scenario {path}: base file {base} not found")
    merged = _read(base_path, seen + (path,))
    _merge(merged, raw)
    return merged


def _merge(into: dict, update: Mapping) -> None:
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = copy.deepcopy(value)


# --- schemas of the scenario's own tables (the laws declare theirs) ------------------------------

_HZ = Number(0.0, 1e5, low_open=True, unit="Hz")
TOP_SCHEMA = {"name": Text(default=""), "description": Text(default=""), "duration_s": Number(0.0, 3600.0, low_open=True, unit="s"),
              "robot": Text(default="")}
RATES_SCHEMA = {"plant_hz": _HZ, "attitude_hz": _HZ, "position_hz": _HZ}
INITIAL_SCHEMA = {
    "quad_position": Vector(3, broadcast=False, unit="m"), "quad_velocity": Vector(3, broadcast=False, unit="m/s"),
    "quad_euler": Vector(3, broadcast=False, unit="rad"), "quad_euler_rate": Vector(3, broadcast=False, unit="rad/s"),
    "swing": Vector(2, broadcast=False, unit="rad"), "swing_rate": Vector(2, broadcast=False, unit="rad/s"),
    "cable_length": Either("static", Number(0.0, 10.0, low_open=True, unit="m"), default=None),
    "cable_rate": Number(unit="m/s"),
    "rotor_thrust": Either("hover", Vector(4, broadcast=False, low=0.0, unit="N"), default=None),
}
TASK_SCHEMA = {"set_point": Vector(3, broadcast=False, unit="m"), "yaw": Number(-math.pi, math.pi, unit="rad"),
               "k_c": Vector(3, low=0.0, low_open=True, broadcast=False, unit="m")}
LIMITS_SCHEMA = {"max_position_error_m": Number(0.0, low_open=True), "max_speed_m_s": Number(0.0, low_open=True),
                 "max_tilt_deg": Number(0.0, 85.0, low_open=True), "max_swing_deg": Number(0.0, 90.0, low_open=True)}
# ranges: InnerLoopGains checks them (its messages are the ones its library users see too)
INNER_SCHEMA = {"k_p": Vector(3, broadcast=False), "k_d": Vector(3, broadcast=False), "k_r": Vector(3, broadcast=False),
                "max_rate_rad_s": Number(unit="rad/s"), "max_tilt_deg": Number(unit="deg"), "min_vertical_force": Number(unit="N")}
WIND_SCHEMA = {
    "drag": Flag(), "speed": Number(0.0, 60.0, unit="m/s"), "direction_deg": Number(-360.0, 360.0, unit="deg"),
    "turbulence_intensity": Vector(3, low=0.0, high=1.0, broadcast=False), "scale_length_m": Vector(3, low=0.0, low_open=True, high=1000.0, broadcast=False, unit="m"),
    "seed": Number(0, 2**63 - 1, integer=True),
}
DISTURBANCE_SCHEMA = {"body": Choice(BODIES), "start_s": Number(0.0, unit="s"), "duration_s": Number(0.0, low_open=True, unit="s"),
                      "force": Vector(3, broadcast=False, unit="N")}


def _table(raw: Mapping, name: str) -> dict:
    value = raw.get(name, {})
    if not isinstance(value, dict):
        raise QuadloadError(f"scenario '{name}' must be a table")
    return value


@dataclass(frozen=True)
class Initial:
    """Initial plant state. Angles [rad], positions [m], rates per second; None = default."""

    quad_position: tuple[float, float, float]
    quad_velocity: tuple[float, float, float]
    quad_euler: tuple[float, float, float]
    quad_euler_rate: tuple[float, float, float]
    swing: tuple[float, float]  # (alpha, beta)
    swing_rate: tuple[float, float]
    cable_length: float | None  # None: static stretch L0 + m g / k_s
    cable_rate: float
    rotor_thrust: tuple[float, float, float, float] | None  # None: hover, (M+m) g / 4 each


@dataclass(frozen=True)
class Task:
    """Set point R_d [m], yaw psi_d [rad] and barrier half-widths k_c [m] (|R_b,i| < k_c,i)."""

    set_point: tuple[float, float, float]
    yaw: float
    k_c: tuple[float, float, float]


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    path: Path
    duration_s: float
    plant: PlantParams
    rates: Rates
    initial: Initial
    task: Task
    limits: Limits
    inner: InnerLoopGains
    disturbances: tuple[Disturbance, ...]
    reference: Reference  # R_d(t) and its corridor ([reference], [[corridor]]; else the set point held in k_c)
    wind: Wind  # [wind]: aerodynamic drag (off: the paper's plant), steady wind, Dryden turbulence
    tables: Mapping[str, Mapping] = field(repr=False)  # the laws' tables and [design], [verify] as run
    raw: Mapping = field(repr=False)  # the whole scenario as run, after --set
    # the plant simulated, when it is not the one the controller is built for ([true_plant]:
    # dotted overrides of [plant]; a counterexample's perturbed plant, say); None: the same
    true_plant: PlantParams | None = None

    @property
    def simulated_plant(self) -> PlantParams:
        """The plant a run simulates (``true_plant``, else the controller's ``plant``)."""
        return self.plant if self.true_plant is None else self.true_plant

    def digest(self) -> str:
        """A short hash of the scenario as run (after --gains and --set): run.json's scenario_hash."""
        text = json.dumps(self.raw, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def table(self, name: str) -> Mapping:
        if name not in self.tables:
            raise QuadloadError(f"scenario {self.name} has no [{name}] table")
        return self.tables[name]

    def initial_state(self, layout, params: PlantParams | None = None) -> np.ndarray:
        """The plant state y0 (:class:`toolkit.model.robot.PlantLayout`) of ``initial`` on the
        plant ``params`` (default the scenario's: the cable's static stretch and the hover thrust
        depend on it)."""
        return initial_state(self.initial, self.plant if params is None else params, layout)


def initial_state(ini: Initial, params: PlantParams, layout) -> np.ndarray:
    """The plant state y0 of the initial conditions ``ini`` on the plant ``params``."""
    y = np.zeros(layout.state.size)
    nq = layout.nq
    y[layout.pos] = ini.quad_position
    y[nq + layout.pos.start:nq + layout.pos.stop] = ini.quad_velocity
    for k, j in enumerate(layout.euler):
        y[j] = ini.quad_euler[k]
        y[nq + j] = ini.quad_euler_rate[k]
    y[layout.alpha], y[layout.beta] = ini.swing
    y[nq + layout.alpha], y[nq + layout.beta] = ini.swing_rate
    y[layout.cable] = params.static_cable_length if ini.cable_length is None else ini.cable_length
    y[nq + layout.cable] = ini.cable_rate
    y[layout.state.rotor] = (params.total_mass * params.gravity / 4,) * 4 if ini.rotor_thrust is None else ini.rotor_thrust
    return y


ANALYSIS_TABLES = ("design", "verify")  # read by quadload design and quadload verify
RECORD_TABLES = ("counterexample",)  # provenance a file carries (what found it), not simulation input


def law_tables() -> dict[str, dict]:
    """Every registered law's and law wrapper's scenario table and its schema (laws may share one table)."""
    tables = {spec.table: spec.schema for spec in specs() if spec.table is not None}
    tables.update({w.table: w.schema for w in wrappers() if w.table is not None})
    return tables


def _plain(value):
    return list(value) if isinstance(value, tuple) else value


def with_law_defaults(raw: dict) -> dict:
    """A law whose table is absent from the scenario but whose schema gives every key a default
    gets that table, filled with the defaults (so ``--set <table>.<key>=...`` works for it too)."""
    for spec in specs():
        if spec.table and spec.table not in raw and spec.schema and all(f.default is not MISSING for f in spec.schema.values()):
            raw[spec.table] = {k: _plain(f.default) for k, f in spec.schema.items()}
    return raw


def _check_law_tables(raw: Mapping) -> None:
    # every law's table is checked at load (its keys, types and ranges), not when the law first runs
    for table, schema in law_tables().items():
        if table in raw:
            check_table(_table(raw, table), table, schema)


def scenario_mapping(case: str | Path, overrides: Sequence[str] = (), gains: Sequence[str | Path] = ()) -> dict:
    """The merged scenario mapping of ``case`` with its gains overlays and ``--set`` overrides
    applied, not yet validated (:func:`load_scenario` validates it)."""
    raw = with_law_defaults(_read(_resolve(case)))
    for g in gains:
        apply_gains(raw, g)
    return apply_overrides(raw, overrides)


def load_scenario(case: str | Path, overrides: Sequence[str] = (), plant_overrides: Mapping[str, float] | None = None,
                  gains: Sequence[str | Path] = ()) -> Scenario:
    """Load, merge, override and validate a scenario (by name in ``examples/scenarios`` or path).
    Gains overlays apply first (in order), then the ``--set`` overrides."""
    path = _resolve(case)
    raw = scenario_mapping(path, overrides, gains)
    if plant_overrides:
        raw.setdefault("plant", {}).update(plant_overrides)
    return scenario_from_mapping(raw, path)


def with_tables(scenario: Scenario, edits: Mapping[str, Mapping]) -> Scenario:
    """``scenario`` with keys of some tables set (``edits``: table -> {key: value}, each key one
    that exists, as ``--set`` would take it), validated as :func:`scenario_from_mapping` would.

    When every edited table is a law's or ``[inner_loop]`` and the reference is a set point (the
    only cross-field rule on ``[inner_loop]``, the reference's acceleration warning, then does not
    apply), only those tables are checked again and the rest of ``scenario`` is kept: what
    ``quadload design`` does to every candidate gain set, 10x faster than re-reading the whole
    mapping (tests/test_design.py checks the two give equal scenarios). Anything else goes
    through :func:`scenario_from_mapping`."""
    laws = law_tables()
    sub = {t: copy.deepcopy(scenario.raw[t]) for t in edits if t in scenario.raw and isinstance(scenario.raw[t], dict)}
    fast = len(sub) == len(edits) and not scenario.reference.moving and all(t in laws or t == "inner_loop" for t in edits)
    if not fast:
        raw = copy.deepcopy(dict(scenario.raw))
        for t, values in edits.items():
            for k, v in values.items():
                set_key(raw, f"{t}.{k}", v, source="design")
        return scenario_from_mapping(raw, scenario.path)
    for t, values in edits.items():
        for k, v in values.items():
            set_key(sub, f"{t}.{k}", v, source="design")
    raw, tables, inner = dict(scenario.raw), dict(scenario.tables), scenario.inner
    for t, table in sub.items():
        if t == "inner_loop":
            values = check_table(table, "inner_loop", INNER_SCHEMA)
            values["max_rate"] = values.pop("max_rate_rad_s")
            inner = InnerLoopGains(**values)
        else:
            check_table(table, t, laws[t])
            tables[t] = copy.deepcopy(table)
        raw[t] = table
    return replace(scenario, inner=inner, tables=tables, raw=raw)


def scenario_from_mapping(raw: dict, path: Path) -> Scenario:
    """The validated :class:`Scenario` of a merged scenario mapping (every table checked, the
    cross-field rules after)."""
    tables = tuple(law_tables()) + ANALYSIS_TABLES
    sections = ("plant", "true_plant", "rates", "initial", "task", "limits", "inner_loop", "disturbance",
                "reference", "corridor", "wind") + tables + RECORD_TABLES
    check_keys(raw, "(top level)", list(TOP_LEVEL_KEYS) + list(sections))
    top = check_table({k: raw[k] for k in TOP_SCHEMA if k in raw}, "", TOP_SCHEMA)
    _check_law_tables(raw)
    # the vehicle: a directory (relative to the scenario file) with a URDF and its params.toml; "" the bundled robot/
    robot = (path.parent / top["robot"]) if top["robot"] else None
    plant = load_plant_params(overrides=dict(_table(raw, "plant")), robot=robot)
    true_plant = plant.with_overrides(dict(_table(raw, "true_plant"))) if raw.get("true_plant") else None
    r = check_table(_table(raw, "rates"), "rates", RATES_SCHEMA)
    rates = Rates(**r)
    rates.steps()

    i = check_table(_table(raw, "initial"), "initial", INITIAL_SCHEMA)
    for k, name in enumerate(("alpha", "beta")):
        if not abs(i["swing"][k]) < math.pi / 2:
            raise QuadloadError(f"scenario 'initial.swing[{k}]' ({name}) = {i['swing'][k]:g} rad is out of range: |{name}| must be < pi/2 (90 deg, Assumption 1)")
    if i["cable_length"] is not None and i["cable_length"] <= plant.cable_min_length:
        raise QuadloadError(f"scenario 'initial.cable_length' = {i['cable_length']:g} m is out of range: must be > cable.min_length = {plant.cable_min_length:g} m")
    if i["rotor_thrust"] is not None and not all(f <= plant.thrust_max for f in i["rotor_thrust"]):
        raise QuadloadError(f"scenario 'initial.rotor_thrust' = {list(i['rotor_thrust'])} is out of range: each in [0, {plant.thrust_max:g}] N")
    if abs(i["quad_euler"][1]) >= math.radians(80) or abs(i["quad_euler"][0]) >= math.radians(80):
        raise QuadloadError("scenario 'initial.quad_euler' roll and pitch must be within +-80 deg")
    initial = Initial(**i)

    task = Task(**check_table(_table(raw, "task"), "task", TASK_SCHEMA))
    for k, axis in enumerate("xyz"):
        kc = task.k_c[k]
        if not abs(task.set_point[k]) < kc:
            raise QuadloadError(
                f"scenario 'task.set_point[{k}]' = {task.set_point[k]:g} m is outside its barrier: |{axis}_d| must be < task.k_c[{k}] = {kc:g} m")
        if not abs(initial.quad_position[k]) < kc:
            raise QuadloadError(
                f"scenario 'initial.quad_position[{k}]' = {initial.quad_position[k]:g} m is outside the barrier: |{axis}| must be < task.k_c[{k}] = {kc:g} m")

    limits = Limits(**check_table(_table(raw, "limits"), "limits", LIMITS_SCHEMA))
    inner_values = check_table(_table(raw, "inner_loop"), "inner_loop", INNER_SCHEMA)
    inner_values["max_rate"] = inner_values.pop("max_rate_rad_s")  # the table mixes deg and rad/s: units in its keys
    inner = InnerLoopGains(**inner_values)

    w = check_table(_table(raw, "wind"), "wind", WIND_SCHEMA)
    if not w["drag"] and w["speed"] > 0:  # (the turbulence scales with the speed: without it, none)
        raise QuadloadError(f"scenario 'wind.speed' = {w['speed']:g} m/s with wind.drag = false: the wind acts through the drag; "
                            "set wind.drag = true (or the speed to 0)")
    wind = Wind(**w)

    reference = reference_of(raw, task.set_point, task.k_c)
    if reference.moving:
        check_initial_inside(reference, initial.quad_position)
        problem = acceleration_limit_warning(reference, plant, inner.max_tilt_deg)
        if problem is not None:
            warn_once(problem)

    dist = raw.get("disturbance", [])
    if not isinstance(dist, list):
        raise QuadloadError("scenario 'disturbance' must be an array of tables ([[disturbance]])")
    disturbances = tuple(Disturbance(**check_table(d, f"disturbance[{k}]", DISTURBANCE_SCHEMA)) for k, d in enumerate(dist))

    return Scenario(
        name=str(top["name"] or path.stem), description=str(top["description"]), path=path,
        duration_s=top["duration_s"], plant=plant, true_plant=true_plant, rates=rates, initial=initial, task=task, limits=limits, inner=inner,
        disturbances=disturbances, reference=reference, wind=wind,
        tables={k: copy.deepcopy(raw[k]) for k in tables if k in raw},
        raw=copy.deepcopy(raw),
    )
