"""NMPC benchmark (``quadload bench nmpc [--json FILE] [--seconds S]``, ``examples/bench_nmpc.py``).

Measured in one process, side by side, on a Case 1 closed-loop run on the multibody plant (the
same problem for every path: 40 intervals over 2 s, the scenario's [nmpc] table):

* per control step, the NMPC's solve time (``nmpc_solve_time``: shift, linearisation, QP, the
  re-check of the QP's answer) of the real-time path (RTI) and of the converged reference, median
  and p95 over every control step after the first (the first step is the initialisation, a
  converged solve from an LQR rollout, reported on its own);
* the same for the RTI with hard state constraints on the same HPIPM path (``nmpc_rti_hard_*``)
  and for the path before issue 16, CasADi's conic interface to HPIPM with hard constraints
  (``nmpc_conic_rti_*``, ``nmpc_conic_reference_*``);
* the controller call's CPU time (``time.thread_time``: on a shared machine the wall clock also
  counts the time the process waits for a core);
* where a step's time goes (``nmpc_<path>_breakdown_us``: the median over steps of each phase of
  :data:`toolkit.laws.nmpc.solvers.PHASES`, and ``other``: the rest of the solve), the QP solve's
  time per HPIPM interior-point iteration (``nmpc_<path>_qp_solve_per_qp_iteration_us``, us;
  docs/nmpc-speed.md; ``examples/profile_nmpc_step.py`` times each piece on its own);
* ``nmpc_compile_s``: the one-off build with an empty cache: the problem's Functions, C code
  generation, gcc, loading (``build_problem`` in a fresh temporary cache directory);
* ``nmpc_cached_start_s``: what a second run pays before its first step: the same build with the
  artifact in the cache plus the controller's solver setup.

The machine's load average is recorded with the figures: on a shared machine they move with it.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from toolkit.io import write_json
from toolkit.laws.nmpc import NmpcController, build_problem
from toolkit.simulation.run import run_scenario, system_for
from toolkit.simulation.scenario import load_scenario

TARGETS = {"nmpc_rti_median_ms": 0.4, "nmpc_rti_p95_ms": 0.8, "nmpc_reference_median_ms": 1.0, "nmpc_cached_start_s": 2.0}
CONIC = ['nmpc.qp_solver="hpipm_conic"', 'nmpc.constraints="hard"']  # the path before issue 16
HARD = ['nmpc.constraints="hard"']


class _PhaseRecorder:
    """The controller, recording its solver's per-phase times after every control step."""

    def __init__(self, ctl):
        self.ctl, self.name, self.signal_names = ctl, ctl.name, ctl.signal_names
        self.phases: list[dict[str, float]] = []
        self.qp_iterations: list[int] = []
        self.shortcuts: list[int] = []  # QPs a step answered by the LQ shortcut (no HPIPM call)
        self.cpu_s: list[float] = []

    def reset(self) -> None:
        self.ctl.reset()
        self.phases.clear()
        self.qp_iterations.clear()
        self.shortcuts.clear()
        self.cpu_s.clear()

    def track(self, t, r):
        self.ctl.track(t, r)

    def __call__(self, t, obs):
        c0 = time.thread_time()
        F = self.ctl(t, obs)
        self.cpu_s.append(time.thread_time() - c0)
        self.phases.append(dict(self.ctl.solver.phases))
        self.qp_iterations.append(int(self.ctl.solver.qp_iterations))
        self.shortcuts.append(int(getattr(self.ctl.solver, "shortcuts", 0)))
        return F

    def signals(self):
        return self.ctl.signals()


