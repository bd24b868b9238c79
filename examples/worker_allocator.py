"""What Dask's default worker environment costs a multibody campaign sample.

Dask's nanny starts every worker with ``MALLOC_TRIM_THRESHOLD_=65536``
(``distributed.nanny.pre-spawn-environ``). Setting it fixes glibc's mmap threshold at 128 KiB, so
each large array a sample allocates (its 20,000-row record) is mmapped and unmapped again and its
pages fault in afresh. This script evaluates the same campaign samples (Case 2, ``pid+cbf``, full
20 s multibody rollouts, the summary path a worker runs) in child processes with and without that
variable, interleaved over ``rounds`` (this VM's speed drifts by up to 1.5x within a minute, so only
interleaved medians compare), and prints the median wall time and minor page faults per sample.

    python examples/worker_allocator.py [rounds] [samples]
"""

import json
import os
import subprocess
import sys

CHILD = """
import json, resource, sys, time
from verification.campaign import CampaignSpec, evaluate_index
n = int(sys.argv[1])
spec = CampaignSpec(case="case2", controller="pid+cbf", plant="multibody", seed=0, samples=n)
evaluate_index(spec, 0)  # the loop loaded (compiled once, cached) and the context built outside the timing
r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
for i in range(n):
    evaluate_index(spec, i)
r1, wall = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter() - t0
print(json.dumps({"s_per_sample": wall / n, "faults_per_sample": (r1.ru_minflt - r0.ru_minflt) / n,
                  "sys_s_per_sample": (r1.ru_stime - r0.ru_stime) / n}))
"""

SETTINGS = {"glibc default (connect('local') workers)": {}, "MALLOC_TRIM_THRESHOLD_=65536 (Dask's default)":
            {"MALLOC_TRIM_THRESHOLD_": "65536"}}


def main(rounds: int = 5, samples: int = 48) -> None:
    runs: dict[str, list[dict]] = {label: [] for label in SETTINGS}
    base = {k: v for k, v in os.environ.items() if k != "MALLOC_TRIM_THRESHOLD_"}
    for _ in range(int(rounds)):
        for label, extra in SETTINGS.items():
            out = subprocess.run([sys.executable, "-c", CHILD, str(int(samples))], env=base | extra, check=True,
                                 capture_output=True, text=True).stdout
            runs[label].append(json.loads(out.strip().splitlines()[-1]))
    for label, v in runs.items():
        med = {k: sorted(r[k] for r in v)[len(v) // 2] for k in v[0]}
        print(f"{label:<48} {1e3 * med['s_per_sample']:6.1f} ms/sample  {med['faults_per_sample']:7.0f} faults/sample  "
              f"{1e3 * med['sys_s_per_sample']:5.1f} ms sys/sample  (median of {len(v)})")
    a, b = (sorted(r["s_per_sample"] for r in v)[len(v) // 2] for v in runs.values())
    print(f"ratio {b / a:.2f}")


if __name__ == "__main__":
    main(*sys.argv[1:])
