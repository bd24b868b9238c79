"""The compiled closed loop (toolkit.compiled) against the pin.aba reference loop.

Compiled artifacts are cached (``$QUADLOAD_CACHE`` or ``.cache/quadload``): the first session on
a clean clone compiles four loops (a few seconds each), later sessions load them.
"""

import dataclasses
import json
import pickle

import casadi as ca
import numpy as np
import pytest

from toolkit import compiled, errors
from toolkit.codegen import compile_functions
from toolkit.compiled import BatchRunner, CompiledLoop, SampleSummaries, disturbance_table, rollout, rollout_batch
from toolkit.compiled.replay import first_stop, valid_periods
from toolkit.errors import QuadloadError
from toolkit.laws import make_controller
from toolkit.laws.base import CasadiLawController
from toolkit.laws.contract import ExitStatus
from toolkit.laws.energy import ENERGY_P
from toolkit.model.layouts import OBS
from toolkit.model.reference import REFERENCE
from toolkit.plant.forces import RUNTIME_PLANT
from toolkit.plant.twin import build_twin_plant
from toolkit.simulation.disturbances import Disturbance
from toolkit.simulation.loop import simulate
from toolkit.simulation.run import run_scenario, system_for
from toolkit.simulation.scenario import load_scenario

LAWS = ("proposed", "energy", "pid", "lqr")


def _diff(a, b) -> float:
    """Largest |a - b|, NaN where exactly one side is NaN (both NaN: equal)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = np.where(np.isnan(a) & np.isnan(b), 0.0, np.abs(a - b))
    return float(np.max(d, initial=0.0)) if not np.isnan(d).any() else float("nan")


def assert_same(ref, got, tol=1e-8):
    """Same record: status, reason, length, and every array to ``tol``."""
    assert got.status is ref.status
    assert got.reason == ref.reason
    assert got.t.shape == ref.t.shape
    for name in ("t", "state", "obs", "force_command", "rotor_command", "cable_tension", "payload_position",
                 "payload_velocity", "set_point"):
        a, b = getattr(ref, name), getattr(got, name)
        assert a.shape == b.shape, name
        assert _diff(a, b) <= tol, name
    assert set(got.signals) == set(ref.signals)
    for name, arr in ref.signals.items():
        if name != "controller_time_s":
            assert _diff(arr, got.signals[name]) <= tol, name


def _short(case: str) -> list[str]:
    # Case 3's pulse starts at 10.5 s: run past it; the others are cut to 3 s in the default suite
    return ["duration_s=11"] if case == "case3" else ["duration_s=3"]


@pytest.mark.parametrize("case", ["case1", "case2", "case3"])
@pytest.mark.parametrize("law", LAWS)
def test_compiled_matches_reference(case, law):
    """Compiled loop vs the pin.aba reference loop, same integrator and rates: the same record
    (every array <= 1e-8, same status and reason), Cases 1-3 (shortened), each law."""
    sc = load_scenario(case, _short(case))
    r = rollout(sc, law)
    assert r.engine == "compiled"
    assert_same(run_scenario(sc, law), r.trajectory)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["case1", "case2", "case3"])
@pytest.mark.parametrize("law", LAWS)
def test_compiled_matches_reference_full_cases(case, law):
    """The issue's acceptance test: the full 30 s Cases 1-3, each law, <= 1e-8."""
    sc = load_scenario(case)
    assert_same(run_scenario(sc, law), rollout(sc, law).trajectory)


@pytest.mark.parametrize("case, law, seconds", [("case3", "proposed", 10.8), ("case2", "pid+cbf", 2.0)])
def test_virtual_machine_gives_the_compiled_answers(case, law, seconds):
    """compile=False (CasADi's VM) runs the same Functions: the same record as compiled, to the bit.
    (With GCC 12's SLP vectorizer free to form vfmaddsub, as -ffp-contract=off alone left it, these
    were 3e-14 apart: toolkit.codegen.NO_FUSED_FLAGS.)"""
    sc = load_scenario(case, [f"duration_s={seconds}"])
    a, b = rollout(sc, law), rollout(sc, law, compile=False)
    assert (a.engine, b.engine) == ("compiled", "casadi-vm")
    assert_same(a.trajectory, b.trajectory, tol=0.0)
    for name in ("state", "obs", "force_command", "rotor_command"):  # and the signs of zeros, NaN where NaN
        assert np.array_equal(getattr(a.trajectory, name).view(np.uint64), getattr(b.trajectory, name).view(np.uint64)), name


