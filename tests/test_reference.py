"""Reference trajectories (minimum snap), tracking by every law, corridors (issue 15, part 1)."""

import dataclasses
import json
import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import quad

from toolkit import errors, laws
from toolkit.cli import main
from toolkit.codegen import numerics_class
from toolkit.compiled import rollout
from toolkit.errors import QuadloadError
from toolkit.laws import make_controller, spec_of
from toolkit.laws.energy import ENERGY_P, energy_law, energy_lyapunov
from toolkit.laws.nmpc import ocp_sqp
from toolkit.model.barrier import box_of
from toolkit.model.design import design_model
from toolkit.model.kinematics import eta, obs_from_design, swing_of_acceleration
from toolkit.model.layouts import DESIGN
from toolkit.model.reference import FREE_ORDERS, N_COEF, REFERENCE, STOP_ORDERS, Corridor, Reference, snap_cost_matrix
from toolkit.simulation.run import run_scenario
from toolkit.simulation.scenario import SCENARIO_DIR, load_scenario
from verification import constraints
from verification.lyapunov import reference_term
from verification.rollout import multibody_margins

GOLDEN_DIR = Path(__file__).parent / "data"
# Beside a record of this CPU level the comparison is exact to 1e-12 (the bar). Across levels the
# last bits differ (OpenBLAS, NumPy and BLASFEO pick kernels at run time; LQR's Riccati solve and the
# NMPC's interior point amplify them): the two records, each of main 1aab807 on its own level, differ by
# at most 6.1e-9 (nmpc), 2.8e-11 (lqr) and 4e-14 (the rest), so a level without a record is held to 1e-7.
SAME_LEVEL_TOL, CROSS_LEVEL_TOL = 1e-12, 1e-7


def _nmpc_variant(record) -> tuple[int, bool]:
    """How a record's NMPC solved its QPs: (HPIPM's warm start level, whether a QP without an
    active inequality was answered by the LQ shortcut first); records before the hot start ran
    (2, False), before the shortcut (3, False)."""
    warm = int(record["nmpc_qp_warm_start"]) if "nmpc_qp_warm_start" in record.files else 2
    return warm, bool(record["nmpc_lq_shortcut"]) if "nmpc_lq_shortcut" in record.files else False


NMPC_VARIANT = (ocp_sqp.QP_WARM_START, ocp_sqp.QP_LQ_SHORTCUT)  # today's
# the change each record of a later variant was taken with (make_setpoint_golden.py): its diff
# against 1aab807's toolkit
NMPC_PATCH = {(3, False): "setpoint_golden-hot-start.patch", (3, True): "setpoint_golden-lq-shortcut.patch"}


def _records() -> dict:
    return {str(np.load(f)["numerics"]): np.load(f) for f in sorted(GOLDEN_DIR.glob("setpoint_golden-*.npz"))}


def _golden(law: str = "") -> tuple[dict, float]:
    """This CPU level's record of the set-point runs and its tolerance (another level's record,
    with the cross-level tolerance, when there is none for this one). For the NMPC, a record
    counts only if its NMPC ran with today's HPIPM warm start (``ocp_sqp.QP_WARM_START``): the
    hot start moved the NMPC's runs by up to 1e-6 (tests/data/make_setpoint_golden.py), so a
    level whose record predates it is compared with a level whose record does not."""
    records = _records()
    usable = {k: r for k, r in records.items() if law != "nmpc" or _nmpc_variant(r) == NMPC_VARIANT}
    assert usable, f"no set-point record ran the NMPC as today's code does {NMPC_VARIANT}: re-record (make_setpoint_golden.py)"
    own = usable.get(numerics_class())
    if own is not None:
        return own, SAME_LEVEL_TOL
    return usable[sorted(usable)[0]], CROSS_LEVEL_TOL
WIDE = Corridor(np.full((1, 3), -50.0), np.full((1, 3), 50.0), np.zeros(0))
W = np.array([[0, 0, 0], [0, 0, 2], [10, 0, 2], [12, 2, 2], [12, 8, 2], [12, 8, 2], [12, 8, 0]], float)
T = np.array([0, 4, 10.5, 12.5, 17.5, 20.5, 24.5])
STOPS = [True, True, False, False, True, True, True]


