"""Single runs on the compiled loop (or, for a controller that cannot be compiled, the reference
loop), with monitors: :func:`rollout`."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence

import casadi as ca
import numpy as np

from toolkit.compiled.loop import CompiledLoop, _check_monitor, get_loop, monitor_labels
from toolkit.compiled.replay import Rollout, StopScan, _meta, _record, _Sample, _Stop, first_stop
from toolkit.errors import QuadloadError, warn_once
from toolkit.laws import make_controller
from toolkit.laws.base import CasadiLawController
from toolkit.model.params import PlantParams
from toolkit.plant.forces import RUNTIME_PLANT, runtime_plant_vector
from toolkit.plant.system import build_system
from toolkit.plant.twin import build_twin_plant
from toolkit.simulation.disturbances import schedule
from toolkit.simulation.loop import simulate
from toolkit.simulation.run import system_for, wind_table
from toolkit.simulation.scenario import Scenario
from toolkit.simulation.trajectory import Trajectory


def compilable(controller) -> str | None:
    """None if ``controller`` can run compiled, else the reason it cannot."""
    name = getattr(controller, "name", type(controller).__name__)
    if not isinstance(controller, CasadiLawController):
        return f"controller '{name}' is not a CasADi law (CasadiLawController); it runs on the reference path"
    return None


def law_controller(scenario: Scenario, name: str, params: PlantParams | None = None) -> CasadiLawController:
    """Controller ``name`` of ``scenario`` built for plant parameters ``params`` (default the
    scenario's), as :func:`toolkit.simulation.run.run_scenario` builds it for a scenario with those."""
    ctl = make_controller(name, scenario, params)
    reason = compilable(ctl)
    if reason is not None:
        raise QuadloadError(reason)
    return ctl


def horizon_of(scenario: Scenario, P: int, dt: float) -> tuple[int, int]:
    """(plant steps, control periods covering rows 0..steps)."""
    n_steps = int(round(scenario.duration_s / dt))
    if not (scenario.duration_s > 0 and n_steps >= 1):
        raise QuadloadError(f"duration_s = {scenario.duration_s} is out of range: must be >= one plant step ({dt} s)")
    return n_steps, n_steps // P + 1


def disturbance_table(scenario: Scenario, n_periods: int, P: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Per plant sub-step world-frame forces [N] (:func:`toolkit.simulation.disturbances.schedule`:
    rows steps, columns quad xyz then payload xyz; with the scenario's drag on, then the wind
    [m/s], :func:`toolkit.simulation.run.wind_table`) and per period a flag 'has a disturbance force'."""
    D = schedule(scenario.disturbances, P * n_periods, dt)
    flags = np.any(D.reshape(n_periods, P * 6) != 0.0, axis=1).astype(float)
    if scenario.wind.drag:
        D = np.hstack([D, wind_table(scenario, P * n_periods, dt)])
    return D, flags


def reference_table(scenario: Scenario, n_periods: int, P: int, dt: float) -> np.ndarray:
    """The scenario's reference (:data:`toolkit.model.reference.REFERENCE` rows) at the start of
    each control period, as the reference loop feeds it."""
    return scenario.reference.sample(np.arange(n_periods) * P * dt)


def _params_of(scenario: Scenario, value) -> PlantParams:
    if value is None:
        return scenario.plant
    if isinstance(value, PlantParams):
        return value
    if isinstance(value, Mapping):
        return scenario.plant.with_overrides(value)
    raise QuadloadError(f"plant parameters must be PlantParams or a mapping of dotted keys (e.g. {{'payload.mass': 0.1}}), not {type(value).__name__}")


def _y0_of(scenario: Scenario, params: PlantParams, layout, y0) -> np.ndarray:
    if y0 is None:
        return scenario.initial_state(layout, params)
    y = np.asarray(y0, dtype=float)
    if y.shape != (layout.state.size,) or not np.all(np.isfinite(y)):
        raise QuadloadError(f"y0 must be {layout.state.size} finite numbers (the plant state, toolkit.model.PlantLayout), got shape {y.shape}")
    return y


def _sample(loop: CompiledLoop, scenario: Scenario, name: str, params: PlantParams, y0,
            controller_params: str, nominal: CasadiLawController | None) -> _Sample:
    if controller_params == "matched" and not (nominal is not None and params == scenario.plant):
        ctl = law_controller(scenario, name, params)
    else:
        ctl = nominal  # built for the scenario's plant
    c = loop.constants(ctl.p, params, scenario.inner.vector(), scenario.task.yaw, ctl.dt, ctl.z_lower, ctl.z_upper)
    return _Sample(y0=_y0_of(scenario, params, loop.layout, y0), params=params, controller=ctl, c=c)


def _check_controller_params(value: str) -> None:
    if value not in ("matched", "nominal"):
        raise QuadloadError(f"controller_params = {value!r} must be 'matched' (the law built for each sample's plant, as run_scenario does) or 'nominal' (built for the scenario's plant)")


def rollout(scenario: Scenario, controller, *, y0=None, plant_params=None, monitors: Sequence[ca.Function] = (),
            compile: bool = True, controller_params: str = "matched") -> Rollout:
    """Run ``scenario`` with ``controller`` (a name, or a built controller) on the compiled loop.

    ``plant_params``: PlantParams or dotted overrides of the scenario's plant (default: the
    scenario's); ``y0``: plant state (default: the scenario's initial state for those
    parameters). ``controller_params='matched'`` builds the law for ``plant_params`` (what
    :func:`toolkit.run.run_scenario` does for a scenario with that plant); 'nominal' keeps the
    scenario's (a built controller is always used as it is). A controller that cannot be
    compiled says so (one line) and runs on the reference path. Same trajectory as the
    reference loop to rounding, same ExitStatus and reason.
    """

    _check_controller_params(controller_params)
    params = _params_of(scenario, plant_params)
    named = isinstance(controller, str)
    probe = make_controller(controller, scenario) if named else controller
    reason = compilable(probe)
    if reason is not None:
        warn_once(reason)
        return _reference_rollout(scenario, controller, params, y0, monitors, controller_params if named else "object")
    system = build_system(_fixed_part(params, scenario.plant), 1.0 / scenario.rates.plant_hz)
    loop = get_loop(system, probe, scenario.rates, monitors, compile, drag=scenario.wind.drag)
    mode = controller_params if named else "nominal"
    sample = _sample(loop, scenario, controller if named else None, params, y0, mode, probe)
    return _run_full(loop, scenario, sample)


def _fixed_part(params: PlantParams, like: PlantParams) -> PlantParams:
    """A PlantParams with ``params``' fixed (non-runtime) fields and ``like``'s runtime ones: the
    key of the loop that serves ``params`` (one loop for every runtime perturbation)."""
    return dataclasses.replace(params, **{f: getattr(like, f) for f in RUNTIME_PLANT.fields})


def run_sample(loop: CompiledLoop, scenario: Scenario, controller: CasadiLawController, params: PlantParams, y0: np.ndarray,
               callers=None, deadline: float | None = None, early_stop: bool = True) -> Rollout:
    """One run of ``controller`` (used as built) on ``loop`` for the plant ``params`` from ``y0``,
    with ``scenario``'s horizon, task, limits and disturbances: the campaign's fast path (no
    scenario is rebuilt; ``callers`` from ``loop.callers()`` may be reused by one thread)."""
    c = loop.constants(controller.p, params, scenario.inner.vector(), scenario.task.yaw, controller.dt,
                       controller.z_lower, controller.z_upper)
    return _run_full(loop, scenario, _Sample(y0=np.asarray(y0, float), params=params, controller=controller, c=c),
                     callers, deadline, early_stop)


def run_sample_rows(loop: CompiledLoop, scenario: Scenario, controller: CasadiLawController, params: PlantParams,
                    y0: np.ndarray, callers=None, deadline: float | None = None, R: np.ndarray | None = None) -> tuple[dict, _Stop]:
    """:func:`run_sample` without the record: the loop's output arrays (:meth:`CompiledLoop.evaluate`)
    and the run's first stop, the run stopped at the chunk where it stopped and each row scanned
    about once (:class:`toolkit.compiled.replay.StopScan`; the same stop as :func:`run_sample`'s).
    ``R``: :func:`reference_table` of ``scenario`` on the loop's horizon when the caller holds it
    (None: built here). The campaign's summary path reads its summaries from these arrays."""
    scan = StopScan(controller, scenario, params.cable_min_length, loop.P, loop.dt)
    # the stop rules' bounds go into the loop, whose quiet flag per period replaces the scan's pass over the rows
    c = loop.constants(controller.p, params, scenario.inner.vector(), scenario.task.yaw, controller.dt,
                       controller.z_lower, controller.z_upper, stop_bounds=scan.bounds)
    scan.in_loop = scan.bounds is not None and loop.engine == "compiled"  # (the VM does not compute it)
    n_steps, N = horizon_of(scenario, loop.P, loop.dt)
    D, flags = disturbance_table(scenario, N, loop.P, loop.dt)
    if R is None:
        R = reference_table(scenario, N, loop.P, loop.dt)
    out = loop.evaluate(np.asarray(y0, float), controller.z0, c, D, flags, N, callers, deadline, R,
                        lambda out, rows: scan.chunk(out, min(rows, n_steps + 1)))
    return out, scan.final(out, min(out["rows"], n_steps + 1))


def _run_full(loop: CompiledLoop, scenario: Scenario, sample: _Sample, callers=None, deadline: float | None = None,
              early_stop: bool = True) -> Rollout:
    """``early_stop``: stop computing at the chunk where the run stopped (the record is the same;
    False computes the whole horizon, the path before this existed, kept for the benchmark)."""
    n_steps, N = horizon_of(scenario, loop.P, loop.dt)
    D, flags = disturbance_table(scenario, N, loop.P, loop.dt)
    R = reference_table(scenario, N, loop.P, loop.dt)
    t0 = time.perf_counter()
    min_len, P = sample.params.cable_min_length, loop.P

    scanned = [0]  # rows already scanned (a multiple of P: control rows stay aligned)

    def stopped(out: dict, rows: int) -> bool:
        # every stop rule is pointwise in time, so each chunk's rows are scanned once (from the
        # previous chunk's last row): a stop strictly inside them is the run's first stop and
        # nothing after it is recorded; the final scan below gives the record's stop as always
        r0, r1 = max(scanned[0] - P, 0), min(rows, n_steps + 1)
        scanned[0] = rows
        k0, k1 = r0 // P, -(-r1 // P)
        stop = first_stop(out["O"][r0:r1], out["Y"][r0:r1], out["F"][k0:k1], out["dom"][k0:k1], sample.controller, scenario,
                          min_len, r1 - r0, P, loop.dt, row0=r0)
        return stop.kind != "finished" and stop.last < r1 - r0 - 1

    out = loop.evaluate(sample.y0, sample.controller.z0, sample.c, D, flags, N, callers, deadline, R,
                        stopped if early_stop else None)
    stop = first_stop(out["O"], out["Y"], out["F"], out["dom"], sample.controller, scenario,
                       min_len, min(out["rows"], n_steps + 1), loop.P, loop.dt)
    rec = _record(loop, out, sample, scenario, stop, loop.engine, 0.0)
    return dataclasses.replace(rec, wall_s=time.perf_counter() - t0)


def _reference_rollout(scenario: Scenario, controller: str, params: PlantParams, y0, monitors,
                       controller_params: str) -> Rollout:
    """The ``pin.aba`` loop (:func:`toolkit.simulate.simulate`) for a controller that cannot be
    compiled; monitors are evaluated afterwards at the control steps (z and p_ctl empty, so
    only monitors that take empty ones are allowed). ``controller_params`` 'object': the
    controller is a built one."""
    sc = scenario if params == scenario.plant else dataclasses.replace(scenario, plant=params)
    system = system_for(sc)
    for fn in monitors:
        _check_monitor(fn, (system.model.layout.state.size,) * 2 + (0, 0, RUNTIME_PLANT.size))
    if controller_params == "object":  # a built controller, used as it is
        ctl = controller
    elif controller_params == "matched":
        ctl = make_controller(controller, sc)
    else:
        ctl = make_controller(controller, scenario)
    y = _y0_of(scenario, params, system.model.layout, y0)
    t0 = time.perf_counter()
    traj = simulate(system, ctl, y, sc.duration_s, np.asarray(sc.task.set_point), sc.inner.vector(), yaw_d=sc.task.yaw,
                    rates=sc.rates, limits=sc.limits, disturbances=sc.disturbances,
                    meta=_meta(sc, ctl.name, params, "reference"), reference=sc.reference,
                    wind=wind_table(sc, int(round(sc.duration_s / (1.0 / sc.rates.plant_hz))) + 1, 1.0 / sc.rates.plant_hz))
    wall = time.perf_counter() - t0
    dt, _, P = sc.rates.steps()
    rows = np.arange(0, max(len(traj.t) - 1, 0), P)
    values = _monitors_after(system, monitors, traj, rows, sc, params, P, dt)
    labels = monitor_labels(monitors)
    return Rollout(trajectory=traj, monitor_t=rows * dt, monitors={l: values[:, j] for j, l in enumerate(labels)},
                   engine="reference", wall_s=wall)


def _monitors_after(system, monitors, traj: Trajectory, rows: np.ndarray, scenario: Scenario, params: PlantParams,
                    P: int, dt: float) -> np.ndarray:
    labels = monitor_labels(monitors)
    out = np.zeros((len(rows), len(labels)))
    if not monitors or not len(rows):
        return out
    twin = build_twin_plant(system.model, dt, runtime_params=True)
    D, _ = disturbance_table(scenario, int(rows[-1]) // P + 1, P, dt)
    pp = runtime_plant_vector(params)
    empty = np.zeros(0)
    for r_i, r in enumerate(rows):
        y = traj.state[r]
        if scenario.wind.drag:
            ydot = np.asarray(twin.ode_drag(y, traj.rotor_command[r], D[r, :3], D[r, 3:6], D[r, 6:9], pp)).ravel()
        else:
            ydot = np.asarray(twin.ode(y, traj.rotor_command[r], D[r, :3], D[r, 3:6], pp)).ravel()
        col = 0
        for fn in monitors:
            args = [y, ydot, empty, empty] + ([pp] if fn.n_in() == 5 else [])
            m = np.asarray(fn(*args)).ravel()
            out[r_i, col:col + m.size] = m
            col += m.size
    return out
