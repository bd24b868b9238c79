"""Verification: it must catch what is wrong and confirm only what holds."""

import json
import os
import signal
import time

import numpy as np
import pytest

from toolkit.errors import QuadloadError
from toolkit.simulation.run import run_scenario
from toolkit.simulation.scenario import load_scenario
from verification import constraints, sampling
from verification.campaign import CampaignSpec, context, evaluate_index, rollout_sample, run_serial
from verification.certificates import invariant_ellipsoid
from verification.rollout import step_gap, trapezoid_error
from verification.summary import AGREEMENT_TOL, vdot_agreement

EQUAL_KH = ("controller.k_h=3,3,3",)


def test_proof_holds_on_design_model_with_equal_kh():
    """The proof's setting (design model, rigid cable, k_h equal on all axes): V_dot <= tol on every
    sample (tol = 1e-6 covers rounding: V_dot is evaluated exactly, grad V . f, at every node, and
    an integral of max(V_dot, 0) catches positive values between nodes); no barrier violation from
    initial states inside the box."""
    for case in ("case1", "case2"):
        spec = CampaignSpec(case=case, controller="proposed", plant="design", seed=3, samples=16, overrides=EQUAL_KH)
        res = run_serial(spec)
        tol = context(spec).box.vdot_tol
        assert all(r["status"] == "finished" for r in res), [r["reason"] for r in res]
        assert max(r["max_vdot"] for r in res) <= tol
        assert all(r["positive_count"] == 0 for r in res)
        assert min(r["barrier_min_margin"] for r in res) > 0


def test_table1_kh_gives_positive_vdot_on_design_model():
    """With Table 1's k_h = (3, 3, 2.6) the proof's cancellation fails: the campaign must say so."""
    spec = CampaignSpec(case="case2", controller="proposed", plant="design", seed=3, samples=8)
    res = run_serial(spec)
    assert max(r["max_vdot"] for r in res) > 1e-3
    assert sum(r["positive_count"] > 0 for r in res) >= 4


def test_planted_sign_flip_is_caught():
    """A copy of the law with the damping term's sign flipped: V_dot > 0 shows up."""
    spec = CampaignSpec(case="case2", controller="proposed", plant="design", seed=3, samples=4, overrides=EQUAL_KH,
                        law_copy="flip_damping")
    res = run_serial(spec)
    assert all(r["max_vdot"] > 0.01 for r in res)
    assert all(r["positive_count"] > 100 for r in res)


def test_barrier_violation_reported_at_the_right_time():
    """The energy controller has no barrier; with k_c,x = 4.01 below its x peak on Case 1 it must
    be reported violating barrier_x first exactly when |x| first exceeds 4.01."""
    sc = load_scenario("case1", ["task.k_c=4.01,5,2.5"])
    traj = run_scenario(sc, "energy")
    m = constraints.multibody_margins(traj, sc.task.k_c, sc.plant.thrust_max)
    worst = constraints.worst(m, constraints.multibody_names(), traj.t)
    crossing = traj.t[np.argmax(np.abs(traj.quad_position[:, 0]) > 4.01)]
    assert worst["barrier_x"]["violated"]
    assert worst["barrier_x"]["first_violation_t_s"] == pytest.approx(crossing, abs=1e-12)
    assert not worst["barrier_y"]["violated"] and not worst["barrier_z"]["violated"]
    # the proposed controller keeps the same box on the design model (the proof's setting), but
    # barely: near x = k_c the integral barrier's potential is only (k_c/2)(k_c - x_d) k_f ln(1/(k_c - x)),
    # so with the goal 1 cm from the barrier the quad's kinetic energy carries it to within
    # millimetres (and the stiff end defeats the integrator: the rollout may end 'solver failed') ...
    spec = CampaignSpec(case="case1", controller="proposed", plant="design", seed=0, samples=1, overrides=("task.k_c=4.01,5,2.5",))
    ctx = context(spec)
    start = sampling.Sample(seed=0, index=-1, u=(), quad_position=(0.0, 0.0, 0.0), quad_velocity=(0.0, 0.0, 0.0),
                            swing=(0.0, 0.0), swing_rate=(0.0, 0.0), plant={}, disturbance=None)
    data = rollout_sample(spec, ctx, start)
    assert data.status in ("finished", "solver failed"), data.reason
    assert 0 < data.margins[:, 0].min() < 3e-3
    # ... but not on the multibody plant: the inner loop's lag lets it cross, and the run says so
    traj_p = run_scenario(sc, "proposed")
    assert traj_p.status.value == "constraint violated" and "barrier box left: |x|" in traj_p.reason