def _ref() -> Reference:
    return Reference.through(W, T, STOPS, WIDE)


# --- the generator --------------------------------------------------------------------------

def test_min_snap_meets_its_waypoints_and_continuity():
    """Every waypoint to 1e-9; at a free waypoint derivatives 1..6 continuous, at a stop 1..3
    zero on both sides (scaled by the segment's speed so the test is relative)."""
    r = _ref()
    eps = 1e-9
    for k, t in enumerate(T):
        for side in ((t - eps,) if k else ()) + ((t + eps,) if k < len(T) - 1 else ()):
            np.testing.assert_allclose(r.derivative([side], 0)[0], W[k], atol=1e-7)  # 1e-9 s away at <= 3 m/s
        np.testing.assert_allclose(r.derivative([t], 0)[0], W[k], atol=1e-9)
    coef, times = r.coefficients, r.times_s
    for j in range(1, len(T) - 1):
        Tl, Tr = times[j] - times[j - 1], times[j + 1] - times[j]
        for d in range(1, 7):
            left = np.array([sum(coef[j - 1, a, k] * math.perm(k, d) for k in range(d, N_COEF)) for a in range(3)]) / Tl**d
            right = coef[j, :, d] * math.factorial(d) / Tr**d
            scale = 1.0 + np.abs(left).max()
            if d in (STOP_ORDERS if STOPS[j] else FREE_ORDERS):
                if STOPS[j]:
                    assert np.abs(left).max() <= 1e-9 * scale and np.abs(right).max() <= 1e-9 * scale, (j, d)
                else:
                    assert np.abs(left - right).max() <= 1e-9 * scale, (j, d)


def test_min_snap_derivatives_match_finite_differences():
    r = _ref()
    t = np.linspace(0.3, 24.2, 41)
    h = 1e-5
    for order in (1, 2, 3):
        fd = (r.derivative(t + h, order - 1) - r.derivative(t - h, order - 1)) / (2 * h)
        np.testing.assert_allclose(r.derivative(t, order), fd, atol=1e-6 * max(1.0, np.abs(fd).max()))
    rows = r.sample(t)
    for k, name in enumerate(("R_d", "v_d", "a_d", "j_d")):
        np.testing.assert_array_equal(rows[:, REFERENCE[name]], r.derivative(t, k))


def test_min_snap_is_the_minimiser():
    """Against an independent computation: the QP minimising the snap integral with only the
    waypoints, the stops and C^3 at free waypoints imposed (KKT system). Its optimum has C^6 at
    the free waypoints by itself and equals the generator's to 1e-9 (relative)."""
    r = _ref()
    n = len(T) - 1
    dur = np.diff(T)

    def row(s, d):
        return np.array([math.perm(k, d) * s ** (k - d) if k >= d else 0.0 for k in range(N_COEF)])

    for axis in range(3):
        A, b = [], []

        def put(entries, rhs):
            line = np.zeros(N_COEF * n)
            for seg, vec in entries:
                line[N_COEF * seg:N_COEF * (seg + 1)] += vec
            A.append(line)
            b.append(rhs)

        for i in range(n):
            put([(i, row(0.0, 0))], W[i, axis])
            put([(i, row(1.0, 0))], W[i + 1, axis])
        for j in range(n + 1):
            if STOPS[j]:
                for d in (1, 2, 3):
                    if j < n:
                        put([(j, row(0.0, d) / dur[j] ** d)], 0.0)
                    if j > 0:
                        put([(j - 1, row(1.0, d) / dur[j - 1] ** d)], 0.0)
            else:
                for d in (1, 2, 3):
                    put([(j - 1, row(1.0, d) / dur[j - 1] ** d), (j, -row(0.0, d) / dur[j] ** d)], 0.0)
        A, b = np.array(A), np.array(b)
        H = np.zeros((N_COEF * n, N_COEF * n))
        for i in range(n):
            H[N_COEF * i:N_COEF * (i + 1), N_COEF * i:N_COEF * (i + 1)] = snap_cost_matrix(dur[i])  # the integral over t (dt = T ds inside)
        K = np.block([[2 * H, A.T], [A, np.zeros((A.shape[0], A.shape[0]))]])
        sol = np.linalg.lstsq(K, np.r_[np.zeros(N_COEF * n), b], rcond=None)[0][:N_COEF * n].reshape(n, N_COEF)
        got = r.coefficients[:, axis, :]
        assert np.abs(sol - got).max() <= 1e-9 * max(1.0, np.abs(got).max()), axis


