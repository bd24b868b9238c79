"""Where a multibody campaign sample's time goes (``quadload bench campaign-phases``).

One process, serial, the seeded Case 2 samples of ``--controller`` (default ``pid+cbf``, whose
samples run the whole 20 s horizon), each sample through both worker paths in turn (interleaved:
a shared machine's drift hits both alike): ``CampaignSpec(path="record")`` (record the
Trajectory, then post-process it: the path before the summary path) and ``path="summary"``
(summaries read from the loop's arrays). Each phase's exclusive time per sample [ms] (a timed
function called inside another counts for itself only), medians over the samples:

* ``compiled_loop``: the compiled chunk and period calls (C, the GIL released): what
  ``quadload bench compiled`` times;
* ``stop_scan``: finding the run's first stop (during the early stop, and at the end);
* ``record``: the Trajectory record (record path) or the record's rows (summary path);
* ``margins``, ``states`` (design states from the observations), ``performance``,
  ``vdot_post`` (V_dot's finite-difference check and its error), ``summarise`` (the summary:
  each constraint's worst, V_dot statistics, the states kept for the report's region);
* ``other``: the rest of ``evaluate_sample`` (sampling the plant, initial state, tables);
* ``sample_at``, ``pickle`` (the summary as it goes to the scheduler, and its size [kB]);
  ``client_aggregate`` and ``client_store`` (what the client does per arriving summary:
  :class:`verification.summary.Aggregator` and the parquet stream).

The timers wrap module functions for the measurement and restore them after.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import pickle
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from toolkit.compiled import native, replay
from toolkit.io import merge_json
from verification import campaign, constraints, sampling
from verification.store import ResultStore, schema
from verification.summary import Aggregator
from verification.verify import constraint_names

PHASES = ("compiled_loop", "stop_scan", "record", "margins", "states", "performance", "vdot_post", "summarise", "other")


class _Timers:
    """Exclusive wall time per label of the functions wrapped by :meth:`wrap` (while active)."""

    def __init__(self):
        self.total: dict[str, float] = defaultdict(float)
        self._stack: list[list] = []  # [label, start, time spent in timed callees]

    def wrap(self, label: str, fn):
        def timed(*args, **kwargs):
            self._stack.append([label, time.perf_counter(), 0.0])
            try:
                return fn(*args, **kwargs)
            finally:
                _, t0, inner = self._stack.pop()
                spent = time.perf_counter() - t0
                self.total[label] += spent - inner
                if self._stack:
                    self._stack[-1][2] += spent
        return timed


@contextlib.contextmanager
def _instrumented(timers: _Timers):
    """The campaign worker's functions wrapped with ``timers`` (module attributes, restored after)."""
    rollout_mod = importlib.import_module("toolkit.compiled.rollout")  # the package exports a function of that name
    targets = [
        (native._NativeCaller, "__call__", "compiled_loop"),
        (rollout_mod, "first_stop", "stop_scan"), (replay.StopScan, "chunk", "stop_scan"), (replay.StopScan, "final", "stop_scan"),
        (rollout_mod, "_record", "record"), (campaign, "record_rows", "record"), (campaign, "_record", "record"),
        (campaign, "multibody_margins", "margins"), (constraints, "multibody_row_margins", "margins"),
        (campaign, "design_from_obs", "states"),
        (campaign, "sample_performance", "performance"), (campaign, "mission_performance", "performance"),
        (campaign, "applied_step_gap", "vdot_post"), (campaign, "trapezoid_error", "vdot_post"),
        (campaign, "summarise", "summarise"),
    ]
    saved = [(obj, name, getattr(obj, name)) for obj, name, _ in targets]
    try:
        for obj, name, label in targets:
            setattr(obj, name, timers.wrap(label, getattr(obj, name)))
        yield
    finally:
        for obj, name, fn in saved:
            setattr(obj, name, fn)


def _median(values) -> float:
    return float(statistics.median(values)) if values else 0.0