def test_two_vdot_computations_agree():
    """grad V . s_dot against the finite difference of V over each interval.
    Design plant (adaptive integration, exact quadrature): gap <= 1e-4 of max |V_dot|.
    Multibody, both engines: on the comparable intervals (push-free, inside the box, resolved by
    the grid) the gap is within AGREEMENT_TOL of the sample's |V_dot| scale, and those intervals
    are most of the run."""
    spec = CampaignSpec(case="case2", controller="proposed", plant="design", seed=5, samples=6, overrides=EQUAL_KH)
    for r in run_serial(spec):
        assert r["vdot_agreement"]["max_abs"] <= 1e-4 * r["vdot_scale"]
    for engine in ("reference", "compiled"):
        spec = CampaignSpec(case="case2", controller="proposed", plant="multibody", seed=5, samples=1, engine=engine)
        ag = evaluate_index(spec, 0)["vdot_agreement"]
        assert ag["max_relative"] <= AGREEMENT_TOL, (engine, ag)
        assert ag["compared"] >= 0.9 * (ag["compared"] + sum(ag["excluded"].values())), (engine, ag)


def test_vdot_agreement_flags_a_wrong_vdot_and_excludes_what_it_cannot_judge():
    """A synthetic V(t) with a known derivative: the exact V_dot agrees; one 3 % off does not;
    intervals straddling a push, after the box is left, or where V outruns the grid (a barrier's
    1/(c - t) growth) are excluded and counted, not compared."""
    t = np.linspace(0.0, 1.0, 201)
    V, vdot = 2.0 + np.sin(3 * t), 3 * np.cos(3 * t)
    free = np.ones_like(t, dtype=bool)
    ok = vdot_agreement(t, vdot, step_gap(t, V, vdot), trapezoid_error(vdot), free, np.inf)
    assert ok["max_relative"] <= AGREEMENT_TOL and ok["compared"] == t.size - 1
    bad = vdot_agreement(t, 1.03 * vdot, step_gap(t, V, 1.03 * vdot), trapezoid_error(1.03 * vdot), free, np.inf)
    assert bad["max_relative"] > AGREEMENT_TOL
    pushed = free.copy()
    pushed[50:60] = False
    cut = vdot_agreement(t, vdot, step_gap(t, V, vdot), trapezoid_error(vdot), pushed, 0.8)
    assert cut["excluded"]["pushes"] == 11  # intervals 49..59 touch a pushed node
    assert cut["excluded"]["outside_box"] == int(np.sum(t[1:] >= 0.8))
    # V = -log(1.001 - t): the last intervals are not resolved by a 5 ms grid
    Vb, vb = -np.log(1.001 - t), 1.0 / (1.001 - t)
    blow = vdot_agreement(t, vb, step_gap(t, Vb, vb), trapezoid_error(vb), free, np.inf)
    assert blow["excluded"]["unresolved"] > 0 and blow["max_relative"] <= AGREEMENT_TOL, blow


