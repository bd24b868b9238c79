"""Optimisation-based design: known answers, gradients, and bad input."""

from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

from toolkit.errors import QuadloadError
from toolkit.laws.lqr import hover_point
from toolkit.model.linearise import design_jacobians
from toolkit.simulation.scenario import load_scenario
from toolkit.tuning.optimise import gradient_tune


def _rollout_cost(A, B, Q, R, x0s, T, dt):
    """J(K) = sum over x0 of the integral of x^T Q x + u^T R u, u = -K x, RK4 (cost as a state)."""
    n, m = B.shape
    k = ca.MX.sym("K", m * n)
    K = ca.reshape(k, m, n)
    x, c = ca.MX.sym("x", n), ca.MX.sym("c")

    def f(xx):
        u = -K @ xx
        return ca.vertcat(A @ xx + B @ u, ca.bilin(Q, xx, xx) + ca.bilin(R, u, u))

    s = ca.vertcat(x, c)
    k1 = f(s[:n])
    k2 = f(s[:n] + dt / 2 * k1[:n])
    k3 = f(s[:n] + dt / 2 * k2[:n])
    k4 = f(s[:n] + dt * k3[:n])
    nxt = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    step = ca.Function("step", [s, k], [nxt])
    roll = step.mapaccum(int(round(T / dt)))
    total = 0
    for x0 in x0s:
        out = roll(ca.vertcat(ca.DM(x0), 0), k)
        total += out[-1, -1]
    return ca.Function("J", [k], [total])


def test_tuning_a_state_feedback_recovers_the_lqr_gain():
    """Known answer: on a linear plant (the design model's x-alpha subsystem linearised at hover)
    with a quadratic cost, summed over initial states that span the state space, the tuned static
    gain is the Riccati gain, to 1 %."""
    from toolkit.model.design import design_model
    from toolkit.model.layouts import DESIGN
    from toolkit.model.params import load_plant_params

    p = load_plant_params()
    d = design_model()
    x_ref, F_ref, pd = hover_point(d, p, np.zeros(3))
    A, B = design_jacobians(d, x_ref, F_ref, pd)
    idx = [DESIGN.R_b.start, DESIGN.alpha, DESIGN.R_b_dot.start, DESIGN.alpha_dot]
    A, B = A[np.ix_(idx, idx)], B[idx, :1]
    Q, R = np.diag([1.0, 5.0, 0.5, 0.2]), np.array([[0.5]])
    K_lqr = np.linalg.solve(R, B.T @ scipy.linalg.solve_continuous_are(A, B, Q, R))
    J = _rollout_cost(ca.DM(A), ca.DM(B), ca.DM(Q), ca.DM(R), list(np.eye(4)), T=25.0, dt=0.01)
    K0 = 0.5 * K_lqr.ravel(order="F") + np.array([0.3, -0.5, 0.2, 0.1])
    res = gradient_tune(J, None, K0, np.full(4, -50.0), np.full(4, 50.0), max_iter=200, tol=1e-12)
    K = res.theta.reshape(1, 4, order="F")
    assert np.abs(K - K_lqr).max() <= 0.01 * np.abs(K_lqr).max(), (K, K_lqr)
    assert res.iterations > 0 and res.evaluations > 0


@pytest.mark.parametrize("override, message", [
    ("design.proposed.k_b=[0.8, 0.9]", "excludes the starting gain k_b\\[0\\] = 0.7"),
    ("design.proposed.k_d=[1.0, 1.0]", "empty range"),
    ("design.w_swing=-1", "'design.w_swing' = -1 is out of range: must be >= 0"),
])
def test_bad_design_tables(override, message):
    from toolkit.tuning.spec import design_spec

    with pytest.raises(QuadloadError, match=message):
        design_spec(load_scenario("case1", [override]), "proposed")


SHORT = ['design.scenarios=["case1"]', "design.perturbations=0", "design.duration_s=2"]


