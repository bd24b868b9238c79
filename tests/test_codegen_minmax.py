"""C's fmax/fmin inline in generated code (toolkit.codegen.MINMAX_PRELUDE): the same bits as the
libm calls it replaces, on the special values and on seeded random pairs; the probe that turns it
on, and its place in the cache key."""

import ctypes
import ctypes.util
import math
import struct

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from toolkit import codegen


def _bits(x: float) -> int:
    return struct.unpack("<Q", struct.pack("<d", float(x)))[0]


def _libm(name: str):
    f = getattr(ctypes.CDLL(ctypes.util.find_library("m")), name)
    f.restype, f.argtypes = ctypes.c_double, [ctypes.c_double, ctypes.c_double]
    return f


def _pairs_function() -> ca.Function:
    a, b = ca.SX.sym("a", len(codegen.MINMAX_CASES)), ca.SX.sym("b", len(codegen.MINMAX_CASES))
    return ca.Function("minmax_pairs", [a, b], [ca.fmax(a, b), ca.fmin(a, b)])


def test_the_python_twin_is_what_libm_computes_here():
    """The prelude's comparisons (their Python twins) against this libm on every listed case:
    what inline_minmax checks, checked here independently of it."""
    if not codegen.inline_minmax():
        pytest.skip("this libm's fmax/fmin differ from the prelude: the prelude is not used here")
    fmax, fmin = _libm("fmax"), _libm("fmin")
    for a, b in codegen.MINMAX_CASES:
        assert _bits(codegen.prelude_fmax(a, b)) == _bits(fmax(a, b)), (a, b)
        assert _bits(codegen.prelude_fmin(a, b)) == _bits(fmin(a, b)), (a, b)
    # the cases reach each branch: a tie of signed zeros, a NaN on either side, both NaN
    assert math.copysign(1.0, codegen.prelude_fmax(-0.0, 0.0)) == 1.0
    assert codegen.prelude_fmax(math.nan, 1.0) == 1.0 and codegen.prelude_fmax(1.0, math.nan) == 1.0


@given(st.floats(allow_nan=True, allow_infinity=True), st.floats(allow_nan=True, allow_infinity=True))
@settings(max_examples=300, deadline=None)
def test_the_python_twin_agrees_with_libm_on_any_pair(a, b):
    if not codegen.inline_minmax():
        return
    assert _bits(codegen.prelude_fmax(a, b)) == _bits(_libm("fmax")(a, b))
    assert _bits(codegen.prelude_fmin(a, b)) == _bits(_libm("fmin")(a, b))


def _zero_tie(x: float, y: float) -> bool:
    return x == 0.0 and y == 0.0 and math.copysign(1.0, x) != math.copysign(1.0, y)


def test_compiled_with_the_prelude_is_compiled_with_libm_to_the_bit(tmp_path):
    """The Function compiled with the prelude gives the prelude's value (libm's, as checked above)
    on every special pair; compiled calling libm (every artifact before) it gives the same bits
    except on a tie of opposite zeros: C lets fmax return either zero, and gcc, taking fmax as
    commutative, may pass a libm call its arguments swapped (it does here). 2,420 seeded pairs:
    equal to the bit. (CasADi's virtual machine returns the first argument on such a tie.)"""
    if not codegen.inline_minmax():
        pytest.skip("this libm's fmax/fmin differ from the prelude: the prelude is not used here")
    fn = _pairs_function()
    arts = [codegen.compile_functions([fn], "minmax_pairs", tmp_path, minmax_prelude=p) for p in (True, False)]
    if not all(a.compiled for a in arts):
        pytest.skip(arts[0].reason or arts[1].reason)
    assert arts[0].key != arts[1].key
    with_prelude, with_libm = (ca.external("minmax_pairs", str(a.path)) for a in arts)
    a = np.array([p[0] for p in codegen.MINMAX_CASES])
    b = np.array([p[1] for p in codegen.MINMAX_CASES])
    twins = (codegen.prelude_fmax, codegen.prelude_fmin)
    for out_p, out_l, twin in zip(with_prelude(a, b), with_libm(a, b), twins):
        got_p, got_l = np.asarray(out_p).ravel(), np.asarray(out_l).ravel()
        for k, (x, y) in enumerate(codegen.MINMAX_CASES):
            assert _bits(got_p[k]) == _bits(twin(x, y)), (twin.__name__, x, y)
            if not _zero_tie(x, y):
                assert _bits(got_l[k]) == _bits(got_p[k]), (twin.__name__, x, y)
    rng = np.random.default_rng(7)
    for _ in range(20):  # 20 x 121 seeded pairs, a tenth of them ties
        x, y = rng.standard_normal(a.size), np.round(rng.standard_normal(a.size), 1)
        y[::10] = x[::10]
        for v, c in zip(with_prelude(x, y), with_libm(x, y)):
            assert np.array_equal(np.asarray(v).ravel().view(np.uint64), np.asarray(c).ravel().view(np.uint64))


