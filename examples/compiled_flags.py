"""Two builds of one compiled closed loop, side by side in one process, on the same sample.

The loop of ``controller`` (Case 2 multibody, 20 s) is compiled twice: with the flags before
``-fno-semantic-interposition`` and without the inline ``fmax``/``fmin`` (:data:`toolkit.codegen.MINMAX_PRELUDE`),
and as :func:`toolkit.codegen.compile_functions` builds it today. Both run the same seeded sample's
whole horizon (:meth:`toolkit.compiled.CompiledLoop.evaluate`, no early stop) in alternation for
``rounds`` rounds (this VM's speed drifts by up to 2x within minutes: only paired ratios compare);
prints each build's median [ms], the median of the paired ratios, and whether every output array
is equal to the bit.

    python examples/compiled_flags.py [controller] [rounds]
"""

import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from toolkit import codegen
from toolkit.compiled import loop as loop_module
from toolkit.compiled.native import _NativeCaller, _NativeLibrary
from verification.campaign import CampaignSpec, _ensure_loop, context, evaluate_index

OUTPUTS = ("Y", "O", "U", "S", "K", "F", "M", "dom", "quiet")


def _sample_inputs(spec: CampaignSpec) -> tuple[loop_module.CompiledLoop, tuple, dict]:
    """The context's loop and the arguments the campaign hands its ``evaluate`` for sample 1."""
    ctx = context(spec)
    _ensure_loop(ctx)
    seen = {}
    original = loop_module.CompiledLoop.evaluate

    def capture(self, *args, **kwargs):
        seen.setdefault("call", (args, kwargs))
        return original(self, *args, **kwargs)

    loop_module.CompiledLoop.evaluate = capture
    try:
        evaluate_index(spec, 1)
    finally:
        loop_module.CompiledLoop.evaluate = original
    args, kwargs = seen["call"]
    kwargs = {k: v for k, v in kwargs.items() if k not in ("callers", "stopped")}
    return ctx.loop, args[:6], {**kwargs, "stopped": None}


def main(controller: str = "pid+cbf", rounds: int = 15) -> None:
    spec = CampaignSpec(case="case2", controller=controller, plant="multibody", seed=0, samples=2)
    loop, args, kwargs = _sample_inputs(spec)
    before = tuple(f for f in codegen.CFLAGS if f != "-fno-semantic-interposition")
    builds = {"before (libm fmax/fmin, interposable helpers)": dict(cflags=before, minmax_prelude=False),
              "today (toolkit.codegen defaults)": {}}
    callers = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, options in builds.items():
            art = codegen.compile_functions([loop.period], "flags_ab", Path(tmp), extra_c=loop._chunk_c(), **options)
            if not art.compiled:
                raise SystemExit(f"{label}: not compiled ({art.reason})")
            lib = _NativeLibrary(art.path, art.prefix)
            callers[label] = (_NativeCaller(lib, "chunk"), _NativeCaller(lib, "period"))
        times: dict[str, list[float]] = {label: [] for label in builds}
        first, equal = None, True
        for _ in range(int(rounds)):
            for label, pair in callers.items():
                t0 = time.perf_counter()
                out = loop.evaluate(*args, pair, **kwargs)
                times[label].append(1e3 * (time.perf_counter() - t0))
                bits = np.concatenate([out[k].ravel() for k in OUTPUTS]).view(np.uint64)
                first = bits if first is None else first
                equal &= bool(np.array_equal(bits, first))
    base = list(times)[0]
    print(f"{controller}: one 20 s Case 2 sample, {rounds} interleaved rounds")
    for label, v in times.items():
        ratio = statistics.median(a / b for a, b in zip(v, times[base]))
        print(f"  {label:48s} median {statistics.median(v):7.2f} ms   paired ratio {ratio:.3f}")
    print(f"  every output equal to the bit: {equal}")


if __name__ == "__main__":
    main(*(sys.argv[1:2] or ["pid+cbf"]), *(int(a) for a in sys.argv[2:3]))