@pytest.mark.parametrize("controller", ["proposed", "pid", "lqr"])
def test_rollout_gradient_matches_central_differences(controller):
    """d J / d theta (reverse-mode AD through the rollouts, chained with dc/dtheta: the affine map,
    or for the LQR central differences of its Riccati construction) against central differences
    of the same rollout cost, at two seeded gain vectors: 1e-5 relative."""
    from toolkit.tuning.gradient import GradientObjective
    from toolkit.tuning.objective import Objective
    from toolkit.tuning.spec import design_spec

    sc = load_scenario("case1", SHORT)
    spec = design_spec(sc, controller)
    go = GradientObjective(Objective(sc, spec), compile=False)
    lo, hi = spec.bounds()
    rng = np.random.default_rng(11)
    for _ in range(2):
        theta = np.clip(spec.start() + 0.005 * rng.uniform(-1, 1, spec.size) * (hi - lo), lo, hi)
        g = go.gradients(theta)[0]
        for k in rng.choice(spec.size, 3, replace=False):
            h = 1e-6 * max(1.0, abs(theta[k]))
            e = np.zeros(spec.size)
            e[k] = h
            fd = (go.values(theta + e)[0] - go.values(theta - e)[0]) / (2 * h)
            assert abs(g[k] - fd) <= 1e-5 * max(abs(fd), 1e-3 * np.abs(g).max()), (k, g[k], fd)


@pytest.mark.parametrize("controller", ["proposed", "lqr"])
def test_adjoint_sweep_equals_reverse_mode_through_the_whole_rollout(controller):
    """The hand-built discrete adjoint (one period's reverse derivative at a time, backwards over
    the stored states) gives d(J, the four soft minima)/dc equal to CasADi's Jacobian of the same
    rollout graph (reverse mode through mapaccum), every case, at the start and a seeded point:
    1e-12 relative per output."""
    import casadi as ca

    from toolkit.tuning.gradient import GradientObjective
    from toolkit.tuning.objective import Objective
    from toolkit.tuning.spec import design_spec

    sc = load_scenario("case1", ['design.scenarios=["case1"]', "design.perturbations=1", "design.duration_s=0.5"])
    spec = design_spec(sc, controller)
    go = GradientObjective(Objective(sc, spec), compile=False)
    lo, hi = spec.bounds()
    c = ca.MX.sym("c", go.loop.C.size)
    for theta in (spec.start(), np.clip(spec.start() + 0.01 * np.random.default_rng(5).uniform(-1, 1, spec.size) * (hi - lo), lo, hi)):
        C = go._C(theta)
        _, trajectories = go._case_values(theta, C)
        cases = list(range(C.shape[1]))
        every, _ = go._per_case(C, [(k, tuple(range(5))) for k in cases], trajectories)  # one sweep, five outputs
        one_by_one, _ = go._per_case(C, [(k, (j,)) for k in cases for j in range(5)], trajectories)  # five sweeps
        for k in cases:
            for got in (every[k], np.vstack(one_by_one[5 * k:5 * k + 5])):
                y0, z0, task = go._case_inputs[k]
                out = go.case_function(y0, z0, c, task)
                ref = np.array(ca.Function("reverse_through_mapaccum", [c], [ca.jacobian(ca.vertcat(out[0], out[2]), c)])(C[:, k]))
                scale = np.abs(ref).max(axis=1)
                assert np.all(scale > 0)
                assert np.all(np.abs(got - ref).max(axis=1) <= 1e-12 * scale), (k, np.abs(got - ref).max(axis=1) / scale)