def test_a_filtered_loop_runs_the_same_bits_with_and_without_the_prelude_and_flag(tmp_path):
    """The compiled closed loop of pid+cbf (its CBF QP clips ~700 times a period), 2 s of Case 2,
    built as before (libm's fmax/fmin, interposable helpers) and as today: every output equal."""
    if not codegen.inline_minmax():
        pytest.skip("the prelude is not used here")
    from toolkit.compiled import loop as loop_module
    from toolkit.compiled.native import _NativeCaller, _NativeLibrary
    from toolkit.compiled.rollout import disturbance_table, horizon_of, law_controller
    from toolkit.plant.system import build_system
    from toolkit.simulation.scenario import load_scenario

    sc = load_scenario("case2", ["duration_s=2"])
    ctl = law_controller(sc, "pid+cbf")
    loop = loop_module.get_loop(build_system(sc.plant, 1.0 / sc.rates.plant_hz), ctl, sc.rates)
    before = tuple(f for f in codegen.CFLAGS if f != "-fno-semantic-interposition")
    _, N = horizon_of(sc, loop.P, loop.dt)
    D, flags = disturbance_table(sc, N, loop.P, loop.dt)
    c = loop.constants(ctl.p, sc.plant, sc.inner.vector(), sc.task.yaw, ctl.dt, ctl.z_lower, ctl.z_upper)
    y0 = sc.initial_state(loop.layout, sc.plant)
    outs = []
    for options in (dict(cflags=before, minmax_prelude=False), {}):
        art = codegen.compile_functions([loop.period], "minmax_loop", tmp_path, extra_c=loop._chunk_c(), **options)
        if not art.compiled:
            pytest.skip(art.reason)
        lib = _NativeLibrary(art.path, art.prefix)
        outs.append(loop.evaluate(y0, ctl.z0, c, D, flags, N, (_NativeCaller(lib, "chunk"), _NativeCaller(lib, "period"))))
    for key in ("Y", "O", "U", "S", "K", "F", "M", "dom", "quiet"):
        assert np.array_equal(outs[0][key].view(np.uint64), outs[1][key].view(np.uint64)), key


def test_the_prelude_and_the_flags_are_in_the_key(tmp_path):
    fn = _pairs_function()
    keys = {codegen.compile_functions([fn], "minmax_pairs", tmp_path, minmax_prelude=p, cflags=f).key
            for p in (False, True) for f in (None, codegen.CFLAGS[:-3] + codegen.CFLAGS[-2:])}
    assert len(keys) == 4


def test_a_libm_that_differs_turns_the_prelude_off(monkeypatch):
    """A libm whose fmax returns the first argument on a tie (C allows either zero) is not the prelude's."""
    real_fmin = _libm("fmin")

    class Libm:
        def __init__(self, name):
            self.fmax = lambda a, b: a if (a >= b or b != b) else b
            self.fmin = real_fmin

    codegen.inline_minmax.cache_clear()
    monkeypatch.setattr(codegen.ctypes, "CDLL", Libm)
    try:
        assert codegen.inline_minmax() is False
    finally:
        monkeypatch.undo()
        codegen.inline_minmax.cache_clear()
