"""Plant parameters from ``robot/params.toml``: one frozen record, validated in one place.

Each value in the TOML file is ``{ value, unit, source }``. Overrides (scenario ``[plant]``
tables, ``--set plant.payload.mass=0.1``, verification perturbations) use the same dotted keys.

A vehicle is a directory holding one URDF (``*.urdf``) and its ``params.toml`` (:func:`robot_files`):
the bundled one is ``robot/``; ``--robot DIR`` (a scenario's top-level ``robot``) names another.
The record remembers its directory (``robot``), so everything built from it (the ``pin.aba`` plant,
the twin, the compiled loop, the NMPC, the design model) is that vehicle's.
"""

from __future__ import annotations

import functools
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from robot import PARAMS_PATH, ROBOT_DIR, URDF_PATH
from toolkit.errors import QuadloadError
from toolkit.validate import Number

_POSITIVE, _NONNEGATIVE = Number(0.0, low_open=True), Number(0.0)
# dotted key in params.toml -> (PlantParams field, its check): the schema of every value
_SPEC: dict[str, tuple[str, Number]] = {
    "quad.mass": ("quad_mass", _POSITIVE),
    "quad.inertia_xx": ("inertia_xx", _POSITIVE),
    "quad.inertia_yy": ("inertia_yy", _POSITIVE),
    "quad.inertia_zz": ("inertia_zz", _POSITIVE),
    "quad.arm_length": ("arm_length", _POSITIVE),
    "payload.mass": ("payload_mass", _POSITIVE),
    "payload.inertia": ("payload_inertia", _POSITIVE),
    "cable.rest_length": ("cable_rest_length", _POSITIVE),
    "cable.stiffness": ("cable_stiffness", _POSITIVE),
    "cable.damping": ("cable_damping", _NONNEGATIVE),
    "cable.min_length": ("cable_min_length", _POSITIVE),
    "rotor.thrust_max": ("thrust_max", _POSITIVE),
    "rotor.time_constant": ("rotor_time_constant", _POSITIVE),
    "rotor.yaw_moment_coefficient": ("yaw_moment_coefficient", _POSITIVE),
    "environment.gravity": ("gravity", _POSITIVE),
    "environment.air_density": ("air_density", _NONNEGATIVE),
    # aerodynamic drag -1/2 rho C_d A |v - w| (v - w) per body (toolkit.plant.wind); >= 0: a negative
    # coefficient or area would push the body along its airspeed
    "aero.quad_drag_coefficient": ("quad_drag_coefficient", _NONNEGATIVE),
    "aero.quad_area": ("quad_area", _NONNEGATIVE),
    "aero.payload_drag_coefficient": ("payload_drag_coefficient", _NONNEGATIVE),
    "aero.payload_area": ("payload_area", _NONNEGATIVE),
}


@dataclass(frozen=True)
class PlantParams:
    """Physical parameters, SI units. See ``robot/params.toml`` for the source of each value."""

    quad_mass: float  # M [kg]
    inertia_xx: float  # [kg m^2], body frame
    inertia_yy: float
    inertia_zz: float
    arm_length: float  # centre to rotor axis [m]
    payload_mass: float  # m [kg]
    payload_inertia: float  # regularising inertia of the point payload [kg m^2]
    cable_rest_length: float  # L0 [m], unstretched
    cable_stiffness: float  # k_s [N/m]
    cable_damping: float  # c_s [N s/m]
    cable_min_length: float  # [m]; shorter stops the run
    thrust_max: float  # per rotor [N]
    rotor_time_constant: float  # first-order motor lag [s]
    yaw_moment_coefficient: float  # reaction torque per thrust [m]
    gravity: float  # g [m/s^2]
    air_density: float  # rho [kg/m^3]
    quad_drag_coefficient: float  # C_d of the quad (frame, rotors) [1]
    quad_area: float  # its reference area [m^2]
    payload_drag_coefficient: float  # C_d of the payload [1]
    payload_area: float  # its reference area [m^2]
    robot: str = ""  # the vehicle's directory (URDF + params.toml), absolute; "" the bundled robot/

    @property
    def total_mass(self) -> float:
        """M + m [kg]."""
        return self.quad_mass + self.payload_mass

    @property
    def static_cable_length(self) -> float:
        """Cable length at rest under the hanging payload, L0 + m g / k_s [m]."""
        return self.cable_rest_length + self.payload_mass * self.gravity / self.cable_stiffness

    @property
    def inertia(self) -> np.ndarray:
        """Quad inertia diag(I_x, I_y, I_z) about its centre of mass, body frame [kg m^2]."""
        return np.array([self.inertia_xx, self.inertia_yy, self.inertia_zz])

    def with_overrides(self, overrides: Mapping[str, float]) -> "PlantParams":
        """A copy with dotted-key overrides applied and validated."""
        changes = {}
        for key, value in overrides.items():
            if key not in _SPEC:
                raise QuadloadError(f"unknown plant parameter '{key}'; valid: {', '.join(_SPEC)}")
            changes[_SPEC[key][0]] = _check(key, value)
        return _check_relations(replace(self, **changes))

    @property
    def urdf_path(self) -> Path:
        """The vehicle's URDF (:func:`robot_files`)."""
        return robot_files(self.robot).urdf if self.robot else URDF_PATH

    @property
    def params_path(self) -> Path:
        """The vehicle's params.toml."""
        return robot_files(self.robot).params if self.robot else PARAMS_PATH

    def as_dotted(self) -> dict[str, float]:
        """The parameters under their params.toml dotted keys."""
        return {key: getattr(self, spec[0]) for key, spec in _SPEC.items()}


