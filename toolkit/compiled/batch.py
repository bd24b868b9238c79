"""Batches of rollouts: per-sample summaries small enough for every sample of a large campaign,
the worst few in full, on threads (the compiled code releases the GIL), processes or Dask."""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass

import casadi as ca
import numpy as np

from toolkit.compiled.loop import CompiledLoop, get_loop, monitor_labels
from toolkit.compiled.replay import valid_periods
from toolkit.compiled.rollout import (
    Rollout,
    _check_controller_params,
    _fixed_part,
    horizon_of,
    _params_of,
    _reference_rollout,
    _run_full,
    _sample,
    compilable,
    disturbance_table,
    first_stop,
    reference_table,
)
from toolkit.errors import QuadloadError
from toolkit.laws import make_controller
from toolkit.laws.base import CasadiLawController
from toolkit.laws.contract import ExitStatus
from toolkit.model.layouts import OBS
from toolkit.model.params import PlantParams
from toolkit.plant.system import build_system
from toolkit.simulation.scenario import Scenario


@dataclass(frozen=True)
class SampleSummaries:
    """Per-sample results of a batch (arrays indexed like ``index``), small enough to keep for
    every sample of a large campaign. Times [s], distances [m], angles [rad]; monitor columns
    follow ``monitor_labels``; the monitor statistics cover the control steps the run completed
    (NaN where there were none); ``monitor_first_negative_t`` is the first control step with a
    negative value (NaN: never), the first violation of a margin."""
    index: np.ndarray
    status: np.ndarray  # ExitStatus values (str)
    reason: tuple[str, ...]
    t_end: np.ndarray  # time of the last recorded row
    final_state: np.ndarray  # (n, ny) plant state at t_end
    final_position_error_m: np.ndarray  # |R_b - R_d| at t_end
    max_position_error_m: np.ndarray
    max_swing_rad: np.ndarray  # max over the run of max(|alpha|, |beta|)
    monitor_labels: tuple[str, ...]
    monitor_min: np.ndarray  # (n, n_mon)
    monitor_max: np.ndarray
    monitor_t_min: np.ndarray
    monitor_t_max: np.ndarray
    monitor_first_negative_t: np.ndarray
    engine: str

    def __len__(self) -> int:
        return len(self.index)

    @property
    def finished(self) -> np.ndarray:
        return self.status == ExitStatus.FINISHED.value

    def monitor(self, label: str) -> int:
        """Column of monitor ``label``."""
        if label not in self.monitor_labels:
            raise QuadloadError(f"unknown monitor '{label}'; valid: {', '.join(self.monitor_labels) or '(none)'}")
        return self.monitor_labels.index(label)

    @staticmethod
    def concat(parts: Sequence["SampleSummaries"]) -> "SampleSummaries":
        """Join summaries of several chunks (e.g. from Dask workers), in the given order."""
        if not parts:
            raise QuadloadError("no summaries to join")
        labels = parts[0].monitor_labels
        if any(p.monitor_labels != labels for p in parts):
            raise QuadloadError("summaries with different monitors cannot be joined")
        arrays = {f.name: np.concatenate([getattr(p, f.name) for p in parts])
                  for f in dataclasses.fields(SampleSummaries)
                  if f.name not in ("reason", "monitor_labels", "engine")}
        engines = sorted({p.engine for p in parts})
        return SampleSummaries(reason=tuple(r for p in parts for r in p.reason), monitor_labels=labels,
                               engine="+".join(engines), **arrays)

    def nbytes(self) -> int:
        return sum(getattr(self, f.name).nbytes for f in dataclasses.fields(self)
                   if isinstance(getattr(self, f.name), np.ndarray)) + sum(len(r) for r in self.reason)


