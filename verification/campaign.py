"""Sampling campaigns: evaluate samples serially or on Dask, identically.

A campaign is a :class:`CampaignSpec` (a picklable description) and a list of sample indices.
:func:`evaluate_index` rebuilds everything it needs from the spec in the process it runs in
(cached per process), so a Dask worker, a retried task and a serial loop compute the same numbers
for the same ``(seed, index)``. Results are per-sample summaries (small); the worst samples are
replayed afterwards for their full trajectories.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from toolkit import interrupt
from toolkit.compiled import get_loop, horizon_of, record_rows, reference_table, run_sample, run_sample_rows, valid_periods
from toolkit.compiled.replay import _record, _Sample
from toolkit.errors import QuadloadError, warn_once
from toolkit.laws import make_controller, spec_of
from toolkit.laws.base import CasadiLawController
from toolkit.model.design import DesignModel
from toolkit.model.kinematics import design_from_obs
from toolkit.model.layouts import DESIGN, OBS
from toolkit.plant.inner_loop import INNER_OUT
from toolkit.plant.system import build_system
from toolkit.progress import new_bar
from toolkit.simulation.disturbances import pushed
from toolkit.simulation.loop import RunTimeout
from toolkit.simulation.mission import mission_metrics
from toolkit.simulation.run import run_scenario, system_for, wind_table
from toolkit.simulation.scenario import initial_state, load_scenario
from toolkit.validate import Number
from verification import constraints, sampling
from verification.design_integrator import CompiledDesignRollout, compiles_quickly
from verification.faults import planted
from verification.lyapunov import has_lyapunov
from verification.rollout import (
    DesignRollout,
    MultibodyVdot,
    RolloutData,
    SampledDesignRollout,
    applied_step_gap,
    fallback_count,
    multibody_margins,
    step_gap,
    trapezoid_error,
    vdot_monitor,
)
from verification.summary import sample_performance, summarise


@dataclass(frozen=True)
class CampaignSpec:
    """Everything a worker needs to evaluate a sample (picklable, hashable)."""

    case: str
    controller: str
    plant: str  # "design" | "multibody"
    seed: int
    samples: int
    overrides: tuple[str, ...] = ()
    timeout_s: float = 120.0
    law_copy: str | None = None  # name of a planted fault (tests): see verification.faults
    gains: tuple[str, ...] = ()  # gains overlay files, applied before the overrides
    engine: str = "compiled"  # multibody plant: "compiled" (toolkit.compiled) or "reference" (the pin.aba loop)
    # compiled engine: stop computing a run at the chunk where it stopped (same record); False
    # computes every run's whole horizon, the path before this existed (the benchmark's baseline)
    early_stop: bool = True
    # compiled engine, early stop on: "summary" reads each sample's summary from the loop's
    # arrays (each row scanned once for the stop, no Trajectory built: _compiled_summary);
    # "record" records the sample's Trajectory and post-processes it, the path before the summary
    # path (the benchmark's baseline; the same summary to 1e-9). Replays record either way.
    path: str = "summary"

    def validate(self) -> None:
        """One line naming the field and its range, before anything runs."""
        if self.plant not in sampling.PLANTS:
            raise QuadloadError(f"plant '{self.plant}' is unknown; valid: {', '.join(sampling.PLANTS)}")
        if self.engine not in ENGINES:
            raise QuadloadError(f"engine '{self.engine}' is unknown; valid: {', '.join(ENGINES)}")
        if self.path not in PATHS:
            raise QuadloadError(f"path '{self.path}' is unknown; valid: {', '.join(PATHS)}")
        spec_of(self.controller)  # an unknown law (or wrapper): one line listing the valid ones
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise QuadloadError(f"seed = {self.seed!r} must be an integer")
        SEED.check(int(self.seed), "seed", "")
        if isinstance(self.samples, bool) or not isinstance(self.samples, (int, np.integer)):
            raise QuadloadError(f"samples = {self.samples!r} is out of range: must be an integer > 0")
        SAMPLES.check(int(self.samples), "samples", "")
        if not (isinstance(self.timeout_s, (int, float)) and math.isfinite(self.timeout_s) and self.timeout_s > 0):
            raise QuadloadError(f"timeout = {self.timeout_s!r} s is out of range: must be > 0 and finite")


ENGINES = ("compiled", "reference")
PATHS = ("summary", "record")
SEED = Number(0, 2**63 - 1, integer=True)
# a campaign's samples are Sobol points: scipy's generator stops at 2^30, and 10^7 rollouts is
# already days on one machine
SAMPLES = Number(1, 10_000_000, integer=True, why="split the campaign")


@dataclass
class _Context:
    scenario: object  # the campaign's scenario (the nominal plant the controller knows)
    run: object  # the same with the campaign's rollout horizon (what every sample runs for)
    box: sampling.SamplingBox
    system: object
    controller: object
    design_rollout: DesignRollout | SampledDesignRollout | None = None
    vdot_cache: dict = field(default_factory=dict)
    loop: object = None  # the compiled multibody loop (built at the first multibody sample)
    callers: object = None  # its callers (one thread per process evaluates samples)
    reference_rows: np.ndarray | None = None  # the run's reference at each control period (read-only; the loop's horizon)


@lru_cache(maxsize=8)
def context(spec: CampaignSpec) -> _Context:
    """Scenario, sampling box, nominal system and controller of a spec (built once per process)."""
    scenario = load_scenario(spec.case, list(spec.overrides), gains=spec.gains)
    box = sampling.SamplingBox.from_scenario(scenario)
    system = build_system(scenario.plant, 1.0 / scenario.rates.plant_hz)  # the nominal plant's
    controller = make_controller(spec.controller, scenario)
    if spec.law_copy is not None:
        controller = planted(spec.law_copy, controller)
    run = dataclasses.replace(scenario, duration_s=box.duration_s)
    ctx = _Context(scenario=scenario, run=run, box=box, system=system, controller=controller)
    if spec.plant == "design" and scenario.reference.moving:
        raise QuadloadError(f"scenario {scenario.name} has a moving reference: design-plant campaigns cover set points "
                            "(the autonomous closed loop); use --plant multibody")
    if spec.plant == "design":
        args = (box.duration_s, scenario.task.k_c, system.params.thrust_max, scenario.task.set_point)
        if isinstance(controller, CasadiLawController):  # the proof's setting: the law at every instant
            # compiled: the adaptive DOP853 in C (verification.design_integrator); reference: CVODES
            engine = CompiledDesignRollout if spec.engine == "compiled" and compiles_quickly(controller, system.design) else DesignRollout
            ctx.design_rollout = engine(controller, system.design, box.design_dt_s, *args)
        else:  # a controller that is not one Function runs at its own rate, its force held
            ctx.design_rollout = SampledDesignRollout(controller, system.design, 1.0 / scenario.rates.position_hz, *args)
    return ctx


def evaluate_index(spec: CampaignSpec, index: int) -> dict:
    """Evaluate sample ``index`` of ``spec``: a JSON-ready summary (no large arrays)."""
    ctx = context(spec)
    return evaluate_sample(spec, ctx, sampling.sample_at(ctx.scenario, ctx.box, spec.plant, spec.seed, index))


def evaluate_sample(spec: CampaignSpec, ctx: _Context, sample: sampling.Sample) -> dict:
    """The summary of one sample's rollout (status 'timeout' past the spec's wall-time limit; the
    limit is the rollout's: building and compiling the loop, once per process, is not counted)."""
    if spec.plant == "multibody" and spec.engine == "compiled" and isinstance(ctx.controller, CasadiLawController):
        _ensure_loop(ctx)
    t0 = time.perf_counter()
    summary_path = (spec.plant == "multibody" and spec.engine == "compiled" and spec.early_stop and spec.path == "summary"
                    and isinstance(ctx.controller, CasadiLawController))
    try:
        data = (_compiled_summary(ctx, sample, t0 + spec.timeout_s) if summary_path
                else rollout_sample(spec, ctx, sample, deadline=t0 + spec.timeout_s))
    except RunTimeout as exc:
        return {"index": sample.index, "seed": spec.seed, "status": "timeout", "reason": f"timed out after {spec.timeout_s:g} s ({exc})",
                "wall_s": time.perf_counter() - t0, "sample": sample.as_dict()}
    out = summarise(data, ctx.box.vdot_tol, _disturbance_mask(data.t, sample))
    out.update(index=sample.index, seed=spec.seed, wall_s=time.perf_counter() - t0, sample=sample.as_dict())
    return out


