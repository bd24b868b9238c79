"""Campaign throughput (``quadload bench campaign``): multibody and design-plant verification
campaigns, each side by side with the paths it replaced, in one run.

Multibody: the same seeded Case 2 samples (``proposed``, 20 s rollouts, V, V_dot and every margin
monitored, summaries returned to the client) on a 2-worker ``LocalCluster``, interleaved repeats
(a shared machine's drift hits every path alike), medians:

* ``multibody_rollouts_per_minute``: samples per minute on the campaign's path (the compiled
  loop stops computing at the chunk where a run stopped; each summary read from the loop's
  arrays, ``CampaignSpec.path="summary"``);
* ``multibody_rollouts_per_minute_record_path``: the same on the path before the summary path
  (``path="record"``: a Trajectory recorded per sample, then post-processed);
* ``multibody_rollouts_per_minute_today_path``: the same on the path before the early stop
  (``early_stop=False``: every run's whole horizon computed);
* ``..._20s_equivalent_per_minute...``: simulated time per minute in 20 s units (a run that leaves
  the box stops early and is cheaper, so samples per minute alone overstates full rollouts).

Full horizon (``--controller``, default ``pid+cbf``, whose Case 2 samples run the whole 20 s:
``multibody_full_horizon_fraction`` says how many did), ``--full-samples`` samples:

* ``multibody_full_horizon_rollouts_per_minute``: samples that ran the full 20 s horizon
  (status ``finished``), per minute of campaign wall time, on the summary path; every monitor the
  report has (that law declares no V: the margins of every constraint, the performance, the
  worst-sample capture);
* ``multibody_full_horizon_rollouts_per_minute_record_path``: the same on the record path;
* ``multibody_full_horizon_speedup``: their ratio.

``max_abs_report_diff``: the largest difference between the reports of the summary path and
each baseline path on the same seed (``report_diff_samples`` samples of ``proposed`` and of
``--controller``, serial; every number; they must agree to 1e-9). ``peak_rss_mib``: the
largest resident memory of this process and its workers together, sampled every 0.2 s.

Design plant: :func:`toolkit.bench.design_plant.bench_design_plant` when that module is present
(the compiled integrator against CVODES); otherwise the CVODES campaign alone.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import os
import platform
import tempfile
import threading
import time
from pathlib import Path

import psutil

from toolkit.io import merge_json
from verification.campaign import CampaignSpec, close, connect, context, run_dask, run_serial
from verification.verify import run_verification

# the aggregate report keys that are wall-clock facts of one run (not results)
TIMING_KEYS = {"campaign_wall_s", "rollouts_per_minute", "resumed_samples", "wall_s", "samples_file", "scheduler", "replay_sample"}


class PeakRSS:
    """The largest summed RSS of this process and all its descendants, sampled in a thread."""

    def __init__(self, period_s: float = 0.2):
        self.period_s, self.peak = period_s, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _total(self) -> int:
        me = psutil.Process()
        total = 0
        for p in [me, *me.children(recursive=True)]:
            try:
                total += p.memory_info().rss
            except psutil.Error:  # a process that ended between listing and reading
                pass
        return total

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self._total())
            self._stop.wait(self.period_s)

    def __enter__(self) -> "PeakRSS":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    @property
    def mib(self) -> float:
        return self.peak / 2**20


def numbers(x, prefix: str = "") -> dict[str, float]:
    """Every number in a JSON-like tree, by its dotted path (timing keys left out)."""
    out: dict[str, float] = {}
    if isinstance(x, dict):
        for k, v in x.items():
            if k not in TIMING_KEYS:
                out.update(numbers(v, f"{prefix}{k}."))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            out.update(numbers(v, f"{prefix}{i}."))
    elif isinstance(x, (int, float)) and not isinstance(x, bool):
        out[prefix.rstrip(".")] = float(x)
    return out


def max_abs_diff(a: dict, b: dict) -> tuple[float, str | None]:
    """The largest |a - b| over the numbers of two reports (inf where one has a number the other lacks)."""
    na, nb = numbers(a), numbers(b)
    worst, where = 0.0, None
    for key in sorted(set(na) | set(nb)):
        if key not in na or key not in nb:
            return math.inf, key
        x, y = na[key], nb[key]
        d = 0.0 if (x == y or (math.isnan(x) and math.isnan(y))) else abs(x - y)
        if d > worst:
            worst, where = d, key
    return worst, where


def _rate(spec: CampaignSpec, client, indices: list[int]) -> tuple[float, float, float]:
    """(samples per minute, 20 s-equivalents per minute, samples that ran the full horizon per
    minute) of ``indices`` on ``client``."""
    t0 = time.perf_counter()
    out = run_dask(spec, client, indices)
    wall = time.perf_counter() - t0
    rates = context(spec).scenario.rates
    # n_time counts V's grid (the control steps) for a law with V, the plant steps otherwise
    simulated = sum(r["n_time"] / (rates.position_hz if r["has_lyapunov"] else rates.plant_hz) for r in out)
    full = sum(r["status"] == "finished" for r in out)
    return 60.0 * len(indices) / wall, 60.0 * simulated / 20.0 / wall, 60.0 * full / wall


def _rates(specs: dict[str, CampaignSpec], client, samples: int, repeats: int) -> dict[str, tuple]:
    """Median (samples, 20 s-equivalents, full-horizon samples) per minute of each spec, interleaved repeats."""
    for spec in specs.values():
        run_dask(spec, client, [0, 1])  # build and load the compiled loop in every worker
    runs: dict[str, list] = {label: [] for label in specs}
    for _ in range(repeats):  # interleaved: a shared machine's drift hits every path alike
        for label, spec in specs.items():
            runs[label].append(_rate(spec, client, list(range(samples))))
    return {label: (tuple(sorted(r[j] for r in v)[len(v) // 2] for j in range(3)), [list(r) for r in v])
            for label, v in runs.items()}


def _report(spec: CampaignSpec) -> dict:
    """report.json of a serial campaign (no falsification, no certificate)."""
    with tempfile.TemporaryDirectory() as tmp:
        run_verification(spec, Path(tmp), scheduler="serial", falsify_budget=0, certificate_samples=0, log=lambda s: None,
                         progress=False)
        return json.loads((Path(tmp) / "report.json").read_text())


def bench_multibody(samples: int, repeats: int, controller: str = "pid+cbf", full_samples: int = 256) -> dict:
    res: dict = {}
    spec = CampaignSpec(case="case2", controller="proposed", plant="multibody", seed=0, samples=samples)
    paths = {"summary": spec, "record": dataclasses.replace(spec, path="record"),
             "before": dataclasses.replace(spec, early_stop=False)}
    full = CampaignSpec(case="case2", controller=controller, plant="multibody", seed=0, samples=full_samples)
    full_paths = {"summary": full, "record": dataclasses.replace(full, path="record")}
    with PeakRSS() as rss:
        client = connect("local")
        try:
            med = _rates(paths, client, samples, repeats)
            med_full = _rates(full_paths, client, full_samples, repeats)
        finally:
            close(client, "local")
    res["multibody_rollouts_per_minute"] = med["summary"][0][0]
    res["multibody_rollouts_per_minute_record_path"] = med["record"][0][0]
    res["multibody_rollouts_per_minute_today_path"] = med["before"][0][0]
    res["multibody_20s_equivalent_per_minute"] = med["summary"][0][1]
    res["multibody_20s_equivalent_per_minute_record_path"] = med["record"][0][1]
    res["multibody_20s_equivalent_per_minute_today_path"] = med["before"][0][1]
    res["multibody_speedup"] = med["summary"][0][0] / med["before"][0][0]
    res["multibody_summary_speedup"] = med["summary"][0][0] / med["record"][0][0]
    res["multibody_runs"] = {label: v[1] for label, v in med.items()}
    res["multibody_samples"] = samples
    res["multibody_full_horizon_controller"] = controller
    res["multibody_full_horizon_samples"] = full_samples
    res["multibody_full_horizon_rollouts_per_minute"] = med_full["summary"][0][2]
    res["multibody_full_horizon_rollouts_per_minute_record_path"] = med_full["record"][0][2]
    res["multibody_full_horizon_speedup"] = med_full["summary"][0][2] / med_full["record"][0][2]
    res["multibody_full_horizon_fraction"] = med_full["summary"][0][2] / med_full["summary"][0][0]
    res["multibody_full_horizon_runs"] = {label: v[1] for label, v in med_full.items()}
    res["peak_rss_mib"] = rss.mib
    # the same report from every path, on the same seed (serial: one process, no scheduler)
    n = min(samples, 64)
    diffs = []
    for group in (paths, full_paths):
        reports = {label: _report(dataclasses.replace(s, samples=n)) for label, s in group.items()}
        diffs += [max_abs_diff(reports["summary"], reports[label]) for label in group if label != "summary"]
    res["max_abs_report_diff"], res["max_abs_report_diff_key"] = max(diffs, key=lambda d: d[0])
    res["report_diff_samples"] = n
    return res


def bench_design(samples: int, repeats: int) -> dict:
    if importlib.util.find_spec("toolkit.bench.design_plant") is not None:
        # start-up: the compiled design integrator's benchmark, when that engine is installed
        from toolkit.bench.design_plant import bench_design_plant

        return bench_design_plant(samples=samples, repeats=repeats)
    spec = CampaignSpec(case="case2", controller="proposed", plant="design", seed=0, samples=samples)
    run_serial(spec, [0])
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run_serial(spec)
        rates.append(60.0 * samples / (time.perf_counter() - t0))
    return {"design_rollouts_per_minute_cvodes": sorted(rates)[len(rates) // 2], "design_runs_cvodes": rates}


def bench_campaign(samples: int = 512, design_samples: int = 128, repeats: int = 3, controller: str = "pid+cbf",
                   full_samples: int = 256) -> dict:
    res = {"machine": f"{platform.machine()} {platform.python_version()}, {os.cpu_count()} cores",
           "load_average_start": os.getloadavg()}
    res.update(bench_multibody(samples, repeats, controller, full_samples))
    res.update(bench_design(design_samples, repeats))
    res["load_average_end"] = os.getloadavg()
    return res


def main(args) -> int:
    res = bench_campaign(samples=args.samples, design_samples=args.design_samples, repeats=args.repeats,
                         controller=args.controller, full_samples=args.full_samples)
    print(f"multibody campaign (Case 2, proposed, {res['multibody_samples']} samples, LocalCluster of 2 workers; medians):")
    print(f"  summary path          {res['multibody_rollouts_per_minute']:8.0f} samples/min "
          f"({res['multibody_20s_equivalent_per_minute']:.0f} 20 s-equivalents/min)")
    print(f"  record path           {res['multibody_rollouts_per_minute_record_path']:8.0f} samples/min "
          f"({res['multibody_20s_equivalent_per_minute_record_path']:.0f} 20 s-equivalents/min); x{res['multibody_summary_speedup']:.2f}")
    print(f"  without the early stop {res['multibody_rollouts_per_minute_today_path']:7.0f} samples/min "
          f"({res['multibody_20s_equivalent_per_minute_today_path']:.0f} 20 s-equivalents/min); x{res['multibody_speedup']:.2f}")
    print(f"full horizon ({res['multibody_full_horizon_controller']}, {res['multibody_full_horizon_samples']} samples, "
          f"{100 * res['multibody_full_horizon_fraction']:.0f} % ran the full 20 s):")
    print(f"  summary path {res['multibody_full_horizon_rollouts_per_minute']:8.0f} full 20 s rollouts/min; "
          f"record path {res['multibody_full_horizon_rollouts_per_minute_record_path']:.0f}; x{res['multibody_full_horizon_speedup']:.2f}")
    print(f"  reports on {res['report_diff_samples']} samples differ by at most {res['max_abs_report_diff']:.3g}"
          + (f" ({res['max_abs_report_diff_key']})" if res["max_abs_report_diff_key"] else ""))
    print(f"  peak memory (this process and its workers): {res['peak_rss_mib']:.0f} MiB")
    for key in ("design_rollouts_per_minute", "design_rollouts_per_minute_cvodes"):
        if key in res:
            print(f"  {key}: {res[key]:.0f}")
    if args.json_path:
        merge_json(Path(args.json_path), res)
    return 0