@pytest.mark.parametrize("controller", ["proposed", "lqr"])
def test_differentiated_constraints_take_the_exact_values(controller):
    """The defect behind 'the gradient result fails the exact re-check': the graph gave the
    optimiser soft minima (up to 0.8 deg of swing and 0.08 N of rotor margin below the true
    worst). Its constraint values are now the exact ones of Objective.evaluate, stability included."""
    from toolkit.tuning.gradient import SMOOTH_CONSTRAINTS, GradientObjective
    from toolkit.tuning.objective import CONSTRAINT_NAMES, Objective
    from toolkit.tuning.spec import design_spec

    sc = load_scenario("case1", ['design.scenarios=["case1"]', "design.perturbations=1", "design.duration_s=2"])
    spec = design_spec(sc, controller)
    objective = Objective(sc, spec)
    go = GradientObjective(objective, compile=False)
    lo, hi = spec.bounds()
    for theta in (spec.start(), np.clip(spec.start() + 0.02 * (hi - lo), lo, hi)):
        J, g = go.values(theta)
        J_exact, g_exact = objective.evaluate(theta)
        exact = dict(zip(CONSTRAINT_NAMES, g_exact))
        assert np.allclose(g, [exact[k] for k in SMOOTH_CONSTRAINTS], rtol=0, atol=1e-9), (g, g_exact)
        assert J == pytest.approx(J_exact, rel=2e-3)  # the cost: |.| smoothed, rectangle rule
        # the SQP's re-check of an iterate: the graph's exact cost (trapezoid, |.| unsmoothed, the
        # last row's held force) and worst values, the exact rollouts' own numbers
        before = go.exact_from_graph
        J_graph, g_graph = go.exact(theta)
        assert go.exact_from_graph == before + 1 and go.exact_rollouts == 0
        assert J_graph == pytest.approx(J_exact, rel=1e-9, abs=0)
        assert np.allclose(g_graph, g_exact, rtol=0, atol=1e-9), (g_graph, g_exact)


def test_an_iterate_whose_run_may_stop_is_rechecked_on_the_exact_rollouts():
    """The graph runs every case to the end; the exact rollouts stop at a stop rule. A limit the
    run crosses (swing 20 deg: Case 1's payload swings to 25 deg at the start's gains) must send the re-check to the exact
    rollouts (status 'finished' -1 and the missing time charged), not give the graph's numbers."""
    from toolkit.tuning.gradient import GradientObjective
    from toolkit.tuning.objective import CONSTRAINT_NAMES, Objective
    from toolkit.tuning.spec import design_spec

    sc = load_scenario("case1", ['design.scenarios=["case1"]', "design.perturbations=0", "design.duration_s=2"])
    spec = design_spec(sc, "lqr")
    objective = Objective(sc, spec, overrides=("limits.max_swing_deg=20",))  # the cases' scenarios take it
    go = GradientObjective(objective, compile=False)
    J, g = go.exact(spec.start())
    assert go.exact_rollouts == 1 and go.exact_from_graph == 0
    J_exact, g_exact = objective.evaluate(spec.start())
    assert dict(zip(CONSTRAINT_NAMES, g))["finished"] == -1.0
    assert J == J_exact and np.array_equal(g, g_exact)


def test_tuned_gains_improve_and_hold_on_the_reference_plant(tmp_path):
    """Tuning (gradient-based, a small budget) lowers the objective from the paper's gains and
    every constraint holds when re-simulated on the pin.aba loop; the overlay works with --gains."""
    from toolkit.tuning.tune import tune, write_outputs

    rec = tune("case1", "proposed", SHORT[:2] + ["design.duration_s=6", "design.max_iter=8"], log=lambda s: None)
    assert rec["improved"] and rec["feasible"]
    assert rec["tuned"]["J"] < rec["start"]["J"]
    assert min(rec["reference_recheck"]["constraints"].values()) >= 0
    overlay, _ = write_outputs(rec, tmp_path)
    sc = load_scenario("case1", gains=[overlay])
    assert sc.tables["controller"]["k_b"] == pytest.approx(rec["tuned"]["gains"]["controller"]["k_b"])


def test_derivative_free_tuning_of_the_lqr():
    from toolkit.tuning.tune import tune

    rec = tune("case2", "lqr", ['design.scenarios=["case2"]', "design.perturbations=0", "design.duration_s=4",
                                "design.generations=2", "design.popsize=2"], method="de", log=lambda s: None)
    assert rec["solvers"][-1]["method"] == "differential_evolution"
    assert rec["solvers"][-1]["evaluations"] > 10
    assert rec["tuned"]["J"] <= rec["start"]["J"]