def rollout_sample(spec: CampaignSpec, ctx: _Context, sample: sampling.Sample, deadline: float | None = None):
    """The verification rollout of one sample (design or multibody)."""
    if spec.plant == "design":
        x0 = np.zeros(DESIGN.size)
        x0[DESIGN.R_b], x0[DESIGN.R_b_dot] = sample.quad_position, sample.quad_velocity
        x0[DESIGN.alpha], x0[DESIGN.beta] = sample.swing
        x0[DESIGN.alpha_dot], x0[DESIGN.beta_dot] = sample.swing_rate
        params = ctx.scenario.plant.with_overrides(sample.plant)
        # the true plant's (M, m, L, g): the rigid cable at the sample's length
        # a controller that is not one CasADi law keeps its own state (reset by the rollout)
        z0 = getattr(ctx.controller, "z0", np.zeros(0))
        return ctx.design_rollout(x0, z0, DesignModel.params_vector(params, params.cable_rest_length), deadline)
    if spec.engine == "compiled" and isinstance(ctx.controller, CasadiLawController):
        return _compiled_multibody(ctx, sample, deadline, spec.early_stop)
    sc = sampling.sample_scenario(ctx.scenario, sample, ctx.box.duration_s)
    true_system = system_for(sc)
    # the controller knows only the nominal plant: it is built from the nominal scenario
    traj = run_scenario(sc, ctx.controller, true_system, deadline=deadline)
    margins = multibody_margins(traj, sc.task.k_c, sc.plant.thrust_max, ctx.controller, sc.reference)
    V = vdot = gap = None
    if has_lyapunov(ctx.controller):
        key = sc.plant
        if key not in ctx.vdot_cache:
            if len(ctx.vdot_cache) > 4:
                ctx.vdot_cache.clear()
            ctx.vdot_cache[key] = MultibodyVdot(ctx.controller, true_system, sc.plant)
        dt, _, every = sc.rates.steps()
        V, vdot = ctx.vdot_cache[key](traj, sc.disturbances, every, sc.reference, wind_table(sc, traj.t.size, dt))
        gap = step_gap(traj.t, V, vdot)
    return RolloutData(t=traj.t, V=V, vdot=vdot, vdot_gap=gap, vdot_gap_error=None if vdot is None else trapezoid_error(vdot),
                       margins=margins, margin_names=constraints.multibody_names(constraints.z_bounds(ctx.controller)),
                       states=design_from_obs(traj.obs), z=_logged_z(traj, ctx.controller),
                       status=traj.status.value, reason=traj.reason, trajectory=traj,
                       performance=trajectory_performance(traj, sc, ctx.controller))