class _SummaryRows:
    """Preallocated summary arrays filled one sample at a time."""
    def __init__(self, n: int, ny: int, labels: tuple[str, ...], engine: str):
        nm = len(labels)
        self.labels, self.engine, self.ny = labels, engine, ny
        self.index = np.zeros(n, dtype=np.int64)
        self.status = np.empty(n, dtype=object)
        self.reason = [""] * n
        self.t_end, self.final_err, self.max_err, self.max_swing = (np.full(n, np.nan) for _ in range(4))
        self.final_state = np.full((n, ny), np.nan)
        self.m_min, self.m_max, self.m_tmin, self.m_tmax, self.m_neg = (np.full((n, nm), np.nan) for _ in range(5))

    def put(self, i: int, index: int, stop_status: ExitStatus, reason: str, t_end: float, O: np.ndarray,
            y_end: np.ndarray, set_point: np.ndarray, M: np.ndarray, monitor_t: np.ndarray) -> None:
        self.index[i], self.status[i], self.reason[i], self.t_end[i] = index, stop_status.value, reason, t_end
        self.final_state[i] = y_end
        with np.errstate(invalid="ignore", over="ignore"):
            err = np.sqrt(np.einsum("ij,ij->i", O[:, OBS.R_b] - set_point, O[:, OBS.R_b] - set_point))
            self.final_err[i] = err[-1]
            self.max_err[i] = np.nanmax(err) if np.any(np.isfinite(err)) else np.nan
            swing = np.maximum(np.abs(O[:, OBS.alpha]), np.abs(O[:, OBS.beta]))
            self.max_swing[i] = np.nanmax(swing) if np.any(np.isfinite(swing)) else np.nan
        if len(M) and M.shape[1]:
            jmin, jmax = np.argmin(M, axis=0), np.argmax(M, axis=0)
            cols = np.arange(M.shape[1])
            self.m_min[i], self.m_max[i] = M[jmin, cols], M[jmax, cols]
            self.m_tmin[i], self.m_tmax[i] = monitor_t[jmin], monitor_t[jmax]
            neg = M < 0
            first = np.argmax(neg, axis=0)
            self.m_neg[i] = np.where(neg.any(axis=0), monitor_t[first], np.nan)

    def result(self) -> SampleSummaries:
        return SampleSummaries(
            index=self.index, status=self.status.astype(str), reason=tuple(self.reason), t_end=self.t_end,
            final_state=self.final_state, final_position_error_m=self.final_err, max_position_error_m=self.max_err,
            max_swing_rad=self.max_swing, monitor_labels=self.labels, monitor_min=self.m_min, monitor_max=self.m_max,
            monitor_t_min=self.m_tmin, monitor_t_max=self.m_tmax, monitor_first_negative_t=self.m_neg, engine=self.engine)


