"""Wall and CPU time [s] of each call a design iterate makes, on the default [design] table
(README, Design: where quadload design's time goes). Medians over 3 seeded decision vectors
near the scenario's gains; the compiled library is built first (or loaded from the cache).

Runs on any checkout of quadload, e.g. main's beside this one:
``PYTHONPATH=<checkout> QUADLOAD_CACHE=<cache> python examples/design_phases.py proposed``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from toolkit.simulation.scenario import load_scenario
from toolkit.tuning.gradient import GradientObjective
from toolkit.tuning.objective import Objective
from toolkit.tuning.spec import design_spec

SEED = 5  # the decision vectors' seed
SPREAD = 0.01  # their distance from the start, as a fraction of each bound's width


def timed(fn, thetas) -> tuple[float, float]:
    """(median wall time, median process CPU time) [s] of fn(theta) over ``thetas``."""
    wall, cpu = [], []
    for theta in thetas:
        t0, c0 = time.perf_counter(), time.process_time()
        fn(theta)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("controller", nargs="?", default="proposed")
    args = parser.parse_args()
    sc = load_scenario("case1")
    spec = design_spec(sc, args.controller)
    objective = Objective(sc, spec)
    t0 = time.perf_counter()
    go = GradientObjective(objective)
    print(f"GradientObjective: {time.perf_counter() - t0:.2f} s (library cached: {go.compile_info.cached})")
    lo, hi = spec.bounds()
    rng = np.random.default_rng(SEED)
    thetas = [np.clip(spec.start() + SPREAD * rng.uniform(-1, 1, spec.size) * (hi - lo), lo, hi) for _ in range(3)]
    for label, fn in (("values (compiled rollouts, exact margins, stability)", go.values),
                      ("gradients (reverse-mode derivatives, stability differences)", go.gradients),
                      ("stability differences alone", go.stability_gradient),
                      ("exact objective (compiled rollouts through toolkit.compiled.rollout)", objective.evaluate)):
        wall, cpu = timed(fn, thetas)
        print(f"{label}: wall {wall:.3f} s, CPU {cpu:.3f} s")


if __name__ == "__main__":
    main()