def trajectory_performance(traj, scenario, controller) -> dict:
    """:func:`verification.summary.sample_performance` of a multibody trajectory (with a moving
    reference, the mission's completion and path error too)."""
    P = scenario.plant
    perf = sample_performance(traj.t, traj.quad_position, traj.alpha, traj.beta, traj.force_command, traj.set_point,
                              traj.quad_position[0], P.total_mass * P.gravity, traj.signals.get("saturated_rotors"),
                              fallback_count(controller))
    return perf | mission_performance(traj, scenario)


def mission_performance(traj, scenario) -> dict:
    """``mission_completed`` (1/0) and ``path_error_rms_m`` of a run along a moving reference
    (:func:`toolkit.simulation.mission.mission_metrics`); nothing for a set point."""
    if not scenario.reference.moving:
        return {}
    m = mission_metrics(traj, scenario.reference)
    return {"mission_completed": float(m["completed"]), "path_error_rms_m": m["path_error_m"]["rms"]}


def _logged_z(traj, controller) -> np.ndarray:
    """(n, k) the controller's logged internal states along a trajectory."""
    cols = [traj.signals[n] for n in controller.signal_names if n in getattr(controller, "z_names", ())]
    return np.column_stack(cols) if cols else np.zeros((traj.t.size, 0))