def test_infeasible_constraints_are_reported_with_the_closest_point(tmp_path):
    """Case 2 releases the payload at 22.5 deg: a 1 deg swing bound cannot hold for any gains."""
    from toolkit.tuning.tune import tune, write_outputs

    rec = tune("case2", "lqr", ['design.scenarios=["case2"]', "design.perturbations=0", "design.duration_s=2",
                                "design.generations=1", "design.popsize=1", "design.max_swing_deg=1"], method="de", log=lambda s: None)
    assert not rec["feasible"]
    with pytest.raises(QuadloadError, match="no lqr gains within the bounds satisfy every constraint: the closest point found violates 'swing'"):
        write_outputs(rec, tmp_path)
    assert (tmp_path / "design_lqr.infeasible.json").is_file()
    assert not (tmp_path / "lqr.toml").exists()


SHIPPED = Path(__file__).resolve().parents[1] / "examples" / "gains" / "tuned"
LIVE = SHIPPED.parent / "live"


def test_the_shipped_overlays_carry_their_provenance_and_fronts():
    """examples/gains/tuned: one overlay per tunable controller, each saying which command made it
    (seed, objective, date, version) and loading as --gains; fronts with >= 8 feasible points each."""
    import json
    import tomllib

    from toolkit.tuning.spec import tunable_names

    fronts = json.loads((SHIPPED / "fronts.json").read_text())
    for name in tunable_names():
        meta = tomllib.loads((SHIPPED / f"{name}.toml").read_text())["meta"]
        assert meta["command"].startswith("quadload design ") and meta["controller"] == name
        assert {"seed", "objective_start", "objective_tuned", "objective_reference", "date", "quadload_version"} <= set(meta)
        record = json.loads((SHIPPED / f"design_{name}.json").read_text())
        assert record["feasible"] and min(record["tuned"]["constraints"].values()) >= 0
        if min(record["start"]["constraints"].values()) >= 0:  # from an infeasible start feasibility may cost
            assert meta["objective_tuned"] < meta["objective_start"]
        load_scenario("case1", gains=[SHIPPED / f"{name}.toml"])
        tuned = [p for p in fronts[name]["points"] if p.get("w_swing") is not None]
        assert len(tuned) >= 8, (name, len(tuned))


def test_a_shipped_overlay_regenerates_from_its_recorded_command(tmp_path):
    """examples/gains/live/proposed.toml (the demo's live tuning) made again by the command its
    [meta] records, with the same seed and budget: SQP and the compiled rollouts are
    deterministic, so the gains and the objective agree to 1e-6 relative (rounding only, should
    a different CPU's -march=native build order an operation differently)."""
    import shlex
    import tomllib

    from toolkit.cli import main

    shipped = tomllib.loads((LIVE / "proposed.toml").read_text())
    argv = shlex.split(shipped["meta"]["command"])[1:]
    argv[argv.index("--out") + 1] = str(tmp_path)
    assert main(argv) == 0
    again = tomllib.loads((tmp_path / "proposed.toml").read_text())
    assert again["meta"]["objective_tuned"] == pytest.approx(shipped["meta"]["objective_tuned"], rel=1e-6)
    for section, table in shipped.items():
        if section != "meta":
            for key, value in table.items():
                assert np.allclose(again[section][key], value, rtol=1e-6, atol=0), (section, key)


def test_the_pareto_sweep_starts_at_the_tables_weight_and_walks_outwards():
    """Continuation: the table's weight from the scenario's gains, each other from its neighbour."""
    from toolkit.tuning.pareto import sweep_order

    assert sweep_order([0.1, 0.5, 1, 2, 10], 1.0) == [(1.0, None), (2.0, 1.0), (10.0, 2.0), (0.5, 1.0), (0.1, 0.5)]
    assert sweep_order([5, 0.2], 1.0) == [(0.2, None), (5.0, 0.2)]  # the nearest weight stands in for the table's