def bench_phases(controller: str = "pid+cbf", samples: int = 64, seed: int = 0) -> dict:
    """Per-sample phase medians [ms] of both paths on the same samples (see the module docstring)."""
    specs = {path: campaign.CampaignSpec(case="case2", controller=controller, plant="multibody", seed=seed, samples=samples,
                                         path=path) for path in ("record", "summary")}
    per: dict[str, dict[str, list[float]]] = {path: defaultdict(list) for path in specs}
    statuses: dict[str, int] = defaultdict(int)
    simulated = []
    timers = _Timers()
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        stores, aggs = {}, {}
        for path, spec in specs.items():
            ctx = campaign.context(spec)
            campaign.evaluate_index(spec, 0)  # build or load the compiled loop
            aggs[path] = Aggregator(ctx.box.vdot_tol)
            stores[path] = ResultStore(Path(tmp) / path, schema(constraint_names(spec, ctx), sampling.dimensions(ctx.box, spec.plant),
                                                                sampling.RANGE_KEYS[:-1]))
        with _instrumented(timers):
            for index in range(samples):
                for path, spec in specs.items():
                    ctx = campaign.context(spec)
                    rows = per[path]
                    t0 = time.perf_counter()
                    sample = sampling.sample_at(ctx.scenario, ctx.box, spec.plant, spec.seed, index)
                    t1 = time.perf_counter()
                    before = dict(timers.total)
                    r = campaign.evaluate_sample(spec, ctx, sample)
                    t2 = time.perf_counter()
                    blob = pickle.dumps(r, protocol=pickle.HIGHEST_PROTOCOL)
                    t3 = time.perf_counter()
                    aggs[path].add(pickle.loads(blob))
                    t4 = time.perf_counter()
                    stores[path].add(r)
                    t5 = time.perf_counter()
                    spent = {label: timers.total[label] - before.get(label, 0.0) for label in PHASES[:-1]}
                    for label, v in spent.items():
                        rows[label].append(v)
                    rows["other"].append((t2 - t1) - sum(spent.values()))
                    rows["evaluate_sample"].append(t2 - t1)
                    rows["sample_at"].append(t1 - t0)
                    rows["pickle"].append(t3 - t2)
                    rows["client_aggregate"].append(t4 - t3)
                    rows["client_store"].append(t5 - t4)
                    rows["summary_kB"].append(len(blob) / 1e3)
                    if path == "summary":
                        statuses[r["status"]] += 1
                        rates = ctx.scenario.rates  # n_time counts V's grid (control steps) for a law with V, else plant steps
                        simulated.append(r["n_time"] / (rates.position_hz if r["has_lyapunov"] else rates.plant_hz))
        for store in stores.values():
            store.flush()
    res = {"phases_controller": controller, "phases_samples": samples, "phases_statuses": dict(statuses),
           "phases_median_simulated_s": _median(simulated), "phases_load_average_start": load_start,
           "phases_load_average_end": os.getloadavg()}
    for path, rows in per.items():
        res[f"phases_ms_{path}"] = {k: (_median(v) if k == "summary_kB" else 1e3 * _median(v)) for k, v in rows.items()}
        res[f"phases_mean_evaluate_sample_ms_{path}"] = 1e3 * statistics.mean(rows["evaluate_sample"])
    res["phases_evaluate_sample_ratio"] = res["phases_ms_record"]["evaluate_sample"] / res["phases_ms_summary"]["evaluate_sample"]
    return res


def table(res: dict) -> list[str]:
    """The breakdown as a Markdown table (ms per sample, medians)."""
    a, b = res["phases_ms_record"], res["phases_ms_summary"]
    lines = ["| phase (ms per sample, median) | record path | summary path |", "|---|---:|---:|"]
    for key in (*PHASES, "evaluate_sample", "sample_at", "pickle", "client_aggregate", "client_store"):
        lines.append(f"| {key} | {a[key]:.2f} | {b[key]:.2f} |")
    lines.append(f"| summary size [kB] | {a['summary_kB']:.1f} | {b['summary_kB']:.1f} |")
    return lines


def main(args) -> int:
    res = bench_phases(controller=args.controller, samples=args.samples)
    print(f"campaign phases: Case 2, {res['phases_controller']}, {res['phases_samples']} samples "
          f"(statuses {res['phases_statuses']}, median {res['phases_median_simulated_s']:g} s simulated), "
          f"load {res['phases_load_average_start'][0]:.1f} -> {res['phases_load_average_end'][0]:.1f}")
    for line in table(res):
        print(line)
    print(f"evaluate_sample: record / summary = x{res['phases_evaluate_sample_ratio']:.2f} (medians); "
          f"compiled loop alone {res['phases_ms_summary']['compiled_loop']:.1f} ms")
    if args.json_path:
        merge_json(Path(args.json_path), res)
    return 0

