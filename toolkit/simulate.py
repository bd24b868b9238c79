"""The multi-rate closed loop and its result record.

Per plant step (``dt`` = 1 / plant_hz): the position controller runs every ``position_every``
steps (zero-order hold of its force command F), the inner loop every ``attitude_every`` steps
(zero-order hold of the rotor commands), then the plant advances one RK4 step. Every signal is
logged at the plant rate. A run stops early with an :class:`ExitStatus` saying why.
"""

from __future__ import annotations

import enum
import json
import math
import os
import tempfile
import time
import zipfile
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from toolkit.buffers import bind
from toolkit.errors import QuadloadError
from toolkit.inner_loop import INNER_OUT
from toolkit.model import N_ROTORS, PlantLayout, load_model
from toolkit.state import OBS


class ExitStatus(enum.Enum):
    """Why a run ended (after RotorPy's ExitStatus)."""

    FINISHED = "finished"
    DIVERGED = "diverged"
    NON_FINITE = "non-finite state"
    CONSTRAINT_VIOLATED = "constraint violated"
    SOLVER_FAILED = "solver failed"


@runtime_checkable
class Controller(Protocol):
    """A position-loop controller: observation -> force command F [N, world frame]."""

    name: str
    signal_names: tuple[str, ...]  # internal signals logged each control step (e.g. "L_hat")

    def reset(self) -> None:
        """Restore the initial internal state (integrators, estimates, warm starts)."""

    def __call__(self, t: float, obs: np.ndarray) -> np.ndarray:
        """Force command F [N] at time t [s] for observation ``obs`` (:data:`toolkit.state.OBS`)."""

    def signals(self) -> np.ndarray:
        """Current values of ``signal_names``."""


class RunTimeout(Exception):
    """A run passed its wall-time deadline."""


class ControllerStop(Exception):
    """Raised by a controller that cannot go on; the run stops with ``status`` and ``reason``."""

    def __init__(self, status: ExitStatus, reason: str):
        super().__init__(reason)
        self.status, self.reason = status, reason


@dataclass
class ConstantForce:
    """Open-loop force command (the 'uncontrolled' and 'hover' demo cases)."""

    force: np.ndarray
    name: str = "constant_force"
    signal_names: tuple[str, ...] = ()

    def reset(self) -> None:
        pass

    def __call__(self, t: float, obs: np.ndarray) -> np.ndarray:
        return self.force

    def signals(self) -> np.ndarray:
        return np.zeros(0)


@dataclass(frozen=True)
class Limits:
    """When a run stops early. Distances [m] from the set point, speeds [m/s], angles [deg]."""

    max_position_error_m: float = 50.0
    max_speed_m_s: float = 50.0
    max_tilt_deg: float = 80.0  # quad pitch/roll: the ZYX Euler chain locks at 90 deg
    max_swing_deg: float = 90.0  # Assumption 1: payload below the quad


@dataclass(frozen=True)
class Disturbance:
    """A force pulse [N, world frame] on ``body`` ('quad' or 'payload') during [start_s, start_s + duration_s)."""

    body: str
    start_s: float
    duration_s: float
    force: tuple[float, float, float]


# The arrays every saved trajectory has (SI units, angles in radians, world frame, z up).
NPZ_ARRAYS = {
    "t": "time [s]",
    "quad_position": "R_b (N,3) [m]",
    "quad_velocity": "R_b_dot (N,3) [m/s]",
    "quad_euler": "(phi, theta, psi) (N,3) [rad], ZYX",
    "payload_position": "R_h (N,3) [m]",
    "payload_velocity": "R_h_dot (N,3) [m/s]",
    "alpha": "swing angle in the x-z plane (N,) [rad]",
    "beta": "swing angle out of the x-z plane (N,) [rad]",
    "cable_length": "|R_h - R_b| (N,) [m]",
    "cable_tension": "(N,) [N]",
    "rotor_thrust": "actual rotor thrusts (N,4) [N]",
    "rotor_command": "commanded rotor thrusts after saturation (N,4) [N]",
    "force_command": "position controller output F (N,3) [N]",
    "set_point": "R_d (3,) [m]",
}


