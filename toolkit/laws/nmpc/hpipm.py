"""HPIPM's OCP QP interior point called directly (ctypes) on the library CasADi ships.

Why not CasADi's ``conic("hpipm")``: measured on this problem (N = 40, 10 states, 3 inputs; see
:mod:`toolkit.bench.nmpc`), that interface costs about 225 us a call before HPIPM iterates: it
allocates and builds HPIPM's workspace at every call, dissects the sparse QP into stage blocks,
and boxes every variable (an infinite bound becomes +-``inf``, so the interior point carries 1,060
dummy box constraints). Here the workspace is built once, the stage data stay in HPIPM's own
column-major layout in NumPy arrays the caller fills in place (the compiled QP-data Function writes
into them through a CasADi buffer), only the real bounds are boxes, and HPIPM's soft constraints
(slacks with L1 weights ``zl``, ``zu``) carry the exact penalty.

The QP (HPIPM's notation; stage k = 0..N, every block column-major):

    min  sum_k 1/2 [u; x]^T [R S; S^T Q] [u; x] + r^T u + q^T x + zl^T sl + zu^T su (+ 1/2 Z terms)
    s.t. x_{k+1} = A_k x_k + B_k u_k + b_k
         lb - sl <= [u[idxbu]; x[idxbx]] <= ub + su,  lg - sl <= C x + D u <= ug + su,
         sl, su >= lls, lus  (a slack only on the constraints listed in idxs; others hard)

A caller binds, per field, a float64 (index fields: int32) array and the offset of each stage's
block in it (:meth:`OcpQp.bind`); HPIPM reads and writes through those pointers, so no copy is made
in Python. Fields left unbound are passed as NULL (allowed where the stage dimension is zero).
"""

from __future__ import annotations

import ctypes
import enum
import os
from collections.abc import Sequence

import casadi as ca
import numpy as np

from toolkit.errors import QuadloadError

LIBRARY = os.path.join(os.path.dirname(ca.__file__), "libhpipm.so")

# d_ocp_qp_set_all's arguments, in order (``lls``, ``lus``: the slacks' lower bounds)
INPUTS = ("A", "B", "b", "Q", "S", "R", "q", "r", "idxbx", "lbx", "ubx", "idxbu", "lbu", "ubu", "C", "D", "lg", "ug",
          "Zl", "Zu", "zl", "zu", "idxs", "idxs_rev", "lls", "lus")
INDEX_FIELDS = ("idxbx", "idxbu", "idxs", "idxs_rev")
# d_ocp_qp_sol_get_all's outputs, in order (``sl``, ``su``: the slacks)
OUTPUTS = ("u", "x", "sl", "su", "pi", "lam_lb", "lam_ub", "lam_lg", "lam_ug", "lam_ls", "lam_us")
TOLERANCES = ("tol_stat", "tol_eq", "tol_ineq", "tol_comp")


class Mode(enum.IntEnum):
    """HPIPM's ``hpipm_mode`` (its preset option sets)."""

    SPEED_ABS = 0
    SPEED = 1
    BALANCE = 2
    ROBUST = 3


class Status(enum.IntEnum):
    """HPIPM's return status."""

    SUCCESS = 0
    MAX_ITER = 1
    MIN_STEP = 2
    NAN_SOL = 3
    INCONS_EQ = 4


_LIB: ctypes.CDLL | None = None


def library() -> ctypes.CDLL:
    """The HPIPM shared library (loaded once); a QuadloadError when CasADi ships none."""
    global _LIB
    if _LIB is None:
        if not os.path.isfile(LIBRARY):
            raise QuadloadError(f"HPIPM not found: no {LIBRARY} (the CasADi wheel ships it; set nmpc.qp_solver = \"qrqp\")")
        lib = ctypes.CDLL(LIBRARY)
        size = ctypes.c_size_t
        for name in ("d_ocp_qp_dim_strsize", "d_ocp_qp_strsize", "d_ocp_qp_sol_strsize", "d_ocp_qp_ipm_arg_strsize",
                     "d_ocp_qp_ipm_ws_strsize"):
            getattr(lib, name).restype = size
        lib.d_ocp_qp_dim_memsize.restype, lib.d_ocp_qp_dim_memsize.argtypes = size, [ctypes.c_int]
        for name in ("d_ocp_qp_memsize", "d_ocp_qp_sol_memsize", "d_ocp_qp_ipm_arg_memsize"):
            getattr(lib, name).restype, getattr(lib, name).argtypes = size, [ctypes.c_void_p]
        lib.d_ocp_qp_ipm_ws_memsize.restype = size
        lib.d_ocp_qp_ipm_ws_memsize.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
        _LIB = lib
    return _LIB