@dataclass(frozen=True)
class BatchRunner:
    """A batch of rollouts as a picklable callable, for process pools and Dask workers: the
    compiled loop is built (or loaded from the cache) lazily, once per process.

    ``runner(y0s, plant_params, index) -> SampleSummaries``: ``y0s`` (n, ny) plant states or
    None (each sample's scenario initial state), ``plant_params`` a sequence of PlantParams or
    dotted-override mappings or None (the scenario's), ``index`` the samples' ids (default
    0..n-1). ``threads``: samples run on that many threads (compiled engine: the compiled code
    runs with the GIL released, so threads use the cores; the VM runs serially).
    """

    scenario: Scenario
    controller: str
    monitors: tuple[ca.Function, ...] = ()
    controller_params: str = "matched"
    compile: bool = True
    threads: int = 1

    def __post_init__(self):
        _check_controller_params(self.controller_params)
        if not (isinstance(self.threads, int) and self.threads >= 1):
            raise QuadloadError(f"threads = {self.threads!r} is out of range: must be an integer >= 1")

    # -- what is shared by the samples -------------------------------------------------------
    def _probe(self) -> CasadiLawController | object:

        return make_controller(self.controller, self.scenario)

    def compilable(self) -> str | None:
        return compilable(self._probe())

    def loop_for(self, params: PlantParams) -> CompiledLoop:

        system = build_system(_fixed_part(params, self.scenario.plant), 1.0 / self.scenario.rates.plant_hz)
        return get_loop(system, self._probe(), self.scenario.rates, self.monitors, self.compile, drag=self.scenario.wind.drag)

    def _inputs(self, y0s, plant_params, index) -> tuple[list[PlantParams], list, np.ndarray]:
        n = None
        if y0s is not None:
            y0s = np.asarray(y0s, dtype=float)
            if y0s.ndim != 2:
                raise QuadloadError(f"y0s must be an (n, ny) array of plant states, got shape {y0s.shape}")
            n = len(y0s)
        if plant_params is not None:
            plant_params = list(plant_params)
            if n is not None and len(plant_params) != n:
                raise QuadloadError(f"y0s has {n} samples but plant_param_sets has {len(plant_params)}")
            n = len(plant_params)
        if n is None:
            raise QuadloadError("give y0s, plant_param_sets or both (the samples)")
        params = [_params_of(self.scenario, p) for p in (plant_params or [None] * n)]
        ys = list(y0s) if y0s is not None else [None] * n
        idx = np.arange(n) if index is None else np.asarray(index, dtype=np.int64)
        if idx.shape != (n,):
            raise QuadloadError(f"index must have one entry per sample ({n}), got shape {idx.shape}")
        return params, ys, idx

    # -- running -------------------------------------------------------------------------------
    def __call__(self, y0s=None, plant_params=None, index=None) -> SampleSummaries:
        params, ys, idx = self._inputs(y0s, plant_params, index)
        probe = self._probe()
        if compilable(probe) is not None:
            return self._reference(params, ys, idx)
        groups: dict[PlantParams, list[int]] = {}
        for i, p in enumerate(params):
            groups.setdefault(_fixed_part(p, self.scenario.plant), []).append(i)
        rows = None
        for fixed, members in groups.items():
            loop = self.loop_for(fixed)
            if rows is None:
                rows = _SummaryRows(len(params), loop.ny, loop.monitor_labels, loop.engine)
            self._compiled(loop, probe, members, params, ys, idx, rows)
        return rows.result()

    def _compiled(self, loop: CompiledLoop, probe, members, params, ys, idx, rows: _SummaryRows) -> None:
        sc = self.scenario
        n_steps, N = horizon_of(sc, loop.P, loop.dt)
        D, flags = disturbance_table(sc, N, loop.P, loop.dt)
        R = reference_table(sc, N, loop.P, loop.dt)
        sp = np.asarray(sc.task.set_point, dtype=float)
        local = threading.local()

        def one(i: int) -> None:
            if not hasattr(local, "callers"):
                local.callers = loop.callers()  # work arrays per thread
            s = _sample(loop, sc, self.controller, params[i], ys[i], self.controller_params, probe)
            out = loop.evaluate(s.y0, s.controller.z0, s.c, D, flags, N, local.callers, R=R)
            stop = first_stop(out["O"], out["Y"], out["F"], out["dom"], s.controller, sc,
                               s.params.cable_min_length, n_steps + 1, loop.P, loop.dt)
            k, nv = stop.last + 1, valid_periods(stop, loop.P)
            rows.put(i, int(idx[i]), stop.status, stop.reason, stop.last * loop.dt, out["O"][:k], out["Y"][stop.last],
                     sp, out["M"][:nv], np.arange(nv) * loop.P * loop.dt)

        if self.threads > 1 and loop.engine == "compiled" and len(members) > 1:

            with ThreadPoolExecutor(max_workers=self.threads) as pool:
                for _ in pool.map(one, members):
                    pass
        else:
            for i in members:
                one(i)

    def _reference(self, params, ys, idx) -> SampleSummaries:
        rows = None
        sp = np.asarray(self.scenario.task.set_point, dtype=float)
        for i, (p, y0) in enumerate(zip(params, ys)):
            r = _reference_rollout(self.scenario, self.controller, p, y0, self.monitors, self.controller_params)
            tr = r.trajectory
            if rows is None:
                rows = _SummaryRows(len(params), tr.state.shape[1], monitor_labels(self.monitors), "reference")
            M = np.column_stack([r.monitors[l] for l in rows.labels]) if rows.labels else np.zeros((len(r.monitor_t), 0))
            rows.put(i, int(idx[i]), tr.status, tr.reason, float(tr.t[-1]), tr.obs, tr.state[-1], sp, M, r.monitor_t)
        return rows.result()

    def rollout(self, y0=None, plant_params=None) -> Rollout:
        """One sample in full (trajectory and monitors), e.g. one of the worst of a campaign."""
        params = _params_of(self.scenario, plant_params)
        probe = self._probe()
        if compilable(probe) is not None:
            return _reference_rollout(self.scenario, self.controller, params, y0, self.monitors, self.controller_params)
        loop = self.loop_for(params)
        return _run_full(loop, self.scenario, _sample(loop, self.scenario, self.controller, params, y0, self.controller_params, probe))