def test_hold_and_set_point_references_do_not_move():
    h = Reference.hold([1.0, 2.0, 3.0], [-5] * 3, [5] * 3)
    assert not h.moving
    rows = h.sample([0.0, 7.0])
    np.testing.assert_array_equal(rows[:, REFERENCE.R_d], [[1, 2, 3]] * 2)
    assert not rows[:, REFERENCE.v_d.start:REFERENCE.j_d.stop].any()
    r = _ref()
    np.testing.assert_array_equal(r.sample([-1.0, 30.0])[:, REFERENCE.R_d], [W[0], W[-1]])
    assert not r.sample([-1.0, 30.0])[:, REFERENCE.v_d.start:REFERENCE.j_d.stop].any()


def test_swing_of_acceleration_hangs_the_payload_along_the_effective_gravity(rng):
    g = 9.81
    for _ in range(20):
        a = rng.normal(size=3) * 3
        al, be = swing_of_acceleration(a, g)
        n = np.array([math.sin(al) * math.cos(be), math.sin(be), -math.cos(al) * math.cos(be)])
        np.testing.assert_allclose(n, -(a + [0, 0, g]) / np.linalg.norm(a + [0, 0, g]), atol=1e-12)
        a_s = ca.SX.sym("a", 3)  # the CasADi branch gives the same numbers
        f = ca.Function("f", [a_s], list(swing_of_acceleration(a_s, g)))
        np.testing.assert_allclose([float(v) for v in f(a)], [al, be], atol=1e-14)


# --- a constant reference changes nothing -----------------------------------------------------

def _record(traj) -> np.ndarray:
    rows = np.r_[np.arange(0, traj.t.size, 25), traj.t.size - 1]
    return np.hstack([traj.obs[rows], traj.force_command[rows]])


def test_the_set_point_records_of_two_cpu_levels_differ_only_in_the_last_bits():
    """The records are one run on two machines: equal to the cross-level tolerance (what the test
    falls back to on a third level), and each names the level it was taken on. The NMPC's runs
    are compared where both records ran it the same way (:func:`_nmpc_variant`); a record whose
    NMPC predates the hot start (x86_64-v4's, taken on a machine this one is not) differs from one
    after it (and after the LQ shortcut) by up to 1e-6 there and equals it everywhere else."""
    records = _records()
    assert set(records) == {"x86_64-v3", "x86_64-v4"}
    a, b = records.values()
    assert str(a["commit"]) == str(b["commit"])
    keys = [k for k in a.files if k.count("/") == 2]
    assert keys == [k for k in b.files if k.count("/") == 2] and len(keys) == 20
    same_nmpc = _nmpc_variant(a) == _nmpc_variant(b)
    compared = [k for k in keys if same_nmpc or not k.endswith("/nmpc")]
    assert len(compared) >= 18
    assert max(float(np.abs(a[k] - b[k]).max()) for k in compared) < CROSS_LEVEL_TOL
    # today's NMPC has a record on some level (the NMPC's test compares with it), and every record
    # of a later variant was taken with the change tests/data keeps for re-recording
    assert NMPC_VARIANT in {_nmpc_variant(r) for r in records.values()}
    for r in records.values():
        if _nmpc_variant(r) in NMPC_PATCH:
            assert str(r["patch"]) == (GOLDEN_DIR / NMPC_PATCH[_nmpc_variant(r)]).read_text()


@pytest.mark.parametrize("case", ["case1", "case2"])
@pytest.mark.parametrize("law", ["proposed", "energy", "pid", "lqr"])
def test_constant_reference_reproduces_the_set_point_runs(case, law):
    """The runs recorded on main before reference tracking existed (tests/data/setpoint_golden-<level>.npz,
    main c18a83d; retaken at 1aab807 per CPU level), on both loops, to 1e-12: the constant
    reference is fed every control period."""
    golden, tol = _golden()
    sc = load_scenario(case, ["duration_s=2"])
    assert not sc.reference.moving
    np.testing.assert_allclose(_record(run_scenario(sc, law)), golden[f"reference/{case}/{law}"], rtol=0, atol=tol)
    np.testing.assert_allclose(_record(rollout(sc, law).trajectory), golden[f"compiled/{case}/{law}"], rtol=0, atol=tol)