@pytest.mark.parametrize("controller", ["proposed", "energy", "pid", "lqr"])
def test_gains_set_on_edited_tables_alone_equal_a_full_validation(controller):
    """with_theta's fast path (only the law's table and [inner_loop] checked again) gives the
    scenario a full scenario_from_mapping gives, at seeded points of the design bounds; a gain
    out of its table's range is refused by both."""
    import copy
    import dataclasses

    from toolkit.simulation.scenario import scenario_from_mapping, set_key
    from toolkit.tuning.objective import with_theta
    from toolkit.tuning.spec import design_spec

    rng = np.random.default_rng(7)
    for case in ("case1", "case2"):
        sc = load_scenario(case)
        spec = design_spec(sc, controller)
        lo, hi = spec.bounds()
        for _ in range(3):
            theta = lo + (hi - lo) * rng.uniform(size=lo.size)
            fast = with_theta(sc, spec, theta)
            raw = copy.deepcopy(dict(sc.raw))
            for key, value in spec.overrides(theta):
                if key.startswith("inner_loop."):
                    current = list(raw["inner_loop"][key.split(".", 1)[1]])
                    current[0] = current[1] = value
                    value = current
                set_key(raw, key, value, source="design")
            full = scenario_from_mapping(raw, sc.path)
            assert fast.raw == full.raw and fast.tables == full.tables and fast.inner == full.inner
            for f in dataclasses.fields(full):
                assert repr(getattr(fast, f.name)) == repr(getattr(full, f.name)), f.name
            assert fast.digest() == full.digest()
            for table in {key.split(".")[0] for key, _ in spec.overrides(theta)}:  # edited: copies, never the original's
                assert fast.raw[table] is not sc.raw[table] and fast.raw[table] != sc.raw[table]
    # an inner-loop gain out of InnerLoopGains' range: refused on the fast path too
    sc = load_scenario("case1")
    spec = design_spec(sc, "proposed")
    bad, k = spec.start().copy(), 0
    for v in spec.variables:
        if v.key.startswith("inner_loop."):
            bad[k] = -1.0  # a negative attitude gain
            break
        k += v.size
    else:
        pytest.fail("the proposed law's design vector has no inner-loop gain")
    with pytest.raises(QuadloadError, match="inner_loop|k_"):
        with_theta(sc, spec, bad)


def test_the_compiled_design_graph_is_the_virtual_machines_to_the_bit():
    """The live tuning's graph (its rollout values, exact re-check numbers and adjoint gradients),
    compiled (2.8 MB of C, above toolkit.codegen.SPLIT_BYTES: as translation units), against CasADi's
    virtual machine at two seeded gain vectors: equal to the bit. (Before toolkit.codegen.NO_FUSED_FLAGS
    they were 2.8e-13 apart here: GCC's vectorizer fused multiplies and adds.)"""
    from toolkit.tuning.gradient import GradientObjective
    from toolkit.tuning.objective import Objective
    from toolkit.tuning.spec import design_spec

    sc = load_scenario("case1", ['design.scenarios=["case1"]', "design.perturbations=0", "design.duration_s=6"])
    spec = design_spec(sc, "proposed")
    compiled, vm = GradientObjective(Objective(sc, spec)), GradientObjective(Objective(sc, spec), compile=False)
    if compiled.compile_info is None or not compiled.compile_info.compiled:
        pytest.skip("no compiler here")
    lo, hi = spec.bounds()
    rng = np.random.default_rng(3)
    for _ in range(2):
        theta = np.clip(spec.start() + 0.01 * rng.uniform(-1, 1, spec.size) * (hi - lo), lo, hi)
        a = np.concatenate([[compiled.values(theta)[0]], compiled.values(theta)[1], compiled.gradients(theta)[0],
                            compiled.gradients(theta)[1].ravel(), compiled.exact(theta)[1]])
        b = np.concatenate([[vm.values(theta)[0]], vm.values(theta)[1], vm.gradients(theta)[0],
                            vm.gradients(theta)[1].ravel(), vm.exact(theta)[1]])
        assert np.array_equal(a.view(np.uint64), b.view(np.uint64)), np.abs(a - b).max()
