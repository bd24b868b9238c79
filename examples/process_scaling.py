"""Do this machine's cores scale? Compiled full 20 s rollouts of one law (default ``pid+cbf``,
Case 2) for ``seconds`` (default 15) in this process: run it alone, then two at once, and compare
the rates (rollouts per second, printed with the label).

    python examples/process_scaling.py alone
    python examples/process_scaling.py A & python examples/process_scaling.py B; wait
"""

import sys
import time

from toolkit.compiled import rollout
from toolkit.simulation.scenario import load_scenario


def main(label: str = "run", law: str = "pid+cbf", seconds: float = 15.0) -> None:
    sc = load_scenario("case2", ["duration_s=20"])
    rollout(sc, law)  # the compile (once, cached) and the first call's set-up stay out of the rate
    t, n = time.perf_counter(), 0
    while time.perf_counter() - t < float(seconds):
        rollout(sc, law)
        n += 1
    print(f"{label}: {n / (time.perf_counter() - t):.2f} rollouts/s ({law}, 20 s each)")


if __name__ == "__main__":
    main(*sys.argv[1:])