def _ensure_loop(ctx: _Context) -> None:
    """The context's compiled multibody loop and its callers, built (and compiled, or loaded from
    the cache) at the first call in a process."""
    if ctx.loop is None:
        ctl = ctx.controller
        ctx.vdot_cache["monitors"] = (vdot_monitor(ctl, ctx.system),) if has_lyapunov(ctl) else ()
        ctx.loop = get_loop(ctx.system, ctl, ctx.scenario.rates, ctx.vdot_cache["monitors"], drag=ctx.scenario.wind.drag)
        ctx.callers = ctx.loop.callers()


def _compiled_multibody(ctx: _Context, sample: sampling.Sample, deadline: float | None, early_stop: bool = True):
    """The multibody rollout on the compiled loop (the pin.aba loop's record to 1e-8): the
    controller built for the nominal plant, the sample's plant as runtime inputs, V and V_dot
    (for a law that declares V) evaluated inside the compiled Function at every control step.
    Nothing is rebuilt per sample: the loop and its callers are the context's."""
    ctl = ctx.controller
    truth = ctx.scenario.plant.with_overrides(sample.plant) if sample.plant else ctx.scenario.plant
    _ensure_loop(ctx)
    lay = ctx.loop.layout
    run = dataclasses.replace(ctx.run, disturbances=sampling.sample_disturbances(sample), wind=sampling.sample_wind(ctx.run.wind, sample))
    y0 = initial_state(sampling.sample_initial(ctx.scenario.initial, sample), truth, lay)
    ro = run_sample(ctx.loop, run, ctl, truth, y0, ctx.callers, deadline, early_stop=early_stop)
    traj = ro.trajectory
    margins = multibody_margins(traj, run.task.k_c, truth.thrust_max, ctl, run.reference)
    states = design_from_obs(traj.obs)
    perf = sample_performance(traj.t, traj.quad_position, traj.alpha, traj.beta, traj.force_command, traj.set_point,
                              traj.quad_position[0], truth.total_mass * truth.gravity, traj.signals.get("saturated_rotors"))
    perf |= mission_performance(traj, run)
    names = constraints.multibody_names(constraints.z_bounds(ctl))
    if not ctx.vdot_cache["monitors"]:
        return RolloutData(t=traj.t, V=None, vdot=None, vdot_gap=None, margins=margins, margin_names=names, states=states,
                           z=_logged_z(traj, ctl), status=traj.status.value, reason=traj.reason, trajectory=traj,
                           performance=perf)
    V, vdot, vdot_plant = (ro.monitors[f"lyapunov[{j}]"] for j in range(3))
    nz = ctl.z0.size
    grad_z = np.column_stack([ro.monitors[f"lyapunov[{3 + j}]"] for j in range(nz)]) if nz else np.zeros((V.size, 0))
    t = ro.monitor_t
    _, _, every = run.rates.steps()
    at_ctl = np.minimum(np.arange(t.size) * every, traj.t.size - 1)  # V's grid: the control steps
    z = np.column_stack([ro.monitors[f"lyapunov[{3 + nz + j}]"] for j in range(nz)]) if nz else np.zeros((V.size, 0))
    dz = np.vstack([np.diff(z, axis=0), np.zeros((1, nz))])  # the increment applied over each control period
    gap = applied_step_gap(t, V, vdot_plant, grad_z, dz)
    return RolloutData(t=t, V=V, vdot=vdot, vdot_gap=gap, vdot_gap_error=trapezoid_error(vdot),
                       margins=margins, margin_names=names,
                       states=states[at_ctl], z=_logged_z(traj, ctl)[at_ctl], status=traj.status.value, reason=traj.reason,
                       trajectory=traj, margin_t=traj.t, margin_states=states, performance=perf)


class _DesignRows:
    """The design states of a record's observation rows (:func:`design_from_obs`), computed for
    the rows asked for (a summary reads a few dozen of 20,000): ``rows[k]``, ``rows[index_array]``, ``len``."""

    def __init__(self, obs: np.ndarray):
        self.obs = obs

    def __len__(self) -> int:
        return len(self.obs)

    def __getitem__(self, k):
        return design_from_obs(self.obs[k])