def _stats(traj, every: int, rec: _PhaseRecorder) -> dict[str, object]:
    phases, qp_iterations, cpu = rec.phases, rec.qp_iterations, np.asarray(rec.cpu_s[1:])
    steps = np.arange(0, traj.t.size - 1, every)
    t = traj.signals["nmpc_solve_time"][steps]
    it = traj.signals["nmpc_iterations"][steps]
    rest = t[1:]
    names = list(phases[0]) if phases else []
    ph = np.array([[p[k] for k in names] for p in phases[1:]]) if phases else np.zeros((0, 0))
    breakdown = {k: float(np.median(ph[:, i]) * 1e6) for i, k in enumerate(names)}
    if names:
        n = min(rest.size, ph.shape[0])
        breakdown["other"] = float(np.median(rest[:n] - ph[:n].sum(axis=1)) * 1e6)
    per_qp_iteration = _per_qp_iteration_us(ph[:, names.index("qp_solve")] if "qp_solve" in names else np.zeros(0),
                                            np.asarray(qp_iterations[1:], dtype=float))
    return {
        "median_ms": float(np.median(rest) * 1e3), "p95_ms": float(np.percentile(rest, 95) * 1e3),
        "max_ms": float(rest.max() * 1e3), "first_step_ms": float(t[0] * 1e3), "steps": int(steps.size),
        "sqp_iterations_median": float(np.median(it[1:])), "sqp_iterations_p95": float(np.percentile(it[1:], 95)),
        "failed_steps": int(np.count_nonzero(traj.signals["nmpc_status"][steps])),
        "controller_call_median_ms": float(np.median(traj.signals["controller_time_s"][steps][1:]) * 1e3),
        "breakdown_us": breakdown,
        # the QP solve's time per HPIPM interior-point iteration [us] (median over steps that iterated)
        "qp_solve_per_qp_iteration_us": per_qp_iteration,
        # the QP solver's own iterations a step (HPIPM's interior point; 0 where not reported)
        "qp_iterations_median": float(np.median(qp_iterations[1:])) if len(qp_iterations) > 1 else 0.0,
        "qp_iterations_p95": float(np.percentile(qp_iterations[1:], 95)) if len(qp_iterations) > 1 else 0.0,
        # steps (after the first) whose QPs were all answered by the LQ shortcut, no HPIPM call
        # (toolkit.laws.nmpc.ocp_sqp.OcpSqp._shortcut): the QP had no active inequality
        "lq_shortcut_fraction": (float(np.mean([s >= max(i, 1) for s, i in zip(rec.shortcuts[1:], it[1:])]))
                                 if len(rec.shortcuts) > 1 else 0.0),
        # CPU time of the controller call (this thread's): what a shared machine's load does not add
        "cpu_median_ms": float(np.median(cpu) * 1e3) if cpu.size else 0.0,
        "cpu_p95_ms": float(np.percentile(cpu, 95) * 1e3) if cpu.size else 0.0,
    }


def _per_qp_iteration_us(qp_solve_s: np.ndarray, iterations: np.ndarray) -> float:
    """Median over steps of the QP solve's wall time [s] divided by its HPIPM iterations, in us
    (0 when no step reports iterations: CasADi's conic paths)."""
    n = min(qp_solve_s.size, iterations.size)
    it = iterations[:n] > 0
    return float(np.median(qp_solve_s[:n][it] / iterations[:n][it]) * 1e6) if it.any() else 0.0


def bench_nmpc(seconds: float = 30.0, case: str = "case1") -> dict[str, object]:
    sc = load_scenario(case, [f"duration_s={seconds:g}"])
    system = system_for(sc)
    every = int(round(sc.rates.plant_hz / sc.rates.position_hz))
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="quadload_bench_cache_") as tmp:
        t0 = time.perf_counter()
        pb = build_problem(sc, cache=Path(tmp))
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        pb = build_problem(sc, cache=Path(tmp))
        rti = NmpcController(pb, "rti")
        cached_s = time.perf_counter() - t0
        cached = pb.compile_info.cached
        problems = {"": pb}
        for key, extra in (("hard", HARD), ("conic", CONIC)):
            problems[key] = build_problem(load_scenario(case, [f"duration_s={seconds:g}", *extra]), cache=Path(tmp))
        paths = {"rti": (pb, "rti", rti), "reference": (pb, "reference", None),
                 "rti_hard": (problems["hard"], "rti", None),
                 "conic_rti": (problems["conic"], "rti", None), "conic_reference": (problems["conic"], "reference", None)}
        runs, recorders = {}, {}
        for key, (problem, path, ctl) in paths.items():
            recorders[key] = _PhaseRecorder(ctl or NmpcController(problem, path))
            runs[key] = run_scenario(sc, recorders[key], system)
    load1 = os.getloadavg()
    s = {key: _stats(traj, every, recorders[key]) for key, traj in runs.items()}
    gap = np.linalg.norm(runs["rti"].quad_position - runs["reference"].quad_position, axis=1).max()
    step = np.linalg.norm(np.asarray(sc.task.set_point) - runs["rti"].quad_position[0])
    res: dict[str, object] = {
        "nmpc_rti_median_ms": s["rti"]["median_ms"], "nmpc_rti_p95_ms": s["rti"]["p95_ms"],
        "nmpc_reference_median_ms": s["reference"]["median_ms"], "nmpc_reference_p95_ms": s["reference"]["p95_ms"],
        "nmpc_compile_s": compile_s, "nmpc_cached_start_s": cached_s, "nodes": pb.N,
        "nmpc_state_nodes": pb.N + 1, "nmpc_horizon_s": float(pb.tau[-1]), "nmpc_qp_solver": pb.settings.qp_solver,
        "nmpc_constraints": pb.settings.constraints,
        "nmpc_compiled": bool(pb.compile_info.compiled), "nmpc_second_build_cached": bool(cached),
        "nmpc_case": case, "nmpc_simulated_s": seconds,
        "nmpc_status": {path: traj.status.value for path, traj in runs.items()},
        "nmpc_rti_vs_reference_max_position_gap_m": float(gap), "nmpc_rti_vs_reference_gap_fraction_of_step": float(gap / step),
        "nmpc_load_average_1min": [load0[0], load1[0]], "nmpc_machine": f"{platform.machine()} {platform.python_version()} {os.cpu_count()} cpus",
    }
    for path in paths:
        for k, v in s[path].items():
            res[f"nmpc_{path}_{k}"] = v
    return res


