"""Benchmarks (``quadload bench ...``): medians over repeats, side by side with a baseline.

``plant``: steps per second of the plant alone over ``--seconds`` of simulated time at 1 kHz,
for (a) a naive NumPy RK4 around ``pin.aba`` (the baseline), (b) the buffered ``pin.aba`` step
the simulator uses, (c) the CasADi twin's step called per step from Python (plain call), and
(d) the same through a preallocated CasADi buffer.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from toolkit.buffers import bind
from toolkit.io import write_json
from toolkit.model.params import load_plant_params
from toolkit.plant.system import build_system
from toolkit.simulation.scenario import load_scenario
from toolkit.tuning.gradient import GradientObjective
from toolkit.tuning.objective import Objective
from toolkit.tuning.spec import design_spec
from verification.campaign import CampaignSpec, connect, context, run_dask, run_serial

REPEATS = 5


def _median_step_time(step, y0: np.ndarray, n: int) -> float:
    times = []
    for _ in range(REPEATS):
        y = y0.copy()
        t0 = time.perf_counter()
        for _ in range(n):
            y = step(y)
        times.append((time.perf_counter() - t0) / n)
    return statistics.median(times)


def bench_plant(seconds: float = 30.0) -> dict[str, float]:

    system = build_system(load_plant_params(), 1e-3)
    plant, twin = system.plant, system.twin
    lay = system.model.layout
    n = int(round(seconds / plant.dt))
    y0 = plant.hover_state()
    data = plant.create_data()
    y0[lay.alpha] = 0.3
    cmd = y0[lay.state.rotor].copy()
    h = plant.dt

    def naive(y):
        k1 = plant.derivative(data, y, cmd)
        k2 = plant.derivative(data, y + 0.5 * h * k1, cmd)
        k3 = plant.derivative(data, y + 0.5 * h * k2, cmd)
        k4 = plant.derivative(data, y + h * k3, cmd)
        return y + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)

    out_buf = np.zeros(lay.state.size)
    y_in = np.zeros(lay.state.size)
    zero3 = np.zeros(3)
    keep: list = []
    ev = bind(twin.step, [y_in, cmd, zero3, zero3], [out_buf], keep)

    def twin_buffered(y):
        y_in[:] = y
        ev()
        return out_buf

    cases = {
        "naive_numpy_rk4_pin_aba": naive,
        "pin_aba_rk4": lambda y: plant.step(data, y, cmd),
        "twin_casadi_call": lambda y: np.asarray(twin.step(y, cmd, zero3, zero3)).ravel(),
        "twin_casadi_buffer": twin_buffered,
    }
    res: dict[str, float] = {"simulated_s": seconds, "steps": n, "repeats": REPEATS}
    for name, fn in cases.items():
        # the naive baseline is slow: a tenth of the steps gives the same per-step median
        steps = n // 10 if name.startswith("naive") or name == "twin_casadi_call" else n
        dt = _median_step_time(fn, y0, steps)
        res[f"{name}_us_per_step"] = dt * 1e6
        res[f"{name}_steps_per_s"] = 1.0 / dt
    base = res["naive_numpy_rk4_pin_aba_us_per_step"]
    for name in cases:
        res[f"{name}_speedup_vs_naive"] = base / res[f"{name}_us_per_step"]
    res["pin_aba_over_twin_buffer_ratio"] = res["pin_aba_rk4_us_per_step"] / res["twin_casadi_buffer_us_per_step"]
    res["machine"] = f"{platform.machine()} {platform.python_version()}"
    return res


def bench_verify(design_samples: int = 128, multibody_samples: int = 24) -> dict[str, float]:
    """Verification rollouts of 20 s per minute: both plants, serial and on a 2-worker LocalCluster,
    in one run (Case 2, proposed, Table 1 gains, with V, V_dot and margins evaluated). Rollouts that
    stop early (the barrier is left) count by their simulated time, in 20 s units. The cluster's
    start-up is reported separately."""
    res: dict[str, float] = {}
    for plant, n, engine in (("design", design_samples, "compiled"), ("multibody", multibody_samples, "reference"),
                             ("multibody_compiled", 4 * multibody_samples, "compiled")):
        spec = CampaignSpec(case="case2", controller="proposed", plant=plant.split("_")[0], seed=0, samples=n, engine=engine)
        spec_dt = 0.005 if plant != "multibody" else 0.001
        context(spec)  # build once, outside the timing (as a worker does once)
        run_serial(spec, indices=[0])
        t0 = time.perf_counter()
        out = run_serial(spec)
        wall = time.perf_counter() - t0
        # a rollout that stops early (a barrier crossed) is cheaper: count simulated time, in 20 s units
        sim = sum(r["n_time"] for r in out) * spec_dt
        res[f"{plant}_serial_rollouts_per_min"] = 60.0 * (sim / 20.0) / wall
        res[f"{plant}_mean_simulated_s"] = sim / n
        t0 = time.perf_counter()
        client = connect("local")
        res[f"{plant}_cluster_start_s"] = time.perf_counter() - t0
        try:
            run_dask(spec, client, indices=[0, 1])  # warm the workers' caches
            t1 = time.perf_counter()
            out = run_dask(spec, client, indices=list(range(2, 2 + 2 * n)))
            sim = sum(r["n_time"] for r in out) * spec_dt
            res[f"{plant}_localcluster_rollouts_per_min"] = 60.0 * (sim / 20.0) / (time.perf_counter() - t1)
        finally:
            cluster = client.cluster
            client.close()
            cluster.close()
        res[f"{plant}_localcluster_over_serial"] = res[f"{plant}_localcluster_rollouts_per_min"] / res[f"{plant}_serial_rollouts_per_min"]
    res["rollout_duration_s"] = 20.0
    res["machine"] = f"{platform.machine()} {platform.python_version()}, {os.cpu_count()} cores"
    return res


def bench_design(controller: str = "proposed", repeats: int = 5) -> dict[str, float]:
    """Evaluations per second of the design objective (Cases 1 and 2, two perturbed plants each,
    20 s rollouts): the exact objective on the compiled rollouts, the values SQP sees (the
    compiled per-case Functions: cost, exact margins, stability) and their gradients (the
    compiled reverse-mode derivatives and the stability's differences). Medians of ``repeats``,
    each at a new decision vector (the gradient at the point whose values were just asked for,
    as SQP asks)."""
    sc = load_scenario("case1")
    spec = design_spec(sc, controller)
    obj = Objective(sc, spec)
    lo, hi = spec.bounds()
    rng = np.random.default_rng(0)
    thetas = iter([np.clip(spec.start() + 0.01 * rng.uniform(-1, 1, spec.size) * (hi - lo), lo, hi) for _ in range(3 * repeats)])
    t0 = time.perf_counter()
    go = GradientObjective(obj)
    build = time.perf_counter() - t0

    def med(fn):
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        return statistics.median(times)

    exact = med(lambda: obj.evaluate(next(thetas)))
    surrogate = med(lambda: go.values(next(thetas)))

    def gradient_at_a_new_point() -> float:
        theta = next(thetas)
        go.values(theta)
        t = time.perf_counter()
        go.gradients(theta)
        return time.perf_counter() - t

    gradient = statistics.median(gradient_at_a_new_point() for _ in range(repeats))
    return {
        "controller": controller, "rollouts_per_evaluation": len(obj.cases), "rollout_s": spec.duration_s,
        "exact_evaluations_per_s": 1.0 / exact, "surrogate_evaluations_per_s": 1.0 / surrogate,
        "gradient_evaluations_per_s": 1.0 / gradient, "gradient_over_cost_time": gradient / surrogate,
        "build_and_compile_s": build, "compiled": bool(go.compile_info and go.compile_info.compiled),
        "compile_cached": bool(go.compile_info and go.compile_info.cached),
    }


def main(args) -> int:
    if args.what == "design":
        res = bench_design()
        print(f"design objective of '{res['controller']}': {res['rollouts_per_evaluation']} rollouts of {res['rollout_s']:g} s per evaluation")
        print(f"  exact (compiled rollouts, all constraints): {res['exact_evaluations_per_s']:.2f} evaluations/s")
        print(f"  surrogate cost (compiled CasADi graph):     {res['surrogate_evaluations_per_s']:.2f} evaluations/s")
        print(f"  surrogate cost with its gradient:            {res['gradient_evaluations_per_s']:.2f} evaluations/s "
              f"({res['gradient_over_cost_time']:.1f}x the cost alone)")
        print(f"  build (+ compile unless cached): {res['build_and_compile_s']:.1f} s (cached: {res['compile_cached']})")
    if args.what == "verify":
        res = bench_verify()
        print("verification rollouts of 20 s (Case 2, proposed), per minute (multibody: the pin.aba loop; multibody_compiled: toolkit.compiled):")
        for plant in ("design", "multibody", "multibody_compiled"):
            print(f"  {plant:<9} serial {res[plant + '_serial_rollouts_per_min']:8.0f}   LocalCluster (2 workers) "
                  f"{res[plant + '_localcluster_rollouts_per_min']:8.0f}   ratio {res[plant + '_localcluster_over_serial']:.2f}   "
                  f"(cluster start {res[plant + '_cluster_start_s']:.1f} s; mean simulated {res[plant + '_mean_simulated_s']:.1f} s)")
    if args.what == "plant":
        res = bench_plant(args.seconds)
        print(f"plant alone, {res['simulated_s']:g} s at 1 kHz ({res['steps']} steps), median of {REPEATS} runs:")
        for name in ("naive_numpy_rk4_pin_aba", "pin_aba_rk4", "twin_casadi_call", "twin_casadi_buffer"):
            print(f"  {name:<26} {res[name + '_us_per_step']:8.2f} us/step  {res[name + '_steps_per_s']:10.0f} steps/s  "
                  f"x{res[name + '_speedup_vs_naive']:.1f} vs naive")
        print(f"  pin.aba RK4 / twin buffer = {res['pin_aba_over_twin_buffer_ratio']:.2f}")
    if args.json_path:

        path = Path(args.json_path)
        old = json.loads(path.read_text()) if path.is_file() else {}
        old.update({f"{args.what}_{k}": v for k, v in res.items()})
        write_json(path, old)
    return 0