@pytest.mark.parametrize("case", ["case1", "case2"])
@pytest.mark.parametrize("law", ["proposed+cbf", "nmpc"])
def test_constant_reference_reproduces_mains_set_point_runs_of_the_newer_laws(case, law):
    """The same for the laws main added (the CBF filter, whose box is now read from the
    reference's corridor, and the soft NMPC on HPIPM), on the reference loop (the NMPC against a
    record taken with its HPIPM warm start, see _golden)."""
    golden, tol = _golden(law)
    sc = load_scenario(case, ["duration_s=2"])
    np.testing.assert_allclose(_record(run_scenario(sc, law)), golden[f"reference/{case}/{law}"], rtol=0, atol=tol)


def _scenario_file(tmp_path, body: str, name: str = "mission") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(f'base = "{SCENARIO_DIR / "base.toml"}"\nname = "{name}"\n' + body)
    return path


@pytest.mark.parametrize("law", ["nmpc", "proposed"])
def test_a_held_reference_is_the_set_point(tmp_path, law):
    """A [reference] that holds one point is the set point: the same run to 1e-12 (the NMPC keeps
    its own x*, F*; a CasADi law is fed the same vector it was built with)."""
    body = """duration_s = 1.0
[task]
set_point = [1.0, 0.5, 0.5]
[reference]
waypoints = [[1.0, 0.5, 0.5], [1.0, 0.5, 0.5]]
times_s = [0.0, 1.0]
"""
    held = load_scenario(_scenario_file(tmp_path, body))
    plain = load_scenario(_scenario_file(tmp_path, body[:body.index("[reference]")], "plain"))
    assert not held.reference.moving
    a, b = run_scenario(held, law), run_scenario(plain, law)
    np.testing.assert_allclose(a.obs, b.obs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.force_command, b.force_command, rtol=0, atol=1e-12)


# --- the derivation (docs/tracking.md) ----------------------------------------------------------

def _dB_dRd(e: float, R_d: float, c: float, k: float) -> float:
    """d/dR_d of the barrier integral, by quadrature (independent of the closed form)."""
    x0 = R_d - c
    return quad(lambda s: 2 * s * k**2 * (s + x0) / (k**2 - (s + x0) ** 2) ** 2, 0.0, e, epsabs=1e-13, epsrel=1e-12)[0]