def _check(key: str, value) -> float:
    if isinstance(value, str):  # a --set value that did not parse as a number
        raise QuadloadError(f"plant parameter '{key}' = {value!r} is not a number")
    return _SPEC[key][1].check(value, key, "plant parameter")


@dataclass(frozen=True)
class RobotFiles:
    directory: Path
    urdf: Path
    params: Path


def robot_files(directory: Path | str) -> RobotFiles:
    """The URDF and params.toml of a vehicle directory, checked: one line naming what is missing."""
    d = Path(directory).expanduser()
    if not d.is_dir():
        raise QuadloadError(f"--robot {directory}: no such directory (give a directory with a URDF and its params.toml)")
    d = d.resolve()
    urdfs = sorted(d.glob("*.urdf"))
    if not urdfs:
        raise QuadloadError(f"--robot {directory}: no URDF (*.urdf) in {d}")
    if len(urdfs) > 1:
        raise QuadloadError(f"--robot {directory}: {len(urdfs)} URDF files in {d} ({', '.join(u.name for u in urdfs)}); keep one")
    if not (d / "params.toml").is_file():
        raise QuadloadError(f"--robot {directory}: no params.toml in {d} (every value {{ value, unit, source }}, as robot/params.toml)")
    return RobotFiles(d, urdfs[0], d / "params.toml")


def load_plant_params(path: Path | str = PARAMS_PATH, overrides: Mapping[str, float] | None = None,
                      robot: Path | str | None = None) -> PlantParams:
    """Read params.toml (``{value, unit, source}`` per entry), validate, apply ``overrides``;
    ``robot`` (a vehicle directory, :func:`robot_files`) reads that vehicle's file instead."""
    directory = ""
    if robot:
        files = robot_files(robot)
        path, directory = files.params, "" if files.directory == ROBOT_DIR else str(files.directory)
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise QuadloadError(f"parameter file {path} not found") from None
    params = _parse_params(str(path), text, directory)
    return params.with_overrides(overrides) if overrides else params


@functools.lru_cache(maxsize=16)
def _parse_params(path_text: str, text: str, directory: str) -> PlantParams:
    """The validated parameters of one params.toml's ``text`` (keyed by the text itself, so an
    edited file is parsed again). PlantParams is frozen: the cache hands out one immutable
    object. Every scenario a design or a campaign builds reads the file (2.4 ms a parse)."""
    path = Path(path_text)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise QuadloadError(f"parameter file {path} is not valid TOML: {exc}") from None
    values = {}
    for key in _SPEC:
        section, name = key.split(".")
        entry = raw.get(section, {}).get(name)
        if not isinstance(entry, dict) or "value" not in entry:
            raise QuadloadError(f"parameter file {path}: '{key}' is missing (expected {{ value, unit, source }})")
        for meta in ("unit", "source"):
            if not isinstance(entry.get(meta), str):
                raise QuadloadError(f"parameter file {path}: '{key}' has no '{meta}'")
        values[_SPEC[key][0]] = _check(key, entry["value"])
    known = {k.split(".")[0]: set() for k in _SPEC}
    for k in _SPEC:
        known[k.split(".")[0]].add(k.split(".")[1])
    for section, table in raw.items():
        for name in table if isinstance(table, dict) else [None]:
            if section not in known or name not in known[section]:
                raise QuadloadError(f"parameter file {path}: unknown entry '{section}.{name}'")
    return _check_relations(PlantParams(**values, robot=directory))


def _check_relations(params: PlantParams) -> PlantParams:
    if params.cable_min_length >= params.cable_rest_length:
        raise QuadloadError(
            f"plant parameter 'cable.min_length' = {params.cable_min_length:g} must be < "
            f"'cable.rest_length' = {params.cable_rest_length:g}"
        )
    return params


PLANT_PARAM_KEYS = tuple(_SPEC)


def dotted_key(field_name: str) -> str:
    """The params.toml key of a :class:`PlantParams` field (e.g. ``payload_mass`` -> ``payload.mass``)."""
    return next(k for k, spec in _SPEC.items() if spec[0] == field_name)
assert {f.name for f in fields(PlantParams)} - {"robot"} == {s[0] for s in _SPEC.values()}