@pytest.mark.parametrize("overrides, disturbance, law, status, words", [
    (["limits.max_position_error_m=3"], None, "pid", ExitStatus.DIVERGED, "from the set point"),  # at t = 0
    (["limits.max_tilt_deg=12", "duration_s=1"], None, "lqr", ExitStatus.DIVERGED, "tilt"),
    (["limits.max_speed_m_s=1", "duration_s=1"], None, "pid", ExitStatus.DIVERGED, "speed"),
    (["task.k_c=5,5,2.02", "duration_s=10"], None, "proposed", ExitStatus.CONSTRAINT_VIOLATED, "barrier box left"),
    (["duration_s=2"], ("quad", 25.0), "energy", ExitStatus.CONSTRAINT_VIOLATED, "swing"),
    (["duration_s=2", "plant.cable.min_length=0.6"], ("payload", 10.0), "lqr", ExitStatus.CONSTRAINT_VIOLATED, "cable length"),
])
def test_stops_match_reference(overrides, disturbance, law, status, words):
    """Each stopping condition, found after the fact by scanning, stops at the reference loop's
    row with its status and reason, and the kept rows are the same (hold at the last row too)."""
    case = "case2" if disturbance else "case1"
    sc = load_scenario(case, overrides)
    if disturbance:
        body, f = disturbance
        force = (f, 0.0, 0.0) if body == "quad" else (0.0, 0.0, f)
        sc = dataclasses.replace(sc, disturbances=(Disturbance(body, 0.5, 0.3 if body == "payload" else 1.0, force),))
    ref = run_scenario(sc, law)
    assert ref.status is status and words in ref.reason
    assert_same(ref, rollout(sc, law).trajectory)


def test_a_stopped_run_is_not_computed_past_its_stop(monkeypatch):
    """The compiled loop stops computing at the chunk where the run stopped, and its record is
    the one the whole horizon gives (every stop rule is pointwise in time)."""
    sc = load_scenario("case1", ["task.k_c=5,5,2.02", "duration_s=20"])
    rows = {}
    evaluate = CompiledLoop.evaluate

    def counted(label, whole):
        def run(self, *args, **kwargs):
            out = evaluate(self, *args[:8]) if whole else evaluate(self, *args, **kwargs)
            rows[label] = out["rows"]
            return out
        return run

    monkeypatch.setattr(CompiledLoop, "evaluate", counted("early", whole=False))
    early = rollout(sc, "proposed")
    monkeypatch.setattr(CompiledLoop, "evaluate", counted("whole", whole=True))  # no 'stopped': the whole horizon
    full = rollout(sc, "proposed")
    assert early.trajectory.status is ExitStatus.CONSTRAINT_VIOLATED
    assert_same(full.trajectory, early.trajectory, tol=0.0)
    for label, values in full.monitors.items():
        assert np.array_equal(values, early.monitors[label])
    assert rows["whole"] >= 20 * 1000  # the whole horizon computed (to the last control period) ...
    assert early.trajectory.t.size <= rows["early"] <= early.trajectory.t.size + 1000  # ... or up to the stop's chunk


def _nan_law_controller(sc, system):
    """PID whose force turns NaN once the quad is 0.5 m along x: the reference raises
    NON_FINITE at that control step, with the bad command in its record."""
    base = make_controller("pid", sc)
    obs, z, p = ca.SX.sym("obs", OBS.size), ca.SX.sym("z", base.z0.size), ca.SX.sym("p", base.p.size)
    F, zdot = base.law(obs, z, p)
    F = ca.if_else(obs[OBS.R_b][0] > 0.5, np.nan, 1.0) * F
    law = ca.Function("pid_nan_law", [obs, z, p], [F, zdot], ["obs", "z", "p"], ["F", "z_dot"])
    spec = dataclasses.replace(base.spec, name="pid_nan", law=lambda: law)
    return CasadiLawController(spec, base.params, base.dt)


def test_non_finite_force_stops_like_the_reference():
    sc = load_scenario("case1", ["duration_s=4"])
    system = system_for(sc)
    ref = run_scenario(sc, _nan_law_controller(sc, system), system)
    assert ref.status is ExitStatus.NON_FINITE and "non-finite force command" in ref.reason
    got = rollout(sc, _nan_law_controller(sc, system), compile=False).trajectory
    assert np.isnan(got.force_command[-1]).all()
    assert_same(ref, got)


def test_first_stop_order_within_a_row():
    """Synthetic rows: a non-finite next state at row i stops at i (the plant's reason, one
    step later), before the observation at i + 1 that it makes non-finite."""
    sc = load_scenario("case1", ["duration_s=0.02"])
    ctl = make_controller("proposed", sc)
    n, P, dt = 21, 5, 1e-3
    O = np.zeros((25, OBS.size))
    O[:, OBS.R_b] = sc.task.set_point
    O[:, OBS.L] = 1.0
    Y = np.zeros((25, 22))
    F = np.ones((5, 3))
    dom = np.ones((5, 3))
    Y[8], O[8] = np.nan, np.nan
    stop = first_stop(O, Y, F, dom, ctl, sc, 0.1, n, P, dt)
    assert (stop.last, stop.status, stop.kind) == (7, ExitStatus.NON_FINITE, "plant")
    assert stop.reason == "t = 0.008 s: the plant state is not finite"
    assert valid_periods(stop, P) == 2  # control rows 0 and 5 ran
    dom[1, 2] = -1e-3  # the domain at row 5 comes first; confirmed by the controller's own check
    O[5, OBS.R_b.start + 2] = sc.task.k_c[2] + 1e-3
    stop = first_stop(O, Y, F, dom, ctl, sc, 0.1, n, P, dt)
    assert (stop.last, stop.kind) == (5, "domain") and stop.reason.startswith("t = 0.005 s: barrier box left: |z|")