def _compiled_summary(ctx: _Context, sample: sampling.Sample, deadline: float | None) -> RolloutData:
    """What :func:`_compiled_multibody` gives :func:`verification.summary.summarise`, read from
    the compiled loop's arrays (:func:`toolkit.compiled.run_sample_rows`: the run stopped at the
    chunk where it stopped, each row scanned about once for the stop) instead of a recorded
    Trajectory: the same rows (:func:`toolkit.compiled.record_rows`), margins, states, V, V_dot
    and performance, so the same summary. A moving reference records the Trajectory (the
    mission metrics read it)."""
    ctl = ctx.controller
    truth = ctx.scenario.plant.with_overrides(sample.plant) if sample.plant else ctx.scenario.plant
    _ensure_loop(ctx)
    loop = ctx.loop
    lay = loop.layout
    run = dataclasses.replace(ctx.run, disturbances=sampling.sample_disturbances(sample), wind=sampling.sample_wind(ctx.run.wind, sample))
    if ctx.reference_rows is None:
        _, N = horizon_of(run, loop.P, loop.dt)
        ctx.reference_rows = reference_table(run, N, loop.P, loop.dt)
        ctx.reference_rows.setflags(write=False)
    y0 = initial_state(sampling.sample_initial(ctx.scenario.initial, sample), truth, lay)
    out, stop = run_sample_rows(loop, run, ctl, truth, y0, ctx.callers, deadline, ctx.reference_rows)
    rows = record_rows(out, stop, loop.P, ctl)
    O, S = rows["O"], rows["S"]
    dt = loop.dt
    t_rows = np.arange(O.shape[0]) * dt
    signals = dict(zip(ctl.signal_names, rows["Z"].T))
    corridor = run.reference.corridor.bounds(t_rows) if run.reference.moving else None
    margins = constraints.multibody_row_margins(O[:, OBS.R_b], O[:, OBS.alpha], O[:, OBS.beta], signals, rows["K"][:, 0],
                                                S[:, INNER_OUT.rotor_demand], run.task.k_c, truth.thrust_max,
                                                constraints.z_bounds(ctl), corridor)
    states = _DesignRows(O)
    R_b = O[:, OBS.R_b]
    perf = sample_performance(t_rows, R_b, O[:, OBS.alpha], O[:, OBS.beta], rows["F"], np.asarray(run.task.set_point, dtype=float),
                              R_b[0], truth.total_mass * truth.gravity, S[:, INNER_OUT.saturated_rotors])
    if run.reference.moving:
        perf |= mission_performance(_record(loop, out, _Sample(y0=y0, params=truth, controller=ctl, c=None), run, stop,
                                            loop.engine, 0.0).trajectory, run)
    names = constraints.multibody_names(constraints.z_bounds(ctl))
    z_logged = np.column_stack([signals[n] for n in ctl.signal_names if n in ctl.z_names]) if any(
        n in ctl.z_names for n in ctl.signal_names) else np.zeros((O.shape[0], 0))
    status, reason = stop.status.value, stop.reason
    if not ctx.vdot_cache["monitors"]:
        return RolloutData(t=t_rows, V=None, vdot=None, vdot_gap=None, margins=margins, margin_names=names, states=states,
                           z=z_logged, status=status, reason=reason, performance=perf)
    nv = valid_periods(stop, loop.P)
    M = out["M"][:nv]
    col = {label: j for j, label in enumerate(loop.monitor_labels)}
    V, vdot, vdot_plant = (M[:, col[f"lyapunov[{j}]"]] for j in range(3))
    nz = ctl.z0.size
    grad_z = M[:, [col[f"lyapunov[{3 + j}]"] for j in range(nz)]]
    z = M[:, [col[f"lyapunov[{3 + nz + j}]"] for j in range(nz)]]
    t = np.arange(nv) * loop.P * dt
    at_ctl = np.minimum(np.arange(nv) * loop.P, O.shape[0] - 1)  # V's grid: the control steps
    dz = np.vstack([np.diff(z, axis=0), np.zeros((1, nz))])  # the increment applied over each control period
    gap = applied_step_gap(t, V, vdot_plant, grad_z, dz)
    return RolloutData(t=t, V=V, vdot=vdot, vdot_gap=gap, vdot_gap_error=trapezoid_error(vdot),
                       margins=margins, margin_names=names, states=design_from_obs(O[at_ctl]), z=z_logged[at_ctl], status=status,
                       reason=reason, margin_t=t_rows, margin_states=states, performance=perf)