@dataclass(frozen=True)
class Trajectory:
    """A finished run: named signals sampled at the plant rate and an exit status.

    ``state`` rows use the plant layout (``layout``); ``obs`` rows :data:`toolkit.state.OBS`;
    ``signals`` holds controller and inner-loop signals by name (e.g. ``L_hat``, ``euler_d``).
    Arrays are read-only.
    """

    t: np.ndarray
    state: np.ndarray
    obs: np.ndarray
    force_command: np.ndarray
    rotor_command: np.ndarray
    cable_tension: np.ndarray
    payload_position: np.ndarray
    payload_velocity: np.ndarray
    signals: Mapping[str, np.ndarray]
    status: ExitStatus
    reason: str
    set_point: np.ndarray
    layout: PlantLayout | None = None
    meta: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self):
        for name in ("t", "state", "obs", "force_command", "rotor_command", "cable_tension",
                     "payload_position", "payload_velocity", "set_point"):
            getattr(self, name).setflags(write=False)
        for arr in self.signals.values():
            arr.setflags(write=False)

    # named signals, from world-frame geometry (the observation map)
    @property
    def quad_position(self) -> np.ndarray:
        return self.obs[:, OBS.R_b]

    @property
    def quad_velocity(self) -> np.ndarray:
        return self.obs[:, OBS.R_b_dot]

    @property
    def quad_euler(self) -> np.ndarray:
        return self.obs[:, OBS.euler]

    @property
    def alpha(self) -> np.ndarray:
        return self.obs[:, OBS.alpha]

    @property
    def beta(self) -> np.ndarray:
        return self.obs[:, OBS.beta]

    @property
    def cable_length(self) -> np.ndarray:
        return self.obs[:, OBS.L]

    @property
    def rotor_thrust(self) -> np.ndarray:
        if self.layout is None:
            raise AttributeError("rotor_thrust needs the plant layout")
        return self.state[:, self.layout.state.rotor]

    @property
    def finished(self) -> bool:
        return self.status is ExitStatus.FINISHED

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array under its saved name (:data:`NPZ_ARRAYS` plus controller signals)."""
        out = {
            "t": self.t, "quad_position": self.quad_position, "quad_velocity": self.quad_velocity,
            "quad_euler": self.quad_euler, "payload_position": self.payload_position,
            "payload_velocity": self.payload_velocity, "alpha": self.alpha, "beta": self.beta,
            "cable_length": self.cable_length, "cable_tension": self.cable_tension,
            "rotor_thrust": self.rotor_thrust, "rotor_command": self.rotor_command,
            "force_command": self.force_command, "set_point": self.set_point,
        }
        for name, arr in self.signals.items():
            out[name] = arr
        return out


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Write a file whole or not at all: write to a temporary file beside it, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(Path(tmp))
        # mkstemp makes the file owner-only; give it the mode a plain open() would (reports are shared)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_trajectory(traj: Trajectory, path: Path | str) -> Path:
    """Save as ``.npz`` (arrays of :meth:`Trajectory.arrays`, plus status, reason and meta as JSON)."""
    path = Path(path)
    arrays = traj.arrays()
    arrays["state"] = traj.state
    arrays["obs"] = traj.obs
    arrays["status"] = np.array(traj.status.value)
    arrays["reason"] = np.array(traj.reason)
    arrays["meta_json"] = np.array(json.dumps(traj.meta, default=_jsonable))

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    atomic_write(path, write)
    return path


# Beyond NPZ_ARRAYS, what save_trajectory writes and load_trajectory needs to rebuild the record.
_NPZ_RECORD = ("state", "obs", "status", "reason", "meta_json")
# Columns of the (N, k) arrays; None for (N,); the set point is (3,).
_NPZ_WIDTH = {
    "t": None, "quad_position": 3, "quad_velocity": 3, "quad_euler": 3, "payload_position": 3,
    "payload_velocity": 3, "alpha": None, "beta": None, "cable_length": None, "cable_tension": None,
    "rotor_thrust": N_ROTORS, "rotor_command": N_ROTORS, "force_command": 3,
}
# The named arrays that repeat a column of obs (save_trajectory writes them from it)
_NPZ_FROM_OBS = {
    "quad_position": OBS.R_b, "quad_velocity": OBS.R_b_dot, "quad_euler": OBS.euler,
    "alpha": OBS.alpha, "beta": OBS.beta, "cable_length": OBS.L,
}


def load_trajectory(path: Path | str) -> Trajectory:
    """Read a trajectory written by :func:`save_trajectory` back into a :class:`Trajectory`.

    Every array of :data:`NPZ_ARRAYS` plus ``state``, ``obs``, ``status``, ``reason`` and
    ``meta_json`` must be present with one row per sample (``len(t)``) and the documented width,
    and the named copies of ``obs`` columns must agree with ``obs``. A missing, truncated or
    malformed file raises one :class:`QuadloadError` naming the file and the array.
    Other arrays of length ``len(t)`` come back as ``signals``.
    """
    path = Path(path)
    if not path.is_file():
        raise QuadloadError(f"trajectory file {path} not found")
    required = tuple(NPZ_ARRAYS) + _NPZ_RECORD
    read_errors = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error)
    try:
        npz = np.load(path, allow_pickle=False)
    except read_errors as exc:
        raise QuadloadError(f"trajectory file {path} is not a readable .npz file ({_first_line(exc)}); "
                            "write it with quadload simulate") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise QuadloadError(f"trajectory file {path} holds a single array, not the .npz archive quadload simulate writes")
    data: dict[str, np.ndarray] = {}
    with npz:
        missing = [name for name in required if name not in npz.files]
        if missing:
            raise QuadloadError(f"trajectory file {path} lacks the array '{missing[0]}'"
                                f"{f' (and {len(missing) - 1} more)' if len(missing) > 1 else ''}; "
                                f"required: {', '.join(required)}")
        for name in npz.files:
            try:
                data[name] = npz[name]
            except read_errors as exc:
                raise QuadloadError(f"trajectory file {path}: array '{name}' cannot be read, the file is "
                                    f"truncated or damaged ({_first_line(exc)})") from None

    def bad(name: str, why: str) -> QuadloadError:
        return QuadloadError(f"trajectory file {path}: array '{name}' {why}")

    for name in ("status", "reason", "meta_json"):
        if data[name].shape != () or data[name].dtype.kind != "U":
            raise bad(name, f"must be a text scalar, got dtype {data[name].dtype} shape {data[name].shape}")
    t = data["t"]
    if t.ndim != 1 or t.size < 1 or t.dtype.kind != "f":
        raise bad("t", f"must be a non-empty 1-D float array, got dtype {t.dtype} shape {t.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
        raise bad("t", "must be finite and strictly increasing")
    n = t.size
    layout = load_model().layout
    widths = dict(_NPZ_WIDTH, state=layout.state.size, obs=OBS.size)
    for name, width in widths.items():
        arr = data[name]
        shape = (n,) if width is None else (n, width)
        if arr.shape != shape or arr.dtype.kind != "f":
            raise bad(name, f"must be a float array of shape {shape} (one row per sample of 't'), "
                            f"got dtype {arr.dtype} shape {arr.shape}")
    if data["set_point"].shape != (3,) or data["set_point"].dtype.kind != "f":
        raise bad("set_point", f"must be 3 floats, got dtype {data['set_point'].dtype} shape {data['set_point'].shape}")
    obs = data["obs"]
    for name, index in _NPZ_FROM_OBS.items():
        if not np.array_equal(data[name], obs[:, index], equal_nan=True):
            raise bad(name, "disagrees with the matching columns of 'obs' (the file was edited or damaged)")
    if not np.array_equal(data["rotor_thrust"], data["state"][:, layout.state.rotor], equal_nan=True):
        raise bad("rotor_thrust", "disagrees with the rotor columns of 'state' (the file was edited or damaged)")
    status_text = str(data["status"])
    try:
        status = ExitStatus(status_text)
    except ValueError:
        raise bad("status", f"= '{status_text}' is not one of {', '.join(s.value for s in ExitStatus)}") from None
    try:
        meta = json.loads(str(data["meta_json"]))
    except json.JSONDecodeError as exc:
        raise bad("meta_json", f"is not valid JSON ({exc.msg})") from None
    if not isinstance(meta, dict):
        raise bad("meta_json", "must hold a JSON object")
    skip = set(required)
    signals = {}
    for name, arr in data.items():
        if name in skip:
            continue
        if arr.ndim < 1 or arr.shape[0] != n:
            raise bad(name, f"(a signal) must have one row per sample of 't' ({n}), got shape {arr.shape}")
        signals[name] = arr
    return Trajectory(
        t=t, state=data["state"], obs=obs, force_command=data["force_command"],
        rotor_command=data["rotor_command"], cable_tension=data["cable_tension"],
        payload_position=data["payload_position"], payload_velocity=data["payload_velocity"],
        signals=signals, status=status, reason=str(data["reason"]), set_point=data["set_point"],
        layout=layout, meta=meta,
    )


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, enum.Enum):
        return value.value
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


@dataclass(frozen=True)
class Rates:
    """Loop rates [Hz]; each must divide the next faster one."""

    plant_hz: float = 1000.0
    attitude_hz: float = 1000.0
    position_hz: float = 200.0

    def steps(self) -> tuple[float, int, int]:
        """(plant dt [s], plant steps per attitude update, plant steps per position update)."""
        def ratio(fast: float, slow: float, name: str) -> int:
            k = fast / slow
            if not (slow > 0 and abs(k - round(k)) < 1e-9 and round(k) >= 1):
                raise QuadloadError(f"rates.{name} = {slow:g} Hz must divide rates.plant_hz = {self.plant_hz:g} Hz into whole steps")
            return int(round(k))

        if not (self.plant_hz > 0 and math.isfinite(self.plant_hz)):
            raise QuadloadError(f"rates.plant_hz = {self.plant_hz} is out of range: must be > 0")
        a = ratio(self.plant_hz, self.attitude_hz, "attitude_hz")
        p = ratio(self.plant_hz, self.position_hz, "position_hz")
        if p % a:
            raise QuadloadError(f"rates.position_hz = {self.position_hz:g} must divide rates.attitude_hz = {self.attitude_hz:g}")
        return 1.0 / self.plant_hz, a, p


def simulate(
    system,
    controller: Controller,
    y0: np.ndarray,
    duration_s: float,
    set_point: np.ndarray,
    inner_gains: np.ndarray,
    yaw_d: float = 0.0,
    rates: Rates = Rates(),
    limits: Limits = Limits(),
    disturbances: tuple[Disturbance, ...] = (),
    meta: Mapping[str, object] | None = None,
    deadline: float | None = None,
) -> Trajectory:
    """Run the closed loop from plant state ``y0`` for ``duration_s`` [s].

    ``deadline`` (a ``time.perf_counter()`` value) bounds the wall time: past it the run raises
    :class:`RunTimeout` (campaigns use it as a per-sample timeout).

    ``system`` is a :class:`toolkit.system.System` (the ``pin.aba`` plant, the twin's observation,
    tension and payload Functions, the inner loop). CasADi Functions are called through
    preallocated buffers (about 0.3 us a call); the plant is ``system.plant.step``.
    """
    plant = system.plant
    dt, att_every, pos_every = rates.steps()
    if abs(plant.dt - dt) > 1e-15:
        raise QuadloadError(f"plant step {plant.dt} s does not match rates.plant_hz = {rates.plant_hz}")
    n_steps = int(round(duration_s / dt))
    if not (duration_s > 0 and n_steps >= 1):
        raise QuadloadError(f"duration_s = {duration_s} is out of range: must be >= one plant step ({dt} s)")
    lay = plant.layout
    n = n_steps + 1
    n_in = N_ROTORS + INNER_OUT.size
    Y = np.empty((n, lay.state.size))
    O = np.empty((n, OBS.size))
    P = np.empty((n, 7))  # tension, payload position, payload velocity
    Fc = np.zeros((n, 3))  # written at control steps, held in between (filled after the loop)
    S_ctl = np.zeros((n, len(controller.signal_names)))
    written = np.zeros(n, dtype=bool)
    In = np.empty((n, n_in))  # rotor commands and inner-loop signals
    ctl_time = np.zeros(n)

    # preallocated buffers bound to the CasADi Functions
    y_buf, obs_buf, extra = np.zeros(lay.state.size), np.zeros(OBS.size), np.zeros(7)
    F_buf, psi_buf, inner_buf = np.zeros(3), np.array([float(yaw_d)]), np.zeros(n_in)
    u_buf = inner_buf[:N_ROTORS]
    gains_buf = np.asarray(inner_gains, dtype=float).copy()
    keep: list = []
    observe = bind(system.twin.observe, [y_buf], [obs_buf], keep)
    inner = bind(system.inner_loop, [obs_buf, F_buf, psi_buf, gains_buf], [u_buf, inner_buf[N_ROTORS:]], keep)
    tension = bind(system.twin.tension, [y_buf], [extra[0:1]], keep)
    payload = bind(system.twin.payload, [y_buf], [extra[1:4], extra[4:7]], keep)

    # per-step disturbance forces (None when there is none)
    d_quad = [None] * n
    d_payload = [None] * n
    for d in disturbances:
        target = d_quad if d.body == "quad" else d_payload
        force = np.asarray(d.force, dtype=float)
        for k in range(max(0, int(round(d.start_s / dt))), min(n, int(round((d.start_s + d.duration_s) / dt)))):
            target[k] = force if target[k] is None else target[k] + force
    check = _Checker(np.asarray(set_point, dtype=float), limits, plant.params.cable_min_length)
    status, reason = ExitStatus.FINISHED, f"ran the full {duration_s:g} s"
    step = plant.step

    controller.reset()
    Y[0] = y0
    last = n - 1
    for i in range(n):
        if deadline is not None and i % 1000 == 0 and time.perf_counter() > deadline:
            raise RunTimeout(f"wall-time deadline passed at simulated t = {i * dt:.3f} s")
        y_buf[:] = Y[i]
        observe()
        tension()
        payload()
        O[i] = obs_buf
        P[i] = extra
        t = i * dt
        problem = check(obs_buf)
        if problem is not None:
            status, reason, last = problem[0], f"t = {t:.3f} s: {problem[1]}", i
            In[i] = inner_buf
            break
        if i == n - 1:
            In[i] = inner_buf
            break
        if i % pos_every == 0:
            t0 = time.perf_counter()
            try:
                F = controller(t, obs_buf)
            except ControllerStop as stop:
                status, reason, last = stop.status, f"t = {t:.3f} s: {stop.reason}", i
                In[i] = inner_buf
                break
            ctl_time[i] = time.perf_counter() - t0
            F_buf[:] = F
            Fc[i] = F_buf
            S_ctl[i] = controller.signals()
            written[i] = True
            if not math.isfinite(F_buf.sum()):
                status, reason, last = ExitStatus.NON_FINITE, f"t = {t:.3f} s: controller {controller.name} returned a non-finite force command {F_buf.tolist()}", i
                In[i] = inner_buf
                break
        if i % att_every == 0:
            inner()
        In[i] = inner_buf
        step(Y[i], u_buf, d_quad[i], d_payload[i], out=Y[i + 1])
        if not math.isfinite(Y[i + 1].sum()):
            status, reason, last = ExitStatus.NON_FINITE, f"t = {t + dt:.3f} s: the plant state is not finite", i
            break

    k = last + 1
    Fc, S_ctl = _hold(Fc[:k], written[:k]), _hold(S_ctl[:k], written[:k])
    S_in = In[:k, N_ROTORS:]
    signals = {name: S_ctl[:, j].copy() for j, name in enumerate(controller.signal_names)}
    for name in INNER_OUT.fields:
        signals[name] = S_in[:, INNER_OUT[name]].copy()
    signals["controller_time_s"] = ctl_time[:k].copy()
    return Trajectory(
        t=np.arange(k) * dt, state=Y[:k].copy(), obs=O[:k].copy(), force_command=Fc, rotor_command=In[:k, :N_ROTORS].copy(),
        cable_tension=P[:k, 0].copy(), payload_position=P[:k, 1:4].copy(), payload_velocity=P[:k, 4:7].copy(),
        signals=signals, status=status, reason=reason, set_point=np.asarray(set_point, dtype=float).copy(),
        layout=lay, meta=dict(meta or {}),
    )


def _hold(a: np.ndarray, written: np.ndarray) -> np.ndarray:
    """Zero-order hold: each row not ``written`` takes the last written row before it (zeros before the first)."""
    if a.size == 0:
        return a.copy()
    idx = np.where(written, np.arange(a.shape[0]), -1)
    np.maximum.accumulate(idx, out=idx)
    out = np.zeros_like(a)
    ok = idx >= 0
    out[ok] = a[idx[ok]]
    return out


class _Checker:
    """The stopping conditions, evaluated on an observation with plain floats (it runs every step)."""

    def __init__(self, set_point: np.ndarray, limits: Limits, min_len: float):
        self.sp = set_point.tolist()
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

    def __call__(self, obs: np.ndarray) -> tuple[ExitStatus, str] | None:
        o = obs.tolist()
        if not math.isfinite(math.fsum(o)):
            return ExitStatus.NON_FINITE, "the observation is not finite"
        lim = self.limits
        ex, ey, ez = (o[j] - s for j, s in zip(self.i_pos, self.sp))
        if ex * ex + ey * ey + ez * ez > self.max_err2:
            return ExitStatus.DIVERGED, f"quad {math.sqrt(ex * ex + ey * ey + ez * ez):.1f} m from the set point (limit {lim.max_position_error_m:g} m)"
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