def test_disturbance_table_rounds_like_the_reference():
    sc = load_scenario("case3")
    D, flags = disturbance_table(sc, 2200, 5, 1e-3)
    rows = np.flatnonzero(np.any(D != 0, axis=1))
    assert (rows[0], rows[-1]) == (10500, 10699)  # [10.5 s, 10.7 s) at 1 kHz
    np.testing.assert_array_equal(D[10500, 3:], sc.disturbances[0].force)
    assert np.flatnonzero(flags).tolist() == list(range(2100, 2140))


# ------------------------------------------------------------------------------------------------
# plant parameters as inputs

@pytest.mark.parametrize("law", ["proposed", "lqr"])
def test_perturbed_plant_matches_reference(law):
    """One compiled artifact, perturbed masses/cable/rotor: the same record as the reference
    loop on a scenario with that plant (the law built for it: 'matched')."""
    over = {"payload.mass": 0.11, "quad.mass": 0.7, "cable.rest_length": 0.8, "cable.stiffness": 650.0,
            "cable.damping": 0.4, "rotor.time_constant": 0.03}
    sc = load_scenario("case2", ["duration_s=3"])
    ref = run_scenario(load_scenario("case2", ["duration_s=3"], plant_overrides=over), law)
    r = rollout(sc, law, plant_params=over)
    assert_same(ref, r.trajectory)
    assert r.trajectory.meta["plant_params"]["payload.mass"] == 0.11


def test_nominal_controller_on_a_perturbed_plant():
    """'nominal': the law keeps the scenario's masses (M, m, g in p) while the plant differs:
    the reference loop with the nominal controller object on the perturbed plant."""
    over = {"payload.mass": 0.12}
    sc = load_scenario("case2", ["duration_s=3"])
    sc_p = load_scenario("case2", ["duration_s=3"], plant_overrides=over)
    nominal = make_controller("proposed", sc)
    assert nominal.p[ENERGY_P.m] == sc.plant.payload_mass
    system_p = system_for(sc_p)
    ref = simulate(system_p, nominal, sc_p.initial_state(system_p.model.layout), sc.duration_s,
                   np.asarray(sc.task.set_point), sc.inner.vector(), rates=sc.rates, limits=sc.limits)
    got = rollout(sc, "proposed", plant_params=over, controller_params="nominal").trajectory
    assert_same(ref, got)
    matched = rollout(sc, "proposed", plant_params=over).trajectory
    assert np.abs(matched.state - got.state).max() > 1e-6  # the laws differ


def test_fixed_parameters_are_checked(system):
    sc = load_scenario("case1")
    ctl = make_controller("pid", sc)
    loop = compiled.get_loop(system, ctl, sc.rates)
    other = sc.plant.with_overrides({"quad.inertia_xx": 0.01})
    with pytest.raises(QuadloadError, match="'quad.inertia_xx' = 0.01 differs from the compiled loop's"):
        loop.constants(ctl.p, other, sc.inner.vector(), 0.0, ctl.dt, ctl.z_lower, ctl.z_upper)


# ------------------------------------------------------------------------------------------------
# monitors

def _monitors(twin):
    y, ydot, pp = ca.SX.sym("y", 22), ca.SX.sym("y_dot", 22), ca.SX.sym("plant_p", RUNTIME_PLANT.size)
    z, p = ca.SX.sym("z", 1), ca.SX.sym("p", ENERGY_P.size)
    obs = twin.observe(y)
    k_c = p[ENERGY_P.ref][REFERENCE.box_hi]  # a set point's box is -k_c..k_c
    margin = ca.Function("barrier_margin", [y, ydot, z, p], [k_c - ca.fabs(obs[OBS.R_b])])
    tension = ca.Function("tension", [y, ydot, z, p, pp], [twin.tension(y, pp)])
    raw = ca.Function("raw", [y, ydot, z, p], [ca.vertcat(ydot, z)])
    return margin, tension, raw


