"""The campaign summary's vectorised pieces against the straightforward computations they
replaced, at seeded and generated inputs: the effort integrand's order, each
constraint's worst margin with NaN and infinite margins, and the compiled chunk's row binding."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from verification import constraints
from verification.summary import sample_performance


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
    bind = a.stepped_rows([(2, X, 40), (4, Y, 9)], [(3, X, 20)], 10)
    for j in (0, 1, 7):
        bind(j)
        b.bind_arg_rows(2, X, 40 * j, 40 * (j + 1))
        b.bind_arg_rows(4, Y, 9 * j, 9 * (j + 1))
        b.bind_res_rows(3, X, 20 * j, 20 * (j + 1))
        assert [a._arg[i] for i in (2, 4)] == [b._arg[i] for i in (2, 4)] and a._res[3] == b._res[3]


def test_row_margins_box_columns_are_k_c_less_the_absolute_position():
    """box_margins (column by column) and multibody_row_margins' barrier columns against
    k_c - |R_b| of the (N, 3) positions at once (a strided view, as a record's observation rows give it)."""
    rng = np.random.default_rng(5)
    O = rng.normal(size=(501, 12))
    R_b, k_c = O[:, 2:5], (0.7, 1.1, 0.4)
    demand = rng.normal(size=(501, 4)) + 3.0
    m = constraints.multibody_row_margins(R_b, O[:, 5], O[:, 6], {}, O[:, 7], demand, k_c, 6.0)
    expected = np.ascontiguousarray(np.asarray(k_c) - np.abs(R_b)).view(np.uint64)
    assert np.array_equal(np.ascontiguousarray(m[:, :3]).view(np.uint64), expected)
    assert np.array_equal(np.ascontiguousarray(constraints.box_margins(R_b, k_c)).view(np.uint64), expected)


def test_guided_batches_cover_the_indices_in_order_shrinking():
    from verification.campaign import guided_batches

    for n, workers in ((0, 2), (1, 2), (7, 1), (256, 2), (1000, 3), (100_000, 2)):
        idx = list(range(5, 5 + n))
        batches = guided_batches(idx, workers)
        assert [i for b in batches for i in b] == idx
        sizes = [len(b) for b in batches]
        assert all(1 <= s <= 64 for s in sizes) and sizes == sorted(sizes, reverse=True)
        if n >= 8 * workers:
            assert sizes[0] == min(64, n // (4 * workers)) and sizes[-1] == 1