@pytest.mark.parametrize("barrier", [True, False])
def test_vdot_of_the_tracking_law_on_the_design_model(barrier, rng):
    """docs/tracking.md on the design model, at seeded states and references: with k_h equal on
    all axes, grad V . s_dot + dV/dp . p_dot = -e_dot^T K_d e_dot + k_h m L j_d^T (eta + g_hat)
    + sum_i k_f,i dB_i/dR_d,i v_d,i (the last term absent for the quadratic potential), to 1e-9."""
    law, lyap = energy_law(barrier, barrier), energy_lyapunov(barrier, barrier)
    slot = spec_of("proposed" if barrier else "energy").reference
    design = design_model()
    M, m, L, g = 0.68, 0.08, 0.93, 9.81
    q = np.array([M, m, L, g])
    x, z, p = ca.SX.sym("x", DESIGN.size), ca.SX.sym("z", 1), ca.SX.sym("p", ENERGY_P.size)
    F, zdot = law(obs_from_design(x, L), z, p)
    s = ca.vertcat(x, L, z)
    xdot = design.f(x, F, ca.DM(q))
    vdot = lyap.grad(s, p, ca.DM(q)) @ ca.vertcat(xdot, 0, zdot) + reference_term(lyap, slot, s, p, ca.DM(q))
    f = ca.Function("vdot", [x, z, p], [vdot])
    k_h = 2.7
    for trial in range(25):
        k_b, k_d, k_f = rng.uniform(0.3, 1.5, 3), rng.uniform(0.2, 1.0, 3), rng.uniform(0.05, 0.5, 3)
        lo, hi = -rng.uniform(2, 4, 3), rng.uniform(2, 4, 3)
        centre, half = box_of(lo, hi)
        R_d = centre + rng.uniform(-0.5, 0.5, 3) * half
        v_d, a_d, j_d = rng.normal(size=3), rng.normal(size=3) * 2, rng.normal(size=3) * 3
        ref = np.concatenate([R_d, v_d, a_d, j_d, lo, hi])
        pv = ENERGY_P.pack(k_b=k_b, k_h=k_h, k_d=k_d, k_f=k_f, lam=1.3, ref=ref, M=M, m=m, g=g, L_min=0.5, L_max=1.5)
        xv = np.zeros(DESIGN.size)
        xv[DESIGN.R_b] = centre + rng.uniform(-0.7, 0.7, 3) * half
        xv[DESIGN.alpha], xv[DESIGN.beta] = rng.uniform(-0.8, 0.8, 2)
        xv[DESIGN.R_b_dot] = rng.normal(size=3)
        xv[DESIGN.alpha_dot], xv[DESIGN.beta_dot] = rng.normal(size=2)
        L_hat = rng.uniform(0.7, 1.2) if barrier else L  # the ablation's fixed L_hat must be right
        got = float(f(xv, [L_hat], pv))
        a, b = xv[DESIGN.alpha], xv[DESIGN.beta]
        e_dot = xv[DESIGN.R_b_dot] - v_d
        g_eff = a_d + [0, 0, g]
        expected = -e_dot @ (k_d * e_dot) + k_h * m * L * j_d @ (eta(a, b) + g_eff / np.linalg.norm(g_eff))
        if barrier:
            e = xv[DESIGN.R_b] - R_d
            expected += sum(k_f[i] * _dB_dRd(e[i], R_d[i], centre[i], half[i]) * v_d[i] for i in range(3))
        assert got == pytest.approx(expected, abs=1e-9 * max(1.0, abs(expected))), trial


def test_set_point_reference_term_is_zero_to_the_bit(rng):
    """For a set point the reference's part of V_dot is exactly zero (its rate is zero)."""
    lyap = energy_lyapunov(True, True)
    slot = spec_of("proposed").reference
    s, p = ca.SX.sym("s", lyap.layout.size), ca.SX.sym("p", ENERGY_P.size)
    term = ca.Function("term", [s, p], [reference_term(lyap, slot, s, p, ca.DM([0.68, 0.08, 0.9, 9.81]))])
    ctl = make_controller("proposed", load_scenario("case1"))
    for _ in range(10):
        sv = np.concatenate([rng.uniform(-1, 1, DESIGN.size), [0.9], [0.95]])
        assert float(term(sv, ctl.p)) == 0.0


# --- every law tracks, both loops agree -----------------------------------------------------------

@pytest.mark.parametrize("law", ["proposed", "energy", "pid", "lqr", "nmpc"])
def test_every_law_tracks_the_transport_reference(law):
    """Through the turn (14 s of the transport mission, the paper's plant: no air): the path error
    stays small and the run finishes; the compiled loop, fed the same reference, gives the same
    record. (With drag, the paper's soft position gains lag by about 1 m: see quadload mission.)"""
    sc = load_scenario("transport", ["duration_s=14", "wind.drag=false"])
    traj = run_scenario(sc, law)
    assert traj.status.value == "finished", traj.reason
    R = np.column_stack([traj.signals[k] for k in ("R_d_x", "R_d_y", "R_d_z")])
    np.testing.assert_allclose(R, sc.reference.sample(traj.t)[:, REFERENCE.R_d], atol=0)
    err = np.linalg.norm(traj.quad_position - R, axis=1)
    assert err.max() < 0.3, err.max()
    if law != "nmpc":
        other = rollout(sc, law).trajectory
        assert other.status is traj.status and other.reason == traj.reason
        assert np.abs(other.obs - traj.obs).max() < 1e-8


@pytest.mark.parametrize("law", ["proposed", "lqr"])
def test_the_paper_setting_tracks_the_reference(law):
    """--plant design (main's paper setting) is fed the reference like the multibody loop: the
    logged R_d is the reference, and the law follows it through the turn (measured: peak path
    error 0.061 m proposed, 0.098 m lqr)."""
    sc = load_scenario("transport", ["duration_s=14", "wind.drag=false"])
    traj = run_scenario(sc, law, plant="design")
    assert traj.status.value == "finished", traj.reason
    R = sc.reference.sample(traj.t)[:, REFERENCE.R_d]
    np.testing.assert_array_equal(np.column_stack([traj.signals[k] for k in ("R_d_x", "R_d_y", "R_d_z")]), R)
    assert np.linalg.norm(traj.quad_position - R, axis=1).max() < 0.15


