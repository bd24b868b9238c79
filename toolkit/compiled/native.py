"""Calling a compiled artifact's Functions: through CasADi's generated C interface with ctypes
(the call releases the GIL, so threads run samples in parallel), or through CasADi buffers (the
virtual machine, or any Function)."""

from __future__ import annotations

import ctypes
import weakref
from collections.abc import Sequence
from pathlib import Path

import casadi as ca
import numpy as np

from toolkit.errors import QuadloadError


class _BufferCaller:
    """A CasADi Function called through a buffer (the VM, or any Function)."""

    def __init__(self, fn: ca.Function):
        self._buf, self._ev = fn.buffer()
        self._keep: dict[tuple[str, int], np.ndarray] = {}

    def bind_arg(self, i: int, a: np.ndarray) -> None:
        self._keep["a", i] = a  # the buffer keeps a pointer: the array must outlive the call
        self._buf.set_arg(i, memoryview(a))

    def bind_res(self, i: int, a: np.ndarray) -> None:
        self._keep["r", i] = a
        self._buf.set_res(i, memoryview(a))

    def bind_arg_rows(self, i: int, a: np.ndarray, start: int, stop: int) -> None:
        """Rows ``start:stop`` of the C-contiguous array ``a`` as argument ``i``."""
        self.bind_arg(i, a[start:stop])

    def bind_res_rows(self, i: int, a: np.ndarray, start: int, stop: int) -> None:
        self.bind_res(i, a[start:stop])

    def stepped_rows(self, args: Sequence[tuple[int, np.ndarray, int]], results: Sequence[tuple[int, np.ndarray, int]],
                     steps: int):
        """See :meth:`_NativeCaller.stepped_rows` (here: one bind per slot)."""
        def bind(j: int) -> None:
            for i, a, n in args:
                self.bind_arg_rows(i, a, j * n, (j + 1) * n)
            for i, a, n in results:
                self.bind_res_rows(i, a, j * n, (j + 1) * n)
        return bind

    def __call__(self) -> None:
        self._ev()


class _NativeLibrary:
    """A compiled artifact opened with ctypes: calls release the GIL."""

    def __init__(self, path: Path, prefix: str):
        self.ctypes = ctypes
        self.lib = ctypes.CDLL(str(path))
        int_size = getattr(self.lib, f"{prefix}_casadi_int_size")
        int_size.restype = ctypes.c_int
        self.int_type = {8: ctypes.c_int64, 4: ctypes.c_int32}[int_size()]
        self.np_int = {8: np.int64, 4: np.int32}[int_size()]


class _NativeCaller:
    """One exported Function of a compiled artifact, called through CasADi's generated C interface
    ``name(arg, res, iw, w, mem)`` with its own work arrays (one caller per thread)."""

    def __init__(self, native: _NativeLibrary, name: str):
        ct, lib = native.ctypes, native.lib
        self._fn = getattr(lib, name)
        self._fn.restype = ct.c_int
        self._fn.argtypes = [ct.c_void_p, ct.c_void_p, ct.c_void_p, ct.c_void_p, ct.c_int]
        work = getattr(lib, f"{name}_work")
        sizes = [native.int_type() for _ in range(4)]
        work(*[ct.byref(x) for x in sizes])
        n_arg, n_res, n_iw, n_w = (int(x.value) for x in sizes)
        self._arg = (ct.c_void_p * max(n_arg, 1))()
        self._res = (ct.c_void_p * max(n_res, 1))()
        self._iw = np.zeros(max(n_iw, 1), dtype=native.np_int)
        self._w = np.zeros(max(n_w, 1))
        self._iw_address, self._w_address = self._iw.ctypes.data, self._w.ctypes.data  # read once: microseconds each
        # the pointer arrays as NumPy views: stepped_rows writes many slots in one vector operation
        self._arg_view = np.frombuffer(self._arg, dtype=np.uintp)
        self._res_view = np.frombuffer(self._res, dtype=np.uintp)
        self._keep: dict[tuple[str, int], np.ndarray] = {}
        self._base: dict[tuple[str, int], tuple[np.ndarray, int]] = {}  # slot -> (array, its address): bound rows
        checkout, release = getattr(lib, f"{name}_checkout"), getattr(lib, f"{name}_release")
        checkout.restype = ct.c_int
        release.argtypes = [ct.c_int]
        self._mem = checkout()
        weakref.finalize(self, release, self._mem)

    def bind_arg(self, i: int, a: np.ndarray) -> None:
        self._keep["a", i] = a
        self._arg[i] = a.ctypes.data

    def bind_res(self, i: int, a: np.ndarray) -> None:
        self._keep["r", i] = a
        self._res[i] = a.ctypes.data

    def _row_address(self, slot: tuple[str, int], a: np.ndarray, start: int) -> int:
        # the array's address is read once per array bound to the slot (a.ctypes.data costs
        # microseconds; a chunked run binds the same arrays' rows hundreds of times)
        hit = self._base.get(slot)
        if hit is None or hit[0] is not a:
            if not a.flags.c_contiguous:
                raise QuadloadError("rows can only be bound from a C-contiguous array")
            hit = self._base[slot] = (a, a.ctypes.data)
        return hit[1] + start * a.strides[0]

    def bind_arg_rows(self, i: int, a: np.ndarray, start: int, stop: int) -> None:
        """Rows ``start:stop`` of the C-contiguous array ``a`` as argument ``i`` (``a`` is kept alive)."""
        self._arg[i] = self._row_address(("a", i), a, start)

    def bind_res_rows(self, i: int, a: np.ndarray, start: int, stop: int) -> None:
        """Rows ``start:stop`` of the C-contiguous array ``a`` as result ``i`` (``a`` is kept alive)."""
        self._res[i] = self._row_address(("r", i), a, start)

    def stepped_rows(self, args: Sequence[tuple[int, np.ndarray, int]], results: Sequence[tuple[int, np.ndarray, int]],
                     steps: int):
        """A binder of rows that advance by a fixed count a step: ``args`` and ``results`` list
        (slot, C-contiguous array, rows per step); ``bind(j)`` (0 <= j < ``steps``) binds rows
        ``j n .. (j + 1) n`` of each array to its slot, as ``bind_arg_rows``/``bind_res_rows`` would,
        from a table of every step's addresses made here: one vector write per kind (a chunked run
        binds thirteen slots a chunk; those calls were a third of its Python time). The arrays are
        kept alive with the caller until a slot is bound again."""
        writes = []
        for kind, items, view in (("a", args, self._arg_view), ("r", results, self._res_view)):
            if not items:
                continue
            for i, a, _ in items:
                if not a.flags.c_contiguous:
                    raise QuadloadError("rows can only be bound from a C-contiguous array")
                self._keep[kind, i] = a
                self._base.pop((kind, i), None)  # the row-address cache of that slot no longer holds
            base = np.array([a.ctypes.data for _, a, _ in items], dtype=np.uintp)
            step = np.array([n * a.strides[0] for _, a, n in items], dtype=np.uintp)
            table = base + np.arange(max(steps, 0), dtype=np.uintp)[:, None] * step  # (steps, slots)
            writes.append((view, np.array([i for i, _, _ in items], dtype=np.intp), table))

        def bind(j: int) -> None:
            for view, idx, table in writes:
                view[idx] = table[j]
        return bind

    def __call__(self) -> None:
        if self._fn(self._arg, self._res, self._iw_address, self._w_address, self._mem):
            raise QuadloadError("the compiled closed loop returned an error")
