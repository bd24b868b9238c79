"""Calling a CasADi Function through preallocated buffers: about 0.3 us a call, against about
20 us for a plain call with NumPy conversion (the loops of quadload call Functions per step)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import casadi as ca
import numpy as np


def bind(fn: ca.Function, args: Sequence[np.ndarray], results: Sequence[np.ndarray], keep: list) -> Callable[[], None]:
    """Bind ``fn``'s inputs and outputs to the given contiguous float64 arrays (views allowed)
    and return the call. ``keep`` holds the buffer and every bound array alive as long as the
    call is used.

    The buffer holds raw pointers only: an array bound here and dropped by its caller would be
    freed while the call still writes into it (NumPy hands that memory to the next array of its
    size: a silent overwrite, or glibc's "corrupted size vs. prev_size" at a later free). So the
    arrays are kept with the buffer, never left to the caller."""
    buf, ev = fn.buffer()
    for k, arr in enumerate(args):
        buf.set_arg(k, memoryview(arr))
    for k, arr in enumerate(results):
        buf.set_res(k, memoryview(arr))
    keep.append((buf, tuple(args), tuple(results)))
    return ev