GUARD_BYTE = 0xA5  # the guard pattern around every block when ``guard`` > 0 (a check of HPIPM's writes)


def _block(n: int, guard: int = 0) -> ctypes.Array:
    """n bytes (zeroed) for HPIPM; with ``guard`` > 0, inside ``guard`` bytes of GUARD_BYTE on each side."""
    n = max(int(n), 1)
    if not guard:
        return ctypes.create_string_buffer(n)
    outer = ctypes.create_string_buffer(bytes([GUARD_BYTE]) * guard + bytes(n) + bytes([GUARD_BYTE]) * guard, n + 2 * guard)
    inner = (ctypes.c_char * n).from_buffer(outer, guard)
    inner._guarded = (outer, guard)  # keeps the outer buffer alive; read by OcpQp.damaged_guards
    return inner


class OcpQp:
    """One OCP QP's dimensions, data pointers, options and workspace (built once).

    ``nx``, ``nu``, ``nbx``, ``nbu``, ``ng``, ``ns``: per stage k = 0..N (HPIPM's dimensions).
    ``mode``: :class:`Mode`; ``tol``: the four residual tolerances; ``iter_max``; ``warm_start``
    (0 cold, 1 primal guess from the solution arrays, 2 primal and dual with every multiplier and
    slack lifted to >= 0.1, 3 hot: the guess as it is, floored at the options ``lam0_min`` and
    ``t0_min``); ``dual_equalities``:
    compute the dynamics' multipliers (needed to re-check stationarity); ``options``: any other
    ``d_ocp_qp_ipm_arg_set_<name>`` (an int or a float value).

    ``solution``: another OcpQp of the same dimensions whose solution (HPIPM's ``d_ocp_qp_sol``)
    this one shares. HPIPM's solution holds more than :meth:`set_solution` writes: the constraints'
    slacks t, which a warm start (levels 1, 2) starts from. Two QPs that warm-start from each
    other's answers (the tight and the real-time QP of one SQP) must share it, or one of them
    starts from its own t of an older QP (another step, another rollout). ``guard``: bytes of
    pattern around every HPIPM block (:meth:`damaged_guards`; 0 in production).
    """

    def __init__(self, nx: Sequence[int], nu: Sequence[int], nbx: Sequence[int], nbu: Sequence[int], ng: Sequence[int],
                 ns: Sequence[int], mode: Mode, tol: float, iter_max: int, warm_start: int = 0,
                 dual_equalities: bool = True, options: dict[str, int | float] | None = None,
                 solution: "OcpQp | None" = None, guard: int = 0):
        lib = self.lib = library()
        self._guard = int(guard)
        _blk = lambda n: _block(n, self._guard)  # noqa: E731
        N = self.N = len(nx) - 1
        self.dims = {k: np.asarray(v, dtype=np.int32) for k, v in
                     (("nx", nx), ("nu", nu), ("nbx", nbx), ("nbu", nbu), ("ng", ng), ("ns", ns))}
        self._dim_arrays = [(ctypes.c_int * (N + 1))(*map(int, v)) for v in self.dims.values()]
        self.dim, self._dim_mem = _blk(lib.d_ocp_qp_dim_strsize()), _blk(lib.d_ocp_qp_dim_memsize(N))
        lib.d_ocp_qp_dim_create(N, self.dim, self._dim_mem)
        lib.d_ocp_qp_dim_set_all(*self._dim_arrays, self.dim)
        self.qp, self._qp_mem = _blk(lib.d_ocp_qp_strsize()), _blk(lib.d_ocp_qp_memsize(self.dim))
        lib.d_ocp_qp_create(self.dim, self.qp, self._qp_mem)
        lib.d_ocp_qp_set_all_zero(self.qp)  # every mask 1, every slack index -1: then only what is bound counts
        if solution is not None:
            if any(not np.array_equal(v, solution.dims[k]) for k, v in self.dims.items()):
                raise ValueError("a shared HPIPM solution needs the same dimensions")
            self.sol, self._sol_mem, self._sol_owner = solution.sol, solution._sol_mem, solution
        else:
            self.sol, self._sol_mem = _blk(lib.d_ocp_qp_sol_strsize()), _blk(lib.d_ocp_qp_sol_memsize(self.dim))
            self._sol_owner = self
            lib.d_ocp_qp_sol_create(self.dim, self.sol, self._sol_mem)
        self.arg, self._arg_mem = _blk(lib.d_ocp_qp_ipm_arg_strsize()), _blk(lib.d_ocp_qp_ipm_arg_memsize(self.dim))
        lib.d_ocp_qp_ipm_arg_create(self.dim, self.arg, self._arg_mem)
        lib.d_ocp_qp_ipm_arg_set_default(int(mode), self.arg)
        lib.d_ocp_qp_ipm_arg_set_iter_max(ctypes.byref(ctypes.c_int(int(iter_max))), self.arg)
        for name in TOLERANCES:
            getattr(lib, f"d_ocp_qp_ipm_arg_set_{name}")(ctypes.byref(ctypes.c_double(tol)), self.arg)
        lib.d_ocp_qp_ipm_arg_set_warm_start(ctypes.byref(ctypes.c_int(int(warm_start))), self.arg)
        # the dynamics' multipliers pi: the absolute formulation (SPEED_ABS) skips them by default
        lib.d_ocp_qp_ipm_arg_set_comp_dual_sol_eq(ctypes.byref(ctypes.c_int(int(dual_equalities))), self.arg)
        for name, value in (options or {}).items():  # any other d_ocp_qp_ipm_arg_set_<name>
            c_value = ctypes.c_int(value) if isinstance(value, int) else ctypes.c_double(value)
            getattr(lib, f"d_ocp_qp_ipm_arg_set_{name}")(ctypes.byref(c_value), self.arg)
        self._warm_start = int(warm_start)
        self.ws = _blk(lib.d_ocp_qp_ipm_ws_strsize())
        self._ws_mem = _blk(lib.d_ocp_qp_ipm_ws_memsize(self.dim, self.arg))
        lib.d_ocp_qp_ipm_ws_create(self.dim, self.arg, self.ws, self._ws_mem)
        self._ptrs: dict[str, ctypes.Array] = {}
        self._arrays: dict[str, np.ndarray] = {}
        self._status, self._iter = ctypes.c_int(), ctypes.c_int()
        self._set_args: list | None = None
        self._get_args: list | None = None

    def bind(self, field: str, array: np.ndarray, offsets: Sequence[int]) -> None:
        """Stage k of ``field`` lives at ``array[offsets[k]:]`` (contiguous, column-major)."""
        if field not in INPUTS and field not in OUTPUTS:
            raise ValueError(f"unknown HPIPM field {field!r}")
        dtype = np.int32 if field in INDEX_FIELDS else np.float64
        if array.dtype != dtype or not array.flags.c_contiguous:
            raise ValueError(f"HPIPM field {field!r} needs a contiguous {np.dtype(dtype).name} array")
        if len(offsets) != self.N + 1:
            raise ValueError(f"HPIPM field {field!r}: {len(offsets)} stage offsets for {self.N + 1} stages")
        base, item = array.ctypes.data, array.itemsize
        self._ptrs[field] = (ctypes.c_void_p * (self.N + 1))(*[base + item * int(o) for o in offsets])
        self._arrays[field] = array  # the pointers stay valid while the array lives
        self._set_args = self._get_args = None

    def set_all(self) -> None:
        """Copy every bound input into HPIPM's QP (one call)."""
        if self._set_args is None:
            self._set_args = [self._ptrs.get(f) for f in INPUTS] + [self.qp]
        self.lib.d_ocp_qp_set_all(*self._set_args)

    def reset(self) -> None:
        """HPIPM's solution and workspace as built: both are created again in their own memory
        (HPIPM's create zeroes it), so nothing of an earlier solve reaches the next one (a shared
        solution is reset for both QPs); the warm start level is the one built with."""
        lib = self.lib
        owner = self._sol_owner
        lib.d_ocp_qp_sol_create(owner.dim, owner.sol, owner._sol_mem)
        lib.d_ocp_qp_ipm_ws_create(self.dim, self.arg, self.ws, self._ws_mem)
        self.set_warm_start(self._warm_start)

    def solution_vector(self, field: str) -> tuple[np.ndarray, np.ndarray]:
        """(v, start): HPIPM's solution field ``field`` ("lam" or "t": the inequalities'
        multipliers or slacks, per stage [lb, lg, ub, ug, ls, us] as HPIPM orders them) in place,
        stage k's block at ``v[start[k]:start[k] + 2 nb_k + 2 ng_k + 2 ns_k]``; a write changes
        what the next warm start reads. HPIPM has no setter for t (``d_ocp_qp_sol_set_all``
        writes the multipliers, not t), so this reads ``struct d_ocp_qp_sol`` (dim, ux, pi, lam, t,
        ...) and BLASFEO's ``struct blasfeo_dvec`` (mem, pa, m, ...; 24 or 32 bytes, by BLASFEO's
        target) and checks what it read: every stage's size m, and every block inside the
        solution's memory. The view stays valid across :meth:`reset` (created again in place)."""
        fields = {"lam": 3, "t": 4}
        ptr = ctypes.c_void_p.from_address(ctypes.addressof(self.sol) + 8 * fields[field]).value
        d = self.dims
        want = [2 * int(d["nbx"][k] + d["nbu"][k]) + 2 * int(d["ng"][k]) + 2 * int(d["ns"][k]) for k in range(self.N + 1)]
        for stride in (32, 24):
            got = [ctypes.c_int.from_address(ptr + k * stride + 16).value for k in range(self.N + 1)]
            if got == want:
                break
        else:
            raise QuadloadError(f"HPIPM's solution layout is not the one expected: stage sizes of {field!r} unreadable")
        pa = np.array([ctypes.c_void_p.from_address(ptr + k * stride + 8).value for k in range(self.N + 1)])
        mem = self._sol_owner._sol_mem
        lo, hi = ctypes.addressof(mem), ctypes.addressof(mem) + ctypes.sizeof(mem)
        base = int(pa.min())
        if base < lo or any(int(a) + 8 * m > hi for a, m in zip(pa, want)) or any((int(a) - base) % 8 for a in pa):
            raise QuadloadError(f"HPIPM's solution layout is not the one expected: {field!r} outside its memory")
        n = (int(max(int(a) + 8 * m for a, m in zip(pa, want))) - base) // 8
        # from_buffer: the view holds a reference to HPIPM's memory (kept alive while it is used)
        view = np.ctypeslib.as_array((ctypes.c_double * n).from_buffer(mem, base - lo))
        return view, (pa - base) // 8

    def damaged_guards(self) -> list[str]:
        """The HPIPM blocks whose guard bytes changed (built with ``guard`` > 0): a write outside
        the memory HPIPM was given."""
        blocks = {"dim": self.dim, "dim_mem": self._dim_mem, "qp": self.qp, "qp_mem": self._qp_mem, "sol": self.sol,
                  "sol_mem": self._sol_mem, "arg": self.arg, "arg_mem": self._arg_mem, "ws": self.ws, "ws_mem": self._ws_mem}
        bad = []
        for name, blk in blocks.items():
            outer, guard = getattr(blk, "_guarded", (None, 0))
            if not guard:
                continue
            raw = bytes(outer)
            if raw[:guard] != bytes([GUARD_BYTE]) * guard or raw[guard + ctypes.sizeof(blk):] != bytes([GUARD_BYTE]) * guard:
                bad.append(name)
        return bad

    def set_warm_start(self, level: int) -> None:
        """0 cold, 1 primal guess, 2 primal and dual guess, 3 hot start (from :meth:`set_solution`)."""
        self.lib.d_ocp_qp_ipm_arg_set_warm_start(ctypes.byref(ctypes.c_int(int(level))), self.arg)

    def set_mask(self, which: str, stage: int, mask: np.ndarray) -> None:
        """``which`` in lbu, ubu, lbx, ubx, lg, ug: 1 keeps a bound, 0 drops it (a one-sided
        constraint). Masks persist across :meth:`set_all`."""
        m = np.ascontiguousarray(mask, dtype=np.float64)
        getattr(self.lib, f"d_ocp_qp_set_{which}_mask")(stage, m.ctypes.data_as(ctypes.c_void_p), self.qp)

    def solve(self) -> tuple[Status, int]:
        """Run the interior point; (status, iterations)."""
        lib = self.lib
        lib.d_ocp_qp_ipm_solve(self.qp, self.sol, self.arg, self.ws)
        lib.d_ocp_qp_ipm_get_status(self.ws, ctypes.byref(self._status))
        lib.d_ocp_qp_ipm_get_iter(self.ws, ctypes.byref(self._iter))
        return Status(self._status.value) if self._status.value in Status._value2member_map_ else Status.NAN_SOL, self._iter.value

    def set_solution(self) -> None:
        """Copy every bound output array into HPIPM's solution: the initial guess of the next
        :meth:`solve` when ``warm_start`` >= 1 (the constraints' slacks t stay as the last solve
        left them; HPIPM lifts t and the multipliers to at least 0.1 with ``warm_start`` = 2, to at
        least ``lam0_min``, ``t0_min`` with 3)."""
        self.lib.d_ocp_qp_sol_set_all(*self._outputs()[1:], self.sol)

    def get_all(self) -> None:
        """Copy the solution into every bound output (all eleven must be bound)."""
        self.lib.d_ocp_qp_sol_get_all(*self._outputs())

    def _outputs(self) -> list:
        if self._get_args is None:
            missing = [f for f in OUTPUTS if f not in self._ptrs]
            if missing:
                raise ValueError(f"HPIPM outputs not bound: {', '.join(missing)}")
            self._get_args = [self.sol] + [self._ptrs[f] for f in OUTPUTS]
        return self._get_args


def offsets(sizes: Sequence[int], start: int = 0) -> list[int]:
    """Offsets of consecutive blocks of the given sizes (one per stage)."""
    return [start + int(s) for s in np.r_[0, np.cumsum(sizes)[:-1]]]