def test_the_paper_setting_refuses_drag_in_one_line(tmp_path, capsys):
    with pytest.raises(QuadloadError, match="the paper's setting, which has no air"):
        run_scenario(load_scenario("transport"), "lqr", plant="design")
    out = tmp_path / "out"
    assert main(["simulate", "--case", "transport", "--controller", "lqr", "--plant", "design", "--out", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "wind.drag = true" in lines[0]
    assert not out.exists()


NMPC_BACKENDS = {  # every solver path main has: HPIPM direct (soft, hard), CasADi's conic (soft, hard), nlpsol
    "hpipm-soft": [], "hpipm-hard": ['nmpc.constraints="hard"'], "qrqp-soft": ['nmpc.qp_solver="qrqp"'],
    "qrqp-hard": ['nmpc.qp_solver="qrqp"', 'nmpc.constraints="hard"'], "hpipm_conic-hard": ['nmpc.qp_solver="hpipm_conic"', 'nmpc.constraints="hard"'],
    "ipopt-soft": ['nmpc.path="reference"', 'nmpc.reference="ipopt"'], "ipopt-hard": ['nmpc.path="reference"', 'nmpc.reference="ipopt"', 'nmpc.constraints="hard"'],
}


@pytest.mark.parametrize("backend", list(NMPC_BACKENDS))
def test_every_nmpc_backend_bounds_its_nodes_by_the_corridor(backend):
    """After track(t) in the transport's second box (t = 15 s; the switch at 10.5 s), the state
    bounds each solver path imposes on nodes 1..N are the corridor at t + tau_k shrunk by
    nmpc.box_margin_m, read here from the reference itself; the swing bounds stay the limit; and
    one solve from a state on the reference succeeds with a plan inside them."""
    sc = load_scenario("transport", NMPC_BACKENDS[backend])
    ctl = make_controller("nmpc", sc)
    pb, solver = ctl.problem, ctl.solver
    m, t = pb.settings.box_margin_m, 15.0
    rows = sc.reference.sample(t + pb.tau)
    lo, hi = rows[1:, REFERENCE.box_lo] + m, rows[1:, REFERENCE.box_hi] - m
    assert not np.array_equal(lo, np.tile(-pb.box, (pb.N, 1)))  # a corridor, not the set point's box
    ctl.reset()
    ctl.track(t, rows[0])
    x = np.zeros(DESIGN.size)
    x[DESIGN.R_b], x[DESIGN.R_b_dot] = rows[0, REFERENCE.R_d], rows[0, REFERENCE.v_d]
    Y = pb.ix[1:, :3]
    if hasattr(solver, "lbxv"):  # HPIPM direct: the delta bounds of each linearisation
        solver.w[:] = pb.rollout(x)
        solver.fix_initial_state(x)
        solver.linearise()
        got_lo, got_hi = solver.lbxv[:, :3] + solver.w[Y], solver.ubxv[:, :3] + solver.w[Y]
        swing = solver.ubxv[:, 3:] + solver.w[pb.ix[1:, 3:5]]
    elif pb.soft:  # soft rows y - s <= hi, y + s >= lo after the dynamics and input rows
        n_s = pb.N * 5
        got_hi = solver.ubg[pb.ng:pb.ng + n_s].reshape(pb.N, 5)[:, :3]
        got_lo = solver.lbg[pb.ng + n_s:pb.ng + 2 * n_s].reshape(pb.N, 5)[:, :3]
        swing = solver.ubg[pb.ng:pb.ng + n_s].reshape(pb.N, 5)[:, 3:]
    else:  # hard: variable bounds
        got_lo, got_hi, swing = solver.lbx[Y], solver.ubx[Y], solver.ubx[pb.ix[1:, 3:5]]
    np.testing.assert_allclose(got_lo, lo, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got_hi, hi, rtol=0, atol=1e-12)
    np.testing.assert_allclose(swing, pb.max_swing, rtol=0, atol=1e-12)
    ctl.reset()
    ctl.track(t, rows[0])
    F = ctl(t, obs_from_design(x, sc.plant.static_cable_length))
    assert np.all(np.isfinite(F)) and ctl.fallbacks["NONE"] == 1, ctl.fallbacks
    assert pb.plan_violation(solver.w).max() <= 1e-6


def test_an_nmpc_box_that_excludes_the_reference_is_refused():
    """Reference.first_outside against the reference's least clearance to its corridor computed
    here on a 1 ms grid: a margin 5 mm below it is accepted, 5 mm above it refused, and the NMPC
    refuses such a box_margin_m in one line."""
    ref = load_scenario("transport").reference
    t = np.arange(0.0, 30.0, 1e-3)
    rows = ref.sample(t)
    R, lo, hi = rows[:, REFERENCE.R_d], rows[:, REFERENCE.box_lo], rows[:, REFERENCE.box_hi]
    clearance = float(np.minimum(R - lo, hi - R).min())
    assert 0.3 < clearance < 0.6
    assert ref.first_outside(clearance - 5e-3, 30.0, 0.01) is None
    out = ref.first_outside(clearance + 5e-3, 30.0, 0.01)
    assert out is not None and not (out[3] < out[2] < out[4])
    with pytest.raises(QuadloadError, match=r"the NMPC's box excludes the reference at t = .* is not inside "
                                            r"the corridor shrunk by nmpc.box_margin_m = 0.6 m"):
        make_controller("nmpc", load_scenario("transport", ["nmpc.box_margin_m=0.6"]))


def test_a_law_without_a_reference_slot_is_refused_on_a_moving_reference(monkeypatch):
    spec = dataclasses.replace(spec_of("pid"), name="pid_fixed", reference=None)
    monkeypatch.setitem(laws._REGISTRY, "pid_fixed", spec)
    with pytest.raises(QuadloadError, match="cannot track the scenario's reference"):
        make_controller("pid_fixed", load_scenario("transport"))
    make_controller("pid_fixed", load_scenario("case1"))  # a set point is fine


# --- corridors --------------------------------------------------------------------------------

def test_the_corridor_switches_along_the_path():
    sc = load_scenario("transport")
    c = sc.reference.corridor
    assert c.switch_s.tolist() == [10.5]
    lo, hi = c.bounds([10.0, 10.5, 20.0])
    np.testing.assert_array_equal(lo[0], [-1.5, -0.6, -0.8])
    np.testing.assert_array_equal(lo[1], [8.5, -0.6, -0.8])
    np.testing.assert_array_equal(hi[2], [12.6, 9.5, 3.0])


def test_the_constraint_check_follows_the_corridor():
    """verification's barrier margins along a run are the active box's, row by row (and the set
    point's k_c - |R_b| without a corridor)."""
    sc = load_scenario("transport", ["duration_s=12"])
    traj = run_scenario(sc, "lqr")
    ctl = make_controller("lqr", sc)
    m = multibody_margins(traj, sc.task.k_c, sc.plant.thrust_max, ctl, sc.reference)
    lo, hi = sc.reference.corridor.bounds(traj.t)
    R = traj.quad_position
    np.testing.assert_array_equal(m[:, :3], np.minimum(R - lo, hi - R))
    after = traj.t >= 10.5
    assert np.all(m[after, 0] == np.minimum(R[after, 0] - 8.5, 12.6 - R[after, 0]))
    plain = load_scenario("case1", ["duration_s=1"])
    t1 = run_scenario(plain, "lqr")
    m1 = multibody_margins(t1, plain.task.k_c, plain.plant.thrust_max, ctl, plain.reference)
    np.testing.assert_array_equal(m1[:, :3], constraints.box_margins(t1.quad_position, plain.task.k_c))


# --- bad input: one line, exit 2, before any work ---------------------------------------------

def _smoothstep_peak_acceleration(distance: float, duration: float) -> tuple[float, float]:
    """(peak |a|, when) of the rest-to-rest minimum-snap segment, independently: p(s) = D (35 s^4 -
    84 s^5 + 70 s^6 - 20 s^7), the degree-7 polynomial with zero velocity, acceleration and jerk
    at both ends; a = D / T^2 p''(s)."""
    s = np.linspace(0.0, 1.0, 200_001)
    a = distance / duration**2 * (420 * s**2 - 1680 * s**3 + 2100 * s**4 - 840 * s**5)
    k = int(np.argmax(np.abs(a)))
    return float(abs(a[k])), float(s[k] * duration)


_PEAK, _WHEN = _smoothstep_peak_acceleration(3.0, 1.0)
TOO_CLOSE = """[task]
set_point = [3.0, 0.0, 0.0]
[reference]
waypoints = [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]
times_s = [0.0, 1.0]
"""
BAD = {
    "corridor_excludes": ("""[task]
set_point = [4.0, 0.0, 0.0]
[reference]
waypoints = [[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]]
times_s = [0.0, 8.0]
[[corridor]]
lo = [-1.0, -1.0, -1.0]
hi = [3.0, 1.0, 1.0]
""", "'corridor[0]' excludes the reference at t = "),
    "start_outside": ("""[initial]
quad_position = [0.0, 0.9, 0.0]
[task]
set_point = [4.0, 0.0, 0.0]
[reference]
waypoints = [[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]]
times_s = [0.0, 8.0]
[[corridor]]
lo = [-1.0, -0.5, -1.0]
hi = [5.0, 0.5, 1.0]
""", "'initial.quad_position[1]' = 0.9 m is outside the first corridor box"),
    "times": ("""[task]
set_point = [4.0, 0.0, 0.0]
[reference]
waypoints = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [4.0, 0.0, 0.0]]
times_s = [0.0, 8.0, 8.0]
""", "'reference.times_s[2]' = 8 must be > reference.times_s[1] = 8"),
    "set_point": ("""[reference]
waypoints = [[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]]
times_s = [0.0, 8.0]
""", "'task.set_point' = [0.0, 0.0, 0.0] must be the reference's last waypoint"),
    "corridor_alone": ("""[[corridor]]
lo = [-1.0, -1.0, -1.0]
hi = [3.0, 1.0, 1.0]
""", "has a [[corridor]] but no [reference]"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_references_are_one_line_errors(tmp_path, capsys, name):
    body, message = BAD[name]
    path = _scenario_file(tmp_path, body, name)
    with pytest.raises(QuadloadError) as err:
        load_scenario(path)
    assert message in str(err.value)
    out = tmp_path / "out"
    assert main(["simulate", "--case", str(path), "--controller", "lqr", "--out", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0]
    assert not out.exists()  # nothing ran


def test_waypoints_closer_than_the_vehicle_can_turn_are_warned_and_run(tmp_path, capsys, monkeypatch):
    """3 m in 1 s asks more than g tan(max tilt): one warning line with the peak acceleration asked
    (computed independently from the smoothstep polynomial), and the run goes ahead tilt-limited."""
    monkeypatch.setattr(errors, "_WARNED", set())
    path = _scenario_file(tmp_path, TOO_CLOSE, "too_close")
    out = tmp_path / "out"
    assert main(["simulate", "--case", str(path), "--controller", "lqr", "--set", "duration_s=2", "--out", str(out)]) in (0, 3)
    warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("quadload: warning:")]
    assert len(warnings) == 1
    assert (f"asks a peak horizontal acceleration of {_PEAK:.2f} m/s^2 at t = {_WHEN:.2f} s, between waypoints 0 and 1; "
            "the vehicle gives at most") in warnings[0]
    assert (out / "trajectory.npz").is_file()
    traj = np.load(out / "trajectory.npz")
    assert traj["tilt_limited"].any()  # what the warning said would happen


def test_verify_on_a_moving_reference_agrees_with_finite_differences(tmp_path):
    """On the mission, V_dot = grad V . s_dot + dV/dp . p_dot (the reference's part) agrees with the
    finite difference of V along the compiled multibody rollouts: the reference term is right."""
    out = tmp_path / "v"
    assert main(["verify", "--case", "transport", "--controller", "proposed", "--plant", "multibody", "--samples", "2",
                 "--scheduler", "serial", "--falsify-budget", "0", "--set", "verify.duration_s=6", "--out", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    ag = rep["lyapunov"]["vdot_agreement"]
    assert ag["intervals_compared"] > 100 and ag["agree"], ag