def main(args) -> int:
    res = bench_nmpc(args.seconds)
    print(f"NMPC on {res['nmpc_case']} ({res['nmpc_simulated_s']:g} s closed loop, multibody plant), "
          f"{res['nodes']} intervals ({res['nmpc_state_nodes']} state nodes) over {res['nmpc_horizon_s']:g} s, "
          f"QP {res['nmpc_qp_solver']}, {res['nmpc_constraints']} state constraints, compiled: {res['nmpc_compiled']}")
    print(f"  load average (1 min) {res['nmpc_load_average_1min'][0]:.2f} -> {res['nmpc_load_average_1min'][1]:.2f} on {res['nmpc_machine']}")
    print(f"  {'per control step':<26} {'median ms':>10} {'p95 ms':>8} {'max ms':>8} {'first ms':>9} {'SQP it (med/p95)':>17} {'failed':>7}"
          f" {'CPU med/p95 ms':>15}")
    labels = {"rti": "rti", "reference": "reference", "rti_hard": "rti, hard", "conic_rti": "rti, conic (before)",
              "conic_reference": "reference, conic (before)"}
    for path, label in labels.items():
        g = lambda k: res[f"nmpc_{path}_{k}"]  # noqa: E731
        print(f"  {label:<26} {g('median_ms'):10.3f} {g('p95_ms'):8.3f} {g('max_ms'):8.2f} {g('first_step_ms'):9.1f} "
              f"{g('sqp_iterations_median'):8.0f}/{g('sqp_iterations_p95'):<8.0f} {g('failed_steps'):7d} "
              f"{g('cpu_median_ms'):7.3f}/{g('cpu_p95_ms'):.3f}")
    print("  where a step's time goes (median over steps, us):")
    for path, label in labels.items():
        b = res[f"nmpc_{path}_breakdown_us"]
        print(f"    {label:<26} " + "  ".join(f"{k} {v:.0f}" for k, v in b.items())
              + f"  (QP iterations median {res[f'nmpc_{path}_qp_iterations_median']:.0f}, "
              f"LQ shortcut on {res[f'nmpc_{path}_lq_shortcut_fraction'] * 100:.1f} % of steps)")
    print(f"  one-off build + compile {res['nmpc_compile_s']:.2f} s; cached start {res['nmpc_cached_start_s']:.2f} s "
          f"(second build from the cache: {res['nmpc_second_build_cached']})")
    print(f"  RTI vs reference, max position gap {res['nmpc_rti_vs_reference_max_position_gap_m'] * 100:.2f} cm "
          f"({res['nmpc_rti_vs_reference_gap_fraction_of_step'] * 100:.2f} % of the step)")
    verdict = ", ".join(f"{k} {'<=' if res[k] <= v else '>'} {v:g} ({'met' if res[k] <= v else 'MISSED'})" for k, v in TARGETS.items())
    print(f"  targets: {verdict}")
    if args.json_path:
        path = Path(args.json_path)
        old = json.loads(path.read_text()) if path.is_file() else {}
        old.update(res)
        write_json(path, old)
        print(f"wrote {path}")
    return 0