def test_sample_replays_from_seed_and_index():
    sc = load_scenario("case2")
    box = sampling.SamplingBox.from_scenario(sc)
    batch = sampling.samples(sc, box, "multibody", 11, 8)
    for i in (0, 5, 7):
        assert sampling.sample_at(sc, box, "multibody", 11, i) == batch[i]
    # sample_at reads a cached block of the sequence: the same points across a block boundary
    d = len(sampling.dimensions(box, "multibody"))
    for i in (sampling.BLOCK - 1, sampling.BLOCK, 3 * sampling.BLOCK + 5):
        assert np.array_equal(sampling._block(11, i // sampling.BLOCK, d)[i % sampling.BLOCK], sampling.unit_points(11, i, 1, d)[0])
    assert sampling.samples(sc, box, "multibody", 12, 8)[3] != batch[3]
    for s in batch:
        assert all(abs(p) < k for p, k in zip(s.quad_position, sc.task.k_c))
        assert max(map(abs, s.swing)) <= box.swing


@pytest.mark.parametrize("override, message", [
    ("verify.position_fraction=1.2", "sampling box leaves the barrier box"),
    ("verify.swing=1.6", "Assumption 1"),
    ("verify.multibody.payload_mass=0.1,0.05", "need 0 < low <= high"),
])
def test_sampling_box_outside_the_constraint_set_is_rejected(override, message):
    with pytest.raises(QuadloadError, match=message):
        sampling.SamplingBox.from_scenario(load_scenario("case2", [override]))


def test_bad_campaign_arguments():
    with pytest.raises(QuadloadError, match="samples = 0 is out of range"):
        CampaignSpec(case="case2", controller="proposed", plant="design", seed=0, samples=0).validate()
    with pytest.raises(QuadloadError, match="seed = 1.5 must be an integer"):
        CampaignSpec(case="case2", controller="proposed", plant="design", seed=1.5, samples=4).validate()
    with pytest.raises(QuadloadError, match="unknown controller 'pdi'"):
        CampaignSpec(case="case2", controller="pdi", plant="design", seed=0, samples=4).validate()
    with pytest.raises(QuadloadError, match="seed = -1 is out of range"):
        CampaignSpec(case="case2", controller="proposed", plant="design", seed=-1, samples=4).validate()


@pytest.mark.parametrize("plant", ["design", "multibody"])
def test_a_law_without_a_lyapunov_candidate_is_verified_on_its_margins(plant):
    """Every controller is verified: the PID declares no V, so its samples carry margins and
    performance, and no V_dot section (issue 12)."""
    spec = CampaignSpec(case="case2", controller="pid", plant=plant, seed=0, samples=2, overrides=("verify.duration_s=3",))
    for r in run_serial(spec):
        assert r["has_lyapunov"] is False and r["max_vdot"] is None
        assert {"barrier_x", "barrier_y", "barrier_z", "swing_alpha", "swing_beta"} <= set(r["margins"])
        assert r["performance"]["peak_swing_deg"] > 0


def test_certificate_known_answers():
    """Largest invariant ellipsoid in a box for dx_dot = -a dx: the box's inscribed ellipsoid,
    Q = diag(b^2); for a rotated box R^T, Q = R diag(b^2) R^T. Returned to 1e-6 (relative)."""
    b = np.array([1.0, 2.0, 0.5])
    cert = invariant_ellipsoid(-np.eye(3), np.eye(3), b, gamma=0.5)
    Q = np.linalg.inv(cert.P)
    assert np.abs(Q - np.diag(b**2)).max() <= 1e-6 * np.abs(np.diag(b**2)).max()
    th = 0.4
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    cert = invariant_ellipsoid(-2 * np.eye(2), R.T, np.array([1.0, 3.0]), gamma=1.0)
    want = R @ np.diag([1.0, 9.0]) @ R.T
    assert np.abs(np.linalg.inv(cert.P) - want).max() <= 1e-6 * np.abs(want).max()
    assert cert.rho_max_for() == pytest.approx(1.0, rel=1e-6)
    with pytest.raises(QuadloadError, match="no invariant ellipsoid"):
        invariant_ellipsoid(-np.eye(2), np.eye(2), np.ones(2), gamma=2.0)  # faster than the system decays


def test_dask_equals_serial_even_when_a_worker_dies():
    """The same spec on a 2-worker LocalCluster gives the serial results, also when a worker is
    killed mid-run (Dask reschedules its task; every sample replays from (seed, index))."""
    from dask.distributed import as_completed

    from verification.campaign import connect, worker_pids

    spec = CampaignSpec(case="case2", controller="proposed", plant="design", seed=9, samples=12, overrides=EQUAL_KH)
    serial = run_serial(spec)
    client = connect("local")
    try:
        # glibc's adaptive thresholds in the workers, not Dask's trim setting (x1.5 a multibody sample)
        assert set(client.run(os.environ.get, "MALLOC_TRIM_THRESHOLD_").values()) == {None}
        pids = list(worker_pids(client).values())
        futures = client.map(evaluate_index, [spec] * spec.samples, range(spec.samples), retries=2, pure=False)
        got, killed = {}, False
        for fut in as_completed(futures):
            r = fut.result()
            got[r["index"]] = r
            if not killed:
                os.kill(pids[0], signal.SIGKILL)
                killed = True
        results = [got[i] for i in range(spec.samples)]
        # the scheduler counts, per task, the worker deaths it was caught in: the killed worker's
        # tasks were rescheduled, and their results above are the recomputed ones
        keys = [f.key for f in futures]
        suspicious = client.run_on_scheduler(lambda dask_scheduler: sum(dask_scheduler.tasks[k].suspicious for k in keys))
    finally:
        cluster = client.cluster
        client.close()
        cluster.close()
    assert killed and suspicious >= 1
    for a, b in zip(serial, results):
        assert a["index"] == b["index"]
        assert a["max_vdot"] == b["max_vdot"]
        assert a["barrier_min_margin"] == b["barrier_min_margin"]


def test_workers_of_an_external_scheduler_with_dask_s_trim_setting_are_warned(capsys):
    """An external cluster started with Dask's defaults (MALLOC_TRIM_THRESHOLD_=65536 in its workers):
    connecting says so in one line, naming the setting that fixes it; the campaign still runs."""
    from dask.distributed import LocalCluster

    from verification.campaign import TRIM_KEY, close, connect

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as external:
        client = connect(external.scheduler_address)
        try:
            assert set(client.run(os.environ.get, "MALLOC_TRIM_THRESHOLD_").values()) == {"65536"}
        finally:
            close(client, external.scheduler_address)
    err = capsys.readouterr().err
    assert "1 of the scheduler's workers run with MALLOC_TRIM_THRESHOLD_ set" in err and f"{TRIM_KEY}: null" in err


def test_unreachable_scheduler_fails_fast():
    from verification.campaign import connect

    t0 = time.perf_counter()
    with pytest.raises(QuadloadError, match="tcp://127.0.0.1:9"):
        connect("tcp://127.0.0.1:9")
    assert time.perf_counter() - t0 < 15


def test_campaign_report_falsification_and_replay(tmp_path):
    """A small campaign with a planted fault: report.json has the required keys, the falsifier
    saves counterexamples, and each replays to the value it reported."""
    from verification.counterexamples import replay_file
    from verification.verify import run_verification

    spec = CampaignSpec(case="case2", controller="proposed", plant="design", seed=1, samples=6, overrides=EQUAL_KH,
                        law_copy="flip_damping")
    rep = run_verification(spec, tmp_path, scheduler="serial", falsify_budget=6, log=lambda s: None, progress=False)
    data = json.loads((tmp_path / "report.json").read_text())
    for key in ("controller", "plant", "samples", "seed", "barrier", "lyapunov", "certificate", "counterexamples"):
        assert key in data
    for key in ("violations", "min_margin"):
        assert key in data["barrier"]
    for key in ("max_vdot", "positive_fraction", "vdot_agreement"):
        assert key in data["lyapunov"]
    assert data["lyapunov"]["max_vdot"] > 0.01
    assert (tmp_path / "report.html").read_text().startswith("<!doctype html>")
    assert rep["counterexamples"], "the flipped law must yield counterexamples"
    for c in rep["counterexamples"]:
        again = replay_file(c["file"])  # the file alone: it carries its campaign
        assert again["replayed_value"] == pytest.approx(c["value"], abs=1e-9), c["file"]
    assert not list(tmp_path.glob(".*"))


def test_compiled_and_reference_engines_agree_on_each_sample():
    """The campaign's multibody rollouts on the compiled loop equal the pin.aba loop's: same
    status and reason, same barrier margins (V_dot is sampled at 200 Hz vs 1 kHz, so its maximum
    may differ; the value at common instants does not)."""
    res = {}
    for engine in ("reference", "compiled"):
        spec = CampaignSpec(case="case2", controller="proposed", plant="multibody", seed=0, samples=3, engine=engine)
        res[engine] = run_serial(spec)
    for a, b in zip(res["reference"], res["compiled"]):
        assert a["status"] == b["status"] and a["reason"] == b["reason"]
        assert a["barrier_min_margin"] == pytest.approx(b["barrier_min_margin"], abs=1e-9)
        assert a["V0"] == pytest.approx(b["V0"], rel=1e-9)


@pytest.mark.parametrize("controller, samples", [("proposed", 12), ("pid+cbf", 4)])
def test_summary_path_gives_the_record_paths_report(tmp_path, controller, samples):
    """The campaign's summary path (summaries read from the compiled loop's arrays) and the record
    path (a Trajectory per sample, then post-processed: the path before it) give the same
    per-sample summaries and the same report on a shared seed, to 1e-9 on every number (proposed:
    V, V_dot, pushes, runs that leave the box; pid+cbf: no V, every run the full horizon)."""
    import dataclasses

    from toolkit.bench.campaign import max_abs_diff
    from verification.verify import run_verification

    spec = CampaignSpec(case="case2", controller=controller, plant="multibody", seed=0, samples=samples)
    reports, per_sample = {}, {}
    for path in ("summary", "record"):
        s = dataclasses.replace(spec, path=path)
        per_sample[path] = [{k: v for k, v in r.items() if k != "wall_s"} for r in run_serial(s)]
        run_verification(s, tmp_path / path, scheduler="serial", falsify_budget=0, certificate_samples=0, log=lambda m: None,
                         progress=False)
        reports[path] = json.loads((tmp_path / path / "report.json").read_text())
    for a, b in zip(per_sample["summary"], per_sample["record"]):
        assert a["status"] == b["status"] and a["reason"] == b["reason"]
        assert max_abs_diff(a, b)[0] <= 1e-9
    assert max_abs_diff(reports["summary"], reports["record"])[0] <= 1e-9
    statuses = {r["status"] for r in per_sample["summary"]}
    assert statuses == ({"finished", "constraint violated"} if controller == "proposed" else {"finished"})