@dataclass(frozen=True)
class BatchResult:
    """A batch: every sample's summary, the worst few samples in full, and the wall time."""
    summaries: SampleSummaries
    worst: tuple[Rollout, ...]
    worst_index: np.ndarray
    wall_s: float
    workers: int


def worst_order(summaries: SampleSummaries, worst_by: str | Callable[[SampleSummaries], np.ndarray] | None) -> np.ndarray:
    """Sample positions from worst to best. ``worst_by``: a monitor label (lowest minimum
    first: monitors as margins), a callable (score per sample, highest first) or None (runs that
    stopped early first, earliest first, then the largest final position error)."""
    if callable(worst_by):
        score = np.asarray(worst_by(summaries), dtype=float)
    elif isinstance(worst_by, str):
        score = -summaries.monitor_min[:, summaries.monitor(worst_by)]
    elif worst_by is None:
        early = ~summaries.finished
        score = np.where(early, 1e12 - summaries.t_end, summaries.final_position_error_m)
    else:
        raise QuadloadError(f"worst_by must be a monitor label, a callable or None, not {worst_by!r}")
    score = np.where(np.isnan(score), np.inf, score)  # a NaN margin is as bad as it gets
    return np.argsort(-score, kind="stable")


def rollout_batch(scenario: Scenario, controller: str, y0s=None, plant_param_sets=None, *,
                  monitors: Sequence[ca.Function] = (), controller_params: str = "matched", keep_worst: int = 5,
                  worst_by=None, workers: int = 1, parallel: str = "threads", compile: bool = True) -> BatchResult:
    """Many rollouts of ``controller`` on ``scenario``: per-sample summaries, the ``keep_worst``
    worst in full (run again, deterministic, after the batch: memory stays bounded).

    Samples: ``y0s`` (n, ny) initial plant states and/or ``plant_param_sets`` (n PlantParams or
    dotted-override mappings). Parallel: ``workers`` threads in this process (``parallel=
    'threads'``; the compiled code runs with the GIL released) or ``workers`` processes
    (``'processes'``; the reference path and the VM always use processes). For Dask, map a
    :class:`BatchRunner` over chunks instead.
    """
    if not (isinstance(workers, int) and workers >= 1):
        raise QuadloadError(f"workers = {workers!r} is out of range: must be an integer >= 1")
    if parallel not in ("threads", "processes"):
        raise QuadloadError(f"parallel = {parallel!r} must be 'threads' or 'processes'")
    if not (isinstance(keep_worst, int) and keep_worst >= 0):
        raise QuadloadError(f"keep_worst = {keep_worst!r} is out of range: must be an integer >= 0")
    t0 = time.perf_counter()
    threaded = parallel == "threads"
    runner = BatchRunner(scenario, controller, tuple(monitors), controller_params, compile,
                         threads=workers if threaded else 1)
    params, ys, idx = runner._inputs(y0s, plant_param_sets, None)
    if workers > 1 and (not threaded or not compile or runner.compilable() is not None):
        summaries = _in_processes(runner, params, ys, idx, workers)
    else:
        summaries = runner(None if y0s is None else np.asarray(y0s), params, idx)
    order = worst_order(summaries, worst_by)[:keep_worst]
    worst = tuple(runner.rollout(ys[i], params[i]) for i in order)
    return BatchResult(summaries=summaries, worst=worst, worst_index=summaries.index[order],
                       wall_s=time.perf_counter() - t0, workers=workers)


def _in_processes(runner: BatchRunner, params, ys, idx, workers: int) -> SampleSummaries:

    n = len(params)
    bounds = np.linspace(0, n, min(n, workers * 4) + 1).astype(int)
    chunks = [(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
    ys_arr = None if all(y is None for y in ys) else np.stack([_y_or_nan(y, runner) for y in ys])
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(runner, None if ys_arr is None else ys_arr[a:b], params[a:b], idx[a:b]) for a, b in chunks]
        parts = [f.result() for f in futures]
    return SampleSummaries.concat(parts)


def _y_or_nan(y, runner: BatchRunner) -> np.ndarray:
    if y is None:
        raise QuadloadError("give y0s for every sample or for none")
    return np.asarray(y, dtype=float)
