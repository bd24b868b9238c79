"""The campaign summary's vectorised pieces against the straightforward computations they
replaced, at seeded and generated inputs: settling per axis, the effort integrand's order, each
constraint's worst margin with NaN and infinite margins, and the compiled chunk's row binding."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from toolkit.simulation.metrics import settle_time, settle_times
from verification import constraints
from verification.summary import sample_performance


@given(arrays(np.float64, st.tuples(st.integers(1, 60), st.just(3)), elements=st.floats(-3, 3)),
       arrays(np.float64, 3, elements=st.floats(0.0, 2.0)))
@settings(max_examples=200, deadline=None)
def test_settle_times_are_settle_time_per_axis(err, band):
    t = np.arange(err.shape[0]) * 0.01
    assert settle_times(t, err, band) == [settle_time(t, err[:, i], band[i]) for i in range(3)]


def test_settle_times_edge_rows():
    t = np.arange(5) * 0.5
    err = np.zeros((5, 3))
    err[4, 0] = 1.0  # outside at the last row: never settles
    err[0, 1] = 1.0  # outside at the first row only: settles at the second
    assert settle_times(t, err, np.full(3, 0.1)) == [None, 0.5, 0.0]


def test_effort_is_the_old_integrand_at_seeded_commands():
    """trapezoid(|F - (M+m) g e3|^2): the column-wise integrand against np.sum of the squared
    difference (what sample_performance computed before), relative 1e-15."""
    rng = np.random.default_rng(11)
    for n in (2, 7, 20_001):
        t = np.arange(n) * 1e-3
        F = rng.normal(size=(n, 3)) * [2.0, 2.0, 5.0] + [0.0, 0.0, 19.6]
        R_b = rng.normal(size=(n, 3)) * 0.1
        dF = F - np.array([0.0, 0.0, 19.6])
        old = float(np.trapezoid(np.sum(dF**2, axis=1), t))
        perf = sample_performance(t, R_b, R_b[:, 0], R_b[:, 1], F, np.zeros(3), R_b[0], 19.6)
        assert math.isclose(perf["control_effort_N2s"], old, rel_tol=1e-15, abs_tol=0.0)


def _worst_before(margins, names, t):
    """constraints.worst as it was (isfinite test first, then nanargmin), margins and times only."""
    out = {}
    for j, name in enumerate(names):
        col = margins[:, j]
        if not np.isfinite(col).any():
            continue
        k = int(np.nanargmin(col))
        entry = {"min_margin": float(col[k]), "t_s": float(t[k]), "violated": bool(col[k] < 0)}
        if col[k] < 0:
            entry["first_violation_t_s"] = float(t[int(np.argmax(col < 0))])
        out[name] = entry
    return out


special = st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e-12])
value = st.one_of(st.floats(-2, 2), special)


@given(arrays(np.float64, st.tuples(st.integers(1, 30), st.integers(1, 4)), elements=value))
@settings(max_examples=300, deadline=None)
def test_worst_is_the_nan_skipping_minimum(margins):
    names = [f"c{j}" for j in range(margins.shape[1])]
    t = np.arange(margins.shape[0]) * 0.1
    got = constraints.worst(np.asfortranarray(margins), names, t)
    assert got == _worst_before(margins, names, t)


def test_stepped_rows_bind_what_the_row_calls_bind():
    """The compiled caller's vector binding writes, slot by slot, the addresses bind_arg_rows and
    bind_res_rows write."""
    from toolkit.compiled.loop import CompiledLoop  # noqa: F401  (the loop module builds the callers)
    from toolkit.compiled.native import _NativeCaller, _NativeLibrary
    from toolkit.compiled.rollout import law_controller
    from toolkit.compiled.loop import get_loop
    from toolkit.plant.system import build_system
    from toolkit.simulation.scenario import load_scenario

    sc = load_scenario("case2", ["duration_s=1"])
    loop = get_loop(build_system(sc.plant, 1.0 / sc.rates.plant_hz), law_controller(sc, "pid"), sc.rates)
    if loop.artifact is None:
        return
    lib = _NativeLibrary(loop.artifact.path, loop.artifact.prefix)
    a, b = _NativeCaller(lib, "chunk"), _NativeCaller(lib, "chunk")
    X, Y = np.zeros((400, 6)), np.zeros((90, 2))
    bind = a.stepped_rows([(2, X, 40), (4, Y, 9)], [(3, X, 20)])
    for j in (0, 1, 7):
        bind(j)
        b.bind_arg_rows(2, X, 40 * j, 40 * (j + 1))
        b.bind_arg_rows(4, Y, 9 * j, 9 * (j + 1))
        b.bind_res_rows(3, X, 20 * j, 20 * (j + 1))
        assert [a._arg[i] for i in (2, 4)] == [b._arg[i] for i in (2, 4)] and a._res[3] == b._res[3]
