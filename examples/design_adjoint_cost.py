"""CPU seconds per case of the design graph's pieces (issue 16, target 5): the values, the adjoint
sweep for one output, for all five. Default table of Case 1, ``proposed`` (or argv[1]), the
library compiled (cached after the first run), one thread, medians of 7 calls.

    python examples/design_adjoint_cost.py [controller]
"""

import sys
import time

from toolkit.simulation.scenario import load_scenario
from toolkit.tuning.gradient import N_OUT, GradientObjective
from toolkit.tuning.objective import Objective
from toolkit.tuning.spec import design_spec


def cpu(f, n: int = 7) -> float:
    """Median CPU time of ``n`` calls of ``f`` on this thread [s]."""
    times = []
    for _ in range(n):
        t = time.thread_time()
        f()
        times.append(time.thread_time() - t)
    return sorted(times)[n // 2]


def main(controller: str = "proposed") -> None:
    sc = load_scenario("case1")
    spec = design_spec(sc, controller)
    go = GradientObjective(Objective(sc, spec))
    go.threads = 1
    theta = spec.start()
    C = go._C(theta)
    n_cases = C.shape[1]
    _, trajectories = go._case_values(theta, C)

    def values():
        go._last = None
        go._case_values(theta, C)

    print(f"{controller}, {n_cases} cases of {spec.duration_s:g} s, CPU per case (median of 7):")
    print(f"  values                  {cpu(values) / n_cases:.4f} s")
    if 1 in go._adjoints:
        print(f"  adjoint, one output     {cpu(lambda: go._per_case(C, [(0, (1,))], trajectories)):.4f} s")
    print(f"  adjoint, all {N_OUT} outputs  {cpu(lambda: go._per_case(C, [(0, tuple(range(N_OUT)))], trajectories)):.4f} s")


if __name__ == "__main__":
    main(*sys.argv[1:])