def test_monitors_match_values_from_the_reference_trajectory(system):
    """Monitors evaluated inside the compiled Function at each control step vs the same
    quantities from the reference record: barrier margin k_c - |R_b| (from the observations),
    cable tension, y_dot (pin.aba derivative at the held rotor command, with the pulse) and the
    controller state the law used (the L_hat logged one control step earlier)."""
    sc = load_scenario("case3", ["duration_s=10.8"])
    ref = run_scenario(sc, "proposed")
    twin = build_twin_plant(system.model, 1e-3, runtime_params=True)
    r = rollout(sc, "proposed", monitors=_monitors(twin))
    rows = np.arange(0, len(ref.t) - 1, 5)
    np.testing.assert_allclose(r.monitor_t, rows * 1e-3)
    k_c = np.asarray(sc.task.k_c)
    for i, axis in enumerate("xyz"):
        m = r.monitors[f"barrier_margin[{i}]"]
        assert np.abs(m - (k_c[i] - np.abs(ref.obs[rows, OBS.R_b][:, i]))).max() <= 1e-8, axis
    assert np.abs(r.monitors["tension"] - ref.cable_tension[rows]).max() <= 1e-8
    D, _ = disturbance_table(sc, rows[-1] // 5 + 1, 5, 1e-3)
    ydot = np.column_stack([r.monitors[f"raw[{j}]"] for j in range(22)])
    for k in (0, 1, 2100, 2101, len(rows) - 1):  # includes two steps inside the pulse
        r_ = rows[k]
        expect = system.plant.derivative(system.plant.create_data(), ref.state[r_], ref.rotor_command[r_], D[r_, :3], D[r_, 3:])
        assert np.abs(ydot[k] - expect).max() <= 1e-8
    L_hat_used = np.concatenate([[sc.table("controller")["L_hat0"]], ref.signals["L_hat"][rows[1:] - 1]])
    assert np.abs(r.monitors["raw[22]"] - L_hat_used).max() <= 1e-12


def test_bad_monitors_are_refused(system):
    sc = load_scenario("case1", ["duration_s=1"])
    y = ca.SX.sym("y", 22)
    wrong = ca.Function("wrong", [y], [y[0]])
    with pytest.raises(QuadloadError, match="monitor 'wrong' must be"):
        rollout(sc, "pid", monitors=(wrong,))
    z, p, yd = ca.SX.sym("z", 5), ca.SX.sym("p", 3), ca.SX.sym("y_dot", 22)
    small_p = ca.Function("small_p", [y, yd, z, p], [y[0]])
    with pytest.raises(QuadloadError, match=r"monitor 'small_p' input 3 \(p_ctl\) is \(3, 1\), expected \(35, 1\)"):
        rollout(sc, "pid", monitors=(small_p,))


# ------------------------------------------------------------------------------------------------
# batches

def _samples(sc, n, seed=7):
    rng = np.random.default_rng(seed)
    params = [{"payload.mass": float(rng.uniform(0.05, 0.12)), "cable.stiffness": float(rng.uniform(300, 700))}
              for _ in range(n)]
    lay = system_for(sc).model.layout
    y0s = []
    for p in params:
        y0 = dataclasses.replace(sc, plant=sc.plant.with_overrides(p)).initial_state(lay)
        y0[lay.alpha] += rng.uniform(-0.2, 0.2)
        y0s.append(y0)
    return np.array(y0s), params


def test_batch_summaries_match_full_rollouts(system):
    """Reduced mode: per-sample summaries (status, end, final state, monitor min/max/first
    violation) equal those of full rollouts of the same samples; threads == serial ==
    processes; the worst samples come back in full."""
    sc = load_scenario("case2", ["duration_s=2", "limits.max_swing_deg=30"])
    twin = build_twin_plant(system.model, 1e-3, runtime_params=True)
    mons = _monitors(twin)[:2]
    y0s, params = _samples(sc, 6)
    res = rollout_batch(sc, "proposed", y0s, params, monitors=mons, keep_worst=2, worst_by="barrier_margin[0]")
    s = res.summaries
    assert len(s) == 6 and s.engine == "compiled"
    for i in range(6):
        full = rollout(sc, "proposed", y0=y0s[i], plant_params=params[i], monitors=mons)
        tr = full.trajectory
        assert s.status[i] == tr.status.value and s.reason[i] == tr.reason
        assert s.t_end[i] == pytest.approx(tr.t[-1])
        np.testing.assert_allclose(s.final_state[i], tr.state[-1], atol=1e-12)
        for j, label in enumerate(s.monitor_labels):
            v = full.monitors[label]
            if not v.size:  # stopped at t = 0: no control step completed
                assert np.isnan(s.monitor_min[i, j]) and np.isnan(s.monitor_first_negative_t[i, j])
                continue
            assert s.monitor_min[i, j] == pytest.approx(v.min(), abs=1e-12)
            assert s.monitor_max[i, j] == pytest.approx(v.max(), abs=1e-12)
            assert s.monitor_t_min[i, j] == pytest.approx(full.monitor_t[np.argmin(v)])
            neg = np.flatnonzero(v < 0)
            assert (np.isnan(s.monitor_first_negative_t[i, j]) if not neg.size
                    else s.monitor_first_negative_t[i, j] == pytest.approx(full.monitor_t[neg[0]]))
    assert {"finished", "constraint violated"} <= set(s.status)
    order = np.argsort(np.nan_to_num(s.monitor_min[:, s.monitor("barrier_margin[0]")], nan=-np.inf), kind="stable")[:2]
    assert list(res.worst_index) == list(s.index[order])
    assert res.worst[0].trajectory.state.shape[1] == 22
    for kw in ({"workers": 2}, {"workers": 2, "parallel": "processes"}):
        other = rollout_batch(sc, "proposed", y0s, params, monitors=mons, keep_worst=0, **kw).summaries
        np.testing.assert_array_equal(other.final_state, s.final_state)
        np.testing.assert_array_equal(other.monitor_min, s.monitor_min)
        assert list(other.reason) == list(s.reason)


def test_batch_runner_pickles_and_joins(system):
    """A BatchRunner crosses a pickle (what Dask and process pools do) and runs there; chunk
    summaries join in order."""
    sc = load_scenario("case1", ["duration_s=1"])
    y0s, params = _samples(sc, 4, seed=3)
    runner = pickle.loads(pickle.dumps(BatchRunner(sc, "pid", threads=2)))
    whole = runner(y0s, params)
    parts = SampleSummaries.concat([runner(y0s[:1], params[:1], [0]), runner(y0s[1:], params[1:], [1, 2, 3])])
    np.testing.assert_array_equal(parts.final_state, whole.final_state)
    assert parts.index.tolist() == [0, 1, 2, 3]
    assert whole.nbytes() < 10_000


def test_batch_bad_input():
    sc = load_scenario("case1", ["duration_s=1"])
    with pytest.raises(QuadloadError, match="give y0s, plant_param_sets or both"):
        rollout_batch(sc, "pid")
    with pytest.raises(QuadloadError, match="y0s has 2 samples but plant_param_sets has 1"):
        rollout_batch(sc, "pid", np.zeros((2, 22)), [{}])
    with pytest.raises(QuadloadError, match="workers = 0 is out of range"):
        rollout_batch(sc, "pid", np.zeros((1, 22)), workers=0)
    with pytest.raises(QuadloadError, match="controller_params = 'best' must be"):
        rollout_batch(sc, "pid", np.zeros((1, 22)), controller_params="best")
    with pytest.raises(QuadloadError, match="plant parameter 'payload.mass' = -1 is out of range"):
        rollout_batch(sc, "pid", plant_param_sets=[{"payload.mass": -1}])
    with pytest.raises(QuadloadError, match="y0 must be 22 finite numbers"):
        rollout(sc, "pid", y0=np.full(22, np.nan))


# ------------------------------------------------------------------------------------------------
# engines, compiler, cache

def test_non_compilable_controller_says_so_and_runs_the_reference(capsys, monkeypatch):
    monkeypatch.setattr(errors, "_WARNED", set())
    sc = load_scenario("swing", ["duration_s=0.5"])
    r = rollout(sc, "hover")
    assert r.engine == "reference"
    assert_same(run_scenario(sc, "hover"), r.trajectory, tol=0.0)
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["quadload: warning: controller 'hover' is not a CasADi law (CasadiLawController); it runs on the reference path"]


def test_missing_compiler_falls_back_with_one_warning(capsys, monkeypatch, system):
    monkeypatch.setattr(errors, "_WARNED", set())
    monkeypatch.setenv("CC", "no-such-compiler-quadload")
    sc = load_scenario("case1", ["duration_s=0.5"])
    ctl = make_controller("pid", sc)
    loops = [CompiledLoop(system, ctl.law, ctl.z0.size, sc.rates) for _ in range(2)]
    assert all(loop.engine == "casadi-vm" and loop.artifact is None for loop in loops)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("quadload: warning: no C compiler found")


def test_artifacts_are_cached_by_hash(tmp_path, monkeypatch):
    """Compiled once per content: a second request loads the file; a changed Function is a new file."""
    monkeypatch.setenv("QUADLOAD_CACHE", str(tmp_path))
    x = ca.SX.sym("x", 2)
    f = ca.Function("f", [x], [ca.sin(x) * 2])
    a = compile_functions([f], "unit")
    b = compile_functions([f], "unit")
    assert a.path.parent == tmp_path and not a.cached and b.cached and a.path == b.path and b.compile_s == 0.0
    g = ca.Function("f", [x], [ca.sin(x) * 3])
    c = compile_functions([g], "unit")
    assert c.path != a.path
    np.testing.assert_allclose(np.asarray(ca.external("f", str(c.path))([0.5, 1.0])).ravel(), 3 * np.sin([0.5, 1.0]))
    assert not list(tmp_path.glob(".*"))  # no temporary files left


@pytest.mark.slow
def test_cli_bench_compiled_writes_and_merges_json(tmp_path):
    """`quadload bench compiled --json` merges its figures into an existing file (tiny sizes here:
    the figures themselves come from the benchmark script, not from this test)."""
    from toolkit.cli import main

    path = tmp_path / "bench.json"
    path.write_text(json.dumps({"nmpc_solve_ms": 1.0}))
    assert main(["bench", "compiled", "--json", str(path), "--seconds", "0.5", "--repeats", "1",
                 "--rollouts", "4", "--rollout-seconds", "0.5", "--no-equivalence", "--campaign", "0"]) == 0
    data = json.loads(path.read_text())
    assert data["nmpc_solve_ms"] == 1.0
    for key in ("case1_reference_wall_s", "case1_compiled_wall_s", "realtime_factor_compiled", "compile_s",
                "cached_start_s", "rollouts_per_minute_multibody", "compiled_over_reference_wall_ratio"):
        assert key in data and data[key] > 0, key


def test_cli_simulate_on_the_compiled_engine(tmp_path):
    """`quadload simulate --engine compiled` writes the same trajectory file as the reference engine."""
    from toolkit.cli import main

    runs = {}
    for engine in ("reference", "compiled"):
        out = tmp_path / engine
        assert main(["simulate", "--case", "case1", "--controller", "pid", "--engine", engine, "--out", str(out),
                     "--set", "duration_s=1"]) == 0
        runs[engine] = np.load(out / "trajectory.npz")
        assert json.loads((out / "metrics.json").read_text())["engine"] == engine
    for name in ("quad_position", "payload_position", "rotor_command", "cable_tension"):
        assert np.abs(runs["reference"][name] - runs["compiled"][name]).max() <= 1e-8, name


@pytest.mark.parametrize("overrides", [
    ["duration_s=1.2347"],  # 1235 steps: not a whole number of control periods
    ["duration_s=1.5", "rates.attitude_hz=500", "rates.position_hz=100"],  # inner loop every 2 steps, P = 10
])
def test_rates_and_odd_durations_match_reference(overrides):
    sc = load_scenario("case2", overrides)
    assert_same(run_scenario(sc, "proposed"), rollout(sc, "proposed").trajectory)


def test_monitors_on_the_reference_path(system):
    """A controller that cannot be compiled runs on the reference path; monitors with empty z and
    p_ctl are evaluated afterwards at its control steps (here: the cable tension)."""
    twin = build_twin_plant(system.model, 1e-3, runtime_params=True)
    y, ydot, pp = ca.SX.sym("y", 22), ca.SX.sym("y_dot", 22), ca.SX.sym("plant_p", RUNTIME_PLANT.size)
    z, p = ca.SX.sym("z", 0), ca.SX.sym("p", 0)
    tension = ca.Function("tension", [y, ydot, z, p, pp], [twin.tension(y, pp)])
    sc = load_scenario("swing", ["duration_s=0.5"])
    r = rollout(sc, "hover", monitors=(tension,))
    rows = np.arange(0, len(r.trajectory.t) - 1, 5)
    assert r.engine == "reference"
    np.testing.assert_allclose(r.monitors["tension"], r.trajectory.cable_tension[rows], atol=1e-12)
    needs_z = ca.Function("needs_z", [y, ydot, ca.SX.sym("z1", 1), p], [y[0]])
    with pytest.raises(QuadloadError, match="monitor 'needs_z' input 2"):
        rollout(sc, "hover", monitors=(needs_z,))


@pytest.mark.slow
def test_batch_runner_on_dask_processes():
    """The campaign layer's way in: a BatchRunner shipped to Dask worker processes, summaries
    joined in order, equal to running it here."""
    import dask

    sc = load_scenario("case1", ["duration_s=1"])
    y0s, params = _samples(sc, 4, seed=5)
    runner = BatchRunner(sc, "lqr")
    parts = [dask.delayed(runner)(y0s[a:b], params[a:b], np.arange(a, b)) for a, b in ((0, 2), (2, 4))]
    joined = SampleSummaries.concat(dask.compute(*parts, scheduler="processes", num_workers=2))
    np.testing.assert_array_equal(joined.final_state, runner(y0s, params).final_state)


@pytest.mark.parametrize("where", ["swing", "non-finite state", "domain candidate", "none"])
def test_stop_scan_finds_first_stops_stop_chunk_by_chunk(where):
    """StopScan (the campaign's summary path: each row scanned about once, chunk by chunk) gives
    first_stop's stop over the whole record, for stops inside a chunk, on a chunk's last rows
    and at its first, and for a candidate the law's own domain check does not confirm."""
    from toolkit.compiled import StopScan, run_sample_rows

    sc = load_scenario("case2", ["duration_s=3"])
    ctl = make_controller("proposed", sc)
    loop = compiled.get_loop(system_for(sc), ctl, sc.rates)
    out0, _ = run_sample_rows(loop, sc, ctl, sc.plant, sc.initial_state(loop.layout, sc.plant))
    P, K = loop.P, loop.chunk_periods
    n = int(round(sc.duration_s / loop.dt)) + 1
    for row in (7, K * P - 1, K * P, K * P + 1, 2 * K * P - P, n - 2):
        out = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in out0.items()}
        if where == "swing":
            out["O"][row, OBS.alpha] = 2.0
        elif where == "non-finite state":
            out["Y"][row] = np.nan
        elif where == "domain candidate":
            out["dom"][row // P] = 0.0  # not confirmed: the observation there is inside the domain
        ref = first_stop(out["O"], out["Y"], out["F"], out["dom"], ctl, sc, sc.plant.cable_min_length, n, P, loop.dt)
        scan = StopScan(ctl, sc, sc.plant.cable_min_length, P, loop.dt)
        for r1 in range(K * P, n, K * P):
            if scan.chunk(out, min(r1, n)):
                break
        got = scan.final(out, n)
        assert got == ref, (where, row)
        assert (ref.kind == "finished") == (where in ("domain candidate", "none"))


def test_chunks_hand_each_period_the_last_ones_state(system):
    """The compiled chunk (a C loop over ``period``, each period's outputs written in place) and
    the VM's (``period.mapaccum``) give, bit for bit, what the same engine's ``period`` gives
    called once per control period: 3 chunks of 7 periods and a tail of 4, a pulse in some
    periods (the flag switches branch inside a chunk and across its boundary), a law with a
    state and monitors; the two engines agree to 1e-12 (the VM's last bits are its own)."""
    sc = load_scenario("case2", ["duration_s=0.2"])
    ctl = make_controller("pid", sc)  # its integrals change every period
    twin = build_twin_plant(system.model, 1e-3, runtime_params=True)
    y, ydot, pp = ca.SX.sym("y", 22), ca.SX.sym("y_dot", 22), ca.SX.sym("plant_p", RUNTIME_PLANT.size)
    z, p = ca.SX.sym("z", ctl.z0.size), ca.SX.sym("p", ctl.p.size)
    monitors = [ca.Function("tension", [y, ydot, z, p, pp], [twin.tension(y, pp)]),
                ca.Function("raw", [y, ydot, z, p], [ca.vertcat(ydot, z)])]
    loop = CompiledLoop(system, ctl.law, ctl.z0.size, sc.rates, monitors=monitors, chunk_periods=7)
    assert loop.engine == "compiled" and loop.n_mon > 0 and loop.nz > 0
    P, n = loop.P, 3 * 7 + 4
    c = loop.constants(ctl.p, sc.plant, sc.inner.vector(), sc.task.yaw, ctl.dt, ctl.z_lower, ctl.z_upper)
    D = np.zeros((P * n, 6))
    D[P * 5 + 2:P * 9, 3] = 0.4  # periods 5..8: across the first chunk's end
    D[P * 22:P * 23, 0] = -0.3  # a tail period
    flags = np.any(D.reshape(n, -1) != 0, axis=1).astype(float)
    y0 = sc.initial_state(loop.layout, sc.plant)
    engines = {"compiled": loop.callers(), "vm": (compiled.loop._BufferCaller(loop.chunk), compiled.loop._BufferCaller(loop.period))}
    keys = ("Y", "O", "U", "S", "K", "F", "Z", "M", "dom")
    chunked = {engine: loop.evaluate(y0, ctl.z0, c, D, flags, n, callers) for engine, callers in engines.items()}
    loop.chunk_periods = n + 1  # evaluate's chunk count is n // chunk_periods: every period alone now
    try:
        single = {engine: loop.evaluate(y0, ctl.z0, c, D, flags, n, callers) for engine, callers in engines.items()}
    finally:
        loop.chunk_periods = 7
    for engine in engines:
        for key in keys:
            np.testing.assert_array_equal(chunked[engine][key], single[engine][key], err_msg=f"{engine} {key}")
    for key in keys:
        assert _diff(chunked["compiled"][key], chunked["vm"][key]) <= 1e-12, key


def _quiet_expected(out: dict, lo, hi, P: int) -> np.ndarray:
    """The compiled chunk's quiet flag of each period the run computed, from its rows in NumPy;
    the last computed period's only from its rows (its y_end is no row of Y)."""
    k = out["rows"] // P
    O = out["O"][:k * P].reshape(k, P, -1)
    with np.errstate(invalid="ignore"):
        ok = ((O >= lo) & (O <= hi)).all(axis=(1, 2)) & (out["dom"][:k] > 1e-12).all(axis=1) & (np.abs(out["F"][:k]) <= 1e300).all(axis=1)
        nxt = np.abs(out["Y"][1:k * P]) <= 1e300  # the states after each sub-step
        ok[:-1] &= nxt[:(k - 1) * P].reshape(k - 1, P, -1).all(axis=(1, 2))
        ok[-1] &= nxt[(k - 1) * P:].all()
    return ok


def _check_quiet(out: dict, lo, hi, P: int) -> int:
    """Assert the compiled flags are the NumPy ones; the number of periods flagged 0."""
    quiet, expect = out["quiet"][:out["rows"] // P] == 1, _quiet_expected(out, lo, hi, P)
    np.testing.assert_array_equal(quiet[:-1], expect[:-1])
    assert not quiet[-1] or expect[-1]  # the last period's flag holds its y_end too
    return int((~quiet).sum())


def test_the_loops_quiet_flag_is_the_stop_scans_pretest_on_seeded_campaign_samples(monkeypatch):
    """The compiled chunk's per-period ``quiet`` flag (the summary path's stop pre-test, in C) is
    the pre-test StopScan ran over the rows in NumPy (every observation inside StopRules.bounds,
    every domain margin above 1e-12, a finite force and finite next states): on seeded Case 2
    samples of ``proposed`` (some leave the box and stop early; each run's stop is first_stop's
    over every row it computed), on one of them again with bounds at each column's quartiles
    (every column's lower and upper test decides some periods), and on a law whose force turns
    NaN (the finite tests)."""
    from toolkit.compiled import run_sample_rows
    from toolkit.simulation.stops import StopRules
    from verification import campaign

    seen = []
    real = campaign.run_sample_rows

    def spy(loop, scenario, controller, params, y0, *args, **kwargs):
        out, stop = real(loop, scenario, controller, params, y0, *args, **kwargs)
        seen.append((loop, scenario, controller, params, y0, out, stop))
        return out, stop

    monkeypatch.setattr(campaign, "run_sample_rows", spy)
    campaign.run_serial(campaign.CampaignSpec(case="case2", controller="proposed", plant="multibody", seed=0, samples=16))
    assert len(seen) == 16
    early, unquiet = 0, 0
    for loop, sc, ctl, params, _, out, stop in seen:
        P = loop.P
        unquiet += _check_quiet(out, *StopRules(sc.task.set_point, sc.limits, params.cable_min_length).bounds(), P)
        n = min(out["rows"], int(round(sc.duration_s / loop.dt)) + 1)
        assert stop == first_stop(out["O"], out["Y"], out["F"], out["dom"], ctl, sc, params.cable_min_length, n, P, loop.dt)
        early += out["rows"] < P * out["F"].shape[0]
    assert early >= 2 and unquiet >= 2  # runs stopped at a chunk, and the flag said so there

    loop, sc, ctl, params, y0, out, _ = next(s for s in seen if s[5]["rows"] == s[0].P * s[5]["F"].shape[0])
    P, n_periods = loop.P, 2 * loop.chunk_periods
    D, flags = disturbance_table(sc, n_periods, P, loop.dt)
    R = compiled.reference_table(sc, n_periods, P, loop.dt)
    wide = np.full(OBS.size, np.inf)
    for i in range(OBS.size):
        for side, q in ((0, 0.25), (1, 0.75)):  # one column's lower, then upper bound at a quartile of its values
            bounds = [-wide, wide.copy()]
            bounds[side] = bounds[side].copy()
            bounds[side][i] = np.quantile(out["O"][:P * n_periods, i], q)
            c = loop.constants(ctl.p, params, sc.inner.vector(), sc.task.yaw, ctl.dt, ctl.z_lower, ctl.z_upper, stop_bounds=bounds)
            got = loop.evaluate(y0, ctl.z0, c, D, flags, n_periods, R=R)
            got["rows"] = P * n_periods
            flagged = _check_quiet(got, *bounds, P)
            assert flagged > 0 or np.ptp(out["O"][:P * n_periods, i]) == 0, (i, side)

    sc = load_scenario("case1", ["duration_s=4"])
    nan_ctl = _nan_law_controller(sc, system_for(sc))
    nan_loop = compiled.get_loop(system_for(sc), nan_ctl, sc.rates)
    out, stop = run_sample_rows(nan_loop, sc, nan_ctl, sc.plant, sc.initial_state(nan_loop.layout, sc.plant))
    assert "non-finite force command" in stop.reason and not np.isfinite(out["F"][:out["rows"] // nan_loop.P]).all()
    assert _check_quiet(out, *StopRules(sc.task.set_point, sc.limits, sc.plant.cable_min_length).bounds(), nan_loop.P) >= 1