def _disturbance_mask(t: np.ndarray, sample: sampling.Sample) -> np.ndarray:
    """True while a push acts (the proof does not cover pushes; once it ends the loop is
    autonomous again and V_dot <= 0 is the claim again)."""
    return pushed(() if sample.disturbance is None else (sample.disturbance,), t)


# --- execution ------------------------------------------------------------------------------

Sink = Callable[[dict], None]


def run_serial(spec: CampaignSpec, indices: Sequence[int] | None = None, progress: Callable[[int, int], None] | None = None,
               sink: Sink | None = None) -> list[dict]:
    """Evaluate the samples in this process, in index order; each result also goes to ``sink``
    as it arrives (a checkpoint, a columnar stream)."""
    spec.validate()
    indices = list(range(spec.samples)) if indices is None else list(indices)
    out = []
    for k, i in enumerate(indices):
        r = evaluate_index(spec, i)
        out.append(r)
        if sink:
            sink(r)
        if progress:
            progress(k + 1, len(indices))
    return out


def connect(scheduler: str | None, n_workers: int = 2):
    """A Dask client: a new LocalCluster (``None`` / ``"local"``) or an existing scheduler address.
    An unreachable address fails within 10 s, naming the address. The local workers start with
    SIGINT ignored: Ctrl-C stops the campaign here, and this process shuts them down (no worker
    prints a traceback)."""
    import dask  # start-up: as the line below (Dask is about 1 s to import)
    from dask.distributed import Client, LocalCluster  # start-up: about 1 s to import, and serial campaigns never need it

    check_scheduler(scheduler)
    if scheduler in (None, "local"):
        # Dask's nanny starts its workers with MALLOC_TRIM_THRESHOLD_=65536 (pre-spawn-environ); any such
        # setting freezes glibc's mmap threshold at 128 KiB, so every array of a sample's 20,000-row record is
        # mmapped and unmapped again: ~5,600 page faults a full 20 s sample and x1.5 its serial cost. The
        # local workers keep glibc's adaptive thresholds (python examples/worker_allocator.py measures both).
        with dask.config.set({TRIM_KEY: None}), interrupt.children_ignore_sigint():
            cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None,
                                   silence_logs=logging.CRITICAL)
        return Client(cluster)
    try:
        client = Client(scheduler, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise QuadloadError(f"cannot reach the Dask scheduler at {scheduler} within 10 s ({type(exc).__name__})") from None
    except (TypeError, ValueError) as exc:  # a tls:// address without Dask's TLS settings lands here
        raise QuadloadError(f"cannot connect to the Dask scheduler at {scheduler}: {str(exc).splitlines()[0]} "
                            "(a tls:// scheduler needs distributed.comm.tls.* in the Dask configuration)") from None
    warn_trimmed_workers(client)
    return client


TRIM_KEY = "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_"


def warn_trimmed_workers(client) -> None:
    """One warning line when an external cluster's workers run with MALLOC_TRIM_THRESHOLD_ set (Dask's
    default): multibody samples then cost about x1.5 (see :func:`connect`); the fix is the workers'."""
    trimmed = [w for w, v in client.run(os.environ.get, "MALLOC_TRIM_THRESHOLD_").items() if v is not None]
    if trimmed:
        warn_once(f"{len(trimmed)} of the scheduler's workers run with MALLOC_TRIM_THRESHOLD_ set (Dask's default), which "
                  "makes multibody samples about 1.5x slower; start them with the Dask setting "
                  f"{TRIM_KEY}: null")


def probe_scheduler(scheduler: str | None) -> None:
    """An external scheduler answers (connect and close) before any work starts; the local ones are not probed."""
    check_scheduler(scheduler)
    if scheduler not in (None, "local", "serial"):
        close(connect(scheduler), scheduler)


SCHEDULER_SCHEMES = ("tcp", "tls", "inproc")


def check_scheduler(scheduler: str | None) -> None:
    """'serial', 'local', or SCHEME://HOST:PORT (a port that is a number in 1..65535)."""
    if scheduler in (None, "local", "serial"):
        return
    m = re.fullmatch(r"(\w+)://(\[[^\]]+\]|[^:/\s]+):(\d+)", scheduler or "")
    if m is None or m.group(1) not in SCHEDULER_SCHEMES or not 1 <= int(m.group(3)) <= 65535:
        raise QuadloadError(f"--scheduler '{scheduler}' must be 'serial', 'local' or an address "
                            f"{'|'.join(SCHEDULER_SCHEMES)}://HOST:PORT with a port in 1..65535")


def close(client, scheduler: str | None) -> None:
    """Close a client from :func:`connect` (and its LocalCluster), quietly."""
    cluster = client.cluster
    logging.getLogger("distributed").setLevel(logging.CRITICAL)
    client.close()
    if cluster is not None and scheduler in (None, "local"):
        cluster.close()


def evaluate_indices(spec: CampaignSpec, indices: Sequence[int]) -> list[dict]:
    """Several samples in one task (amortises the scheduler's per-task cost on short rollouts)."""
    return [evaluate_index(spec, i) for i in indices]


def guided_batches(indices: Sequence[int], workers: int, largest: int = 64) -> list[list[int]]:
    """``indices`` in order, in batches each about a quarter of one worker's share of what is left
    (at most ``largest``, at least 1): guided self-scheduling. Batches of one fixed size left the
    workers' last tasks ending up to a whole batch apart; here the last ones are single samples
    (256 samples on 2 workers: 38 batches, 32 samples first, the last 15 of one)."""
    out, k, n = [], 0, len(indices)
    while k < n:
        size = max(1, min(largest, (n - k) // (4 * max(1, workers))))
        out.append(list(indices[k:k + size]))
        k += size
    return out


def run_dask(spec: CampaignSpec, client, indices: Sequence[int] | None = None, retries: int = 2,
             progress: Callable[[int, int], None] | None = None, batch: int | None = None, sink: Sink | None = None,
             keep: bool = True) -> list[dict]:
    """Evaluate on a Dask cluster; a task whose worker dies is retried (Dask reschedules it), and
    the results equal :func:`run_serial`'s for the same spec (every sample replays from its index).
    Samples go out in batches of ``batch`` samples, or (default) in :func:`guided_batches`; each
    result goes to ``sink`` as it arrives. ``keep=False`` returns nothing (results only reach the sink:
    memory stays bounded for any campaign size)."""
    from dask.distributed import as_completed  # start-up: as in connect()

    spec.validate()
    indices = list(range(spec.samples)) if indices is None else list(indices)
    if batch is None:
        chunks = guided_batches(indices, max(1, len(client.scheduler_info().get("workers", {}))))
    else:
        chunks = [indices[k:k + batch] for k in range(0, len(indices), batch)]
    results: dict[int, dict] = {}
    done = 0
    # a bounded number of tasks in flight: the scheduler holds few futures, memory stays flat
    window = max(8, 4 * max(1, len(client.scheduler_info().get("workers", {}))))
    pending = iter(chunks)
    ac = as_completed(client.map(evaluate_indices, [spec] * min(window, len(chunks)),
                                 [next(pending) for _ in range(min(window, len(chunks)))], retries=retries, pure=False))
    for fut in ac:
        for res in fut.result():
            done += 1
            if keep:
                results[res["index"]] = res
            if sink:
                sink(res)
        fut.release()
        nxt = next(pending, None)
        if nxt is not None:
            ac.add(client.submit(evaluate_indices, spec, nxt, retries=retries, pure=False))
        if progress:
            progress(done, len(indices))
    return [results[i] for i in indices] if keep else []


def progress_bar(label: str, total: int):
    """Progress in rollouts on stderr (:func:`toolkit.progress.new_bar`: a bar on a terminal,
    lines in a log); ``update(done, total)`` style."""
    bar = new_bar(label, total, unit="rollout", leave=True)

    def show(done: int, total: int) -> None:
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    show.close = bar.close
    return show


def worker_pids(client) -> dict:
    return client.run(os.getpid)
