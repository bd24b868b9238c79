"""HPIPM's hot start (warm start level 3) on the NMPC's QPs: the same answers as warm start 2 to
the QP's tolerance, and a hot start that fails is solved again cold.

Level 2 lifts every multiplier and slack of the guess to >= 0.1, level 3 keeps them (floored at
``ocp_sqp.QP_HOT_START_FLOOR``): one interior-point iteration a real-time step instead of two
(docs/nmpc-speed.md). Each QP here is solved both ways from one guess: HPIPM's solution memory
(which holds the constraints' slacks t the warm start reads) is saved before the first solve
and put back before the second.
"""

import ctypes
import functools

import numpy as np

from toolkit.laws.contract import ControllerStop
from toolkit.laws.nmpc import hpipm, make_nmpc, ocp_sqp
from toolkit.laws.nmpc.sqp import NmpcStatus
from toolkit.model.kinematics import obs_from_design
from toolkit.model.layouts import DESIGN
from toolkit.simulation.run import run_scenario, system_for
from toolkit.simulation.scenario import load_scenario

_obs = functools.partial(obs_from_design, L=0.9)


def _sig(ctl) -> dict:
    return dict(zip(ctl.signal_names, ctl.signals()))
TIGHT_BOX = ["task.set_point=4,0,0", "task.k_c=4.05,5,2.5"]


def _outputs(s: ocp_sqp.OcpSqp) -> list[np.ndarray]:
    return [s.dw, s.sl, s.su, s.pi, s.lam_lb, s.lam_ub, s.lam_lg, s.lam_ug, s.lam_ls, s.lam_us]


class _BothWays:
    """OcpSqp._solve patched: every warm-started QP first solved at warm start 2 from the guess
    the loop gives it (answer, status and re-check recorded), then everything HPIPM and the
    solver hold put back, then solved as the loop solves it (hot); the loop goes on with that."""

    def __init__(self, monkeypatch):
        self.pairs: list[tuple] = []
        original = ocp_sqp.OcpSqp._solve

        def solve(s, qp, tight):
            if not s._warm:
                return original(s, qp, tight)
            mem = qp._sol_owner._sol_mem
            saved, kept = bytes(mem), [a.copy() for a in _outputs(s)]
            qp.set_all()
            s.dw[:] = 0.0
            qp.set_solution()
            qp.set_warm_start(2)
            status2, _ = qp.solve()
            qp.get_all()
            s._check_qp()
            warm2 = (status2, s.dw.copy(), float(s._qp_res.max()))
            ctypes.memmove(mem, saved, len(saved))
            for a, k in zip(_outputs(s), kept):
                a[:] = k
            its0 = s.qp_iterations
            ok = original(s, qp, tight)
            self.pairs.append((tight, warm2, (ok, s.dw.copy(), float(s._qp_res.max()), s.qp_iterations - its0)))
            return ok

        monkeypatch.setattr(ocp_sqp.OcpSqp, "_solve", solve)


def test_the_loop_hot_starts_both_qps_with_the_stated_floor():
    assert ocp_sqp.QP_WARM_START == 3
    s = make_nmpc(load_scenario("case1")).solver
    lib = s.fast.lib
    for qp in (s.fast, s.tight):
        for name in ("lam0_min", "t0_min"):
            value = ctypes.c_double()
            lib.d_ocp_qp_ipm_arg_get(name.encode(), qp.arg, ctypes.byref(value))
            assert value.value == ocp_sqp.QP_HOT_START_FLOOR


def test_hot_and_warm_started_answers_agree_along_a_closed_loop(monkeypatch):
    """Case 3 (the payload pushed at 10.5 s, soft constraints), 12 s on the multibody plant, real
    time: every real-time QP solved both ways from one guess. Both pass the compiled re-check to
    1e-9 (HPIPM's tolerance is 1e-10 on each residual) and their steps agree to 1e-5 (measured
    over 30 s: 2.1e-7 at most, median 5e-16); the hot start needs one iteration on most steps."""
    monkeypatch.setattr(ocp_sqp, "QP_LQ_SHORTCUT", False)  # HPIPM on every step (else on 1 % of them)
    both = _BothWays(monkeypatch)
    sc = load_scenario("case3", ["duration_s=12"])
    traj = run_scenario(sc, make_nmpc(sc), system_for(sc))
    assert not np.any(traj.signals["nmpc_status"])
    rt = [(w, h) for tight, w, h in both.pairs if not tight]
    assert len(rt) >= 2000
    for (st2, dw2, res2), (ok, dw3, res3, its) in rt:
        assert st2 is hpipm.Status.SUCCESS and ok
        assert res2 <= 1e-9 and res3 <= 1e-9
        assert np.abs(dw3 - dw2).max() <= 1e-5
    one = np.mean([h[3] == 1 for _, h in rt])
    assert one > 0.9, one


def test_hot_and_warm_started_answers_agree_near_the_wall(monkeypatch, rng):
    """States near the +x wall of a tight box, moving towards it (slacks active in some plans):
    the converged reference (its SQP iterations after the first are warm-started, tight QP) and
    three real-time steps along the plan. Wherever both starts give an answer that passes the
    re-check, their first inputs agree to 1e-5 N."""
    both = _BothWays(monkeypatch)
    ctl = {p: make_nmpc(load_scenario("case1", TIGHT_BOX), path=p) for p in ("reference", "rti")}
    for i in range(8):
        x = np.zeros(DESIGN.size)
        x[0], x[1] = rng.uniform(3.6, 3.95), rng.uniform(-0.5, 0.5)
        x[DESIGN.R_b_dot.start] = rng.uniform(0.3, 2.5)
        x[DESIGN.alpha], x[DESIGN.alpha_dot] = rng.uniform(-0.35, 0.35), rng.uniform(-1.0, 1.0)
        for path, c in ctl.items():
            c.reset()
            try:
                c(0.0, _obs(x))
                for k in range(1, 4 if path == "rti" else 1):
                    c(k * c.problem.dt, _obs(c.plan[0][1] + np.r_[np.full(3, 0.002), np.zeros(DESIGN.size - 3)]))
            except ControllerStop:
                continue
    s = ctl["rti"].solver
    iu0 = s.problem.iu[0]
    compared = {True: 0, False: 0}
    for tight, (st2, dw2, res2), (ok, dw3, res3, _) in both.pairs:
        tol = ocp_sqp.CHECK_TOL[tight]
        if st2 is hpipm.Status.SUCCESS and res2 <= tol and ok and res3 <= tol:
            assert np.abs(dw3[iu0] - dw2[iu0]).max() <= 1e-5
            compared[tight] += 1
    assert compared[True] >= 8 and compared[False] >= 8, compared


def test_a_failed_hot_start_of_the_tight_qp_is_solved_again_cold(monkeypatch):
    """The converged reference: the first hot-started tight QP is made to fail (HPIPM's status
    replaced by MAX_ITER); the step is solved again cold and the call is SOLVED with the plan
    an unpatched controller gives from the same state to 1e-9."""
    monkeypatch.setattr(ocp_sqp, "QP_LQ_SHORTCUT", False)  # HPIPM's own retries (no QP answered without it)
    sc = load_scenario("case1")
    x = np.zeros(DESIGN.size)
    x[0], x[DESIGN.R_b_dot.start] = 1.0, 0.5
    plain = make_nmpc(sc, path="reference")
    plain(0.0, _obs(x))
    ctl = make_nmpc(sc, path="reference")
    levels: list[int] = []
    original_ws, original_solve = hpipm.OcpQp.set_warm_start, hpipm.OcpQp.solve
    failed = []

    def set_warm_start(qp, level):
        levels.append(level)
        original_ws(qp, level)

    def solve(qp):
        status, its = original_solve(qp)
        if levels[-1] == 3 and not failed:
            failed.append(its)
            return hpipm.Status.MAX_ITER, its
        return status, its

    monkeypatch.setattr(hpipm.OcpQp, "set_warm_start", set_warm_start)
    monkeypatch.setattr(hpipm.OcpQp, "solve", solve)
    ctl(0.0, _obs(x))
    assert failed, "no hot-started QP in the converged solve: the test cannot fail"
    i = levels.index(3)
    assert levels[i + 1] == 0  # the retry: cold
    assert _sig(ctl)["nmpc_status"] == NmpcStatus.SOLVED
    np.testing.assert_allclose(ctl.plan[1], plain.plan[1], rtol=0, atol=1e-9)


def test_a_failed_hot_start_of_the_real_time_qp_falls_back_to_the_tight_qp_cold(monkeypatch):
    """As before the hot start: the real-time QP failing is solved again by the tight QP, cold."""
    monkeypatch.setattr(ocp_sqp, "QP_LQ_SHORTCUT", False)  # HPIPM's own retries (no QP answered without it)
    sc = load_scenario("case1")
    ctl = make_nmpc(sc)
    x = np.zeros(DESIGN.size)
    x[0] = 1.0
    ctl(0.0, _obs(x))
    calls: list[tuple] = []
    original_ws, original_solve = hpipm.OcpQp.set_warm_start, hpipm.OcpQp.solve

    def set_warm_start(qp, level):
        calls.append((qp is ctl.solver.fast, level))
        original_ws(qp, level)

    def solve(qp):
        status, its = original_solve(qp)
        return (hpipm.Status.MAX_ITER, its) if calls[-1] == (True, 3) else (status, its)

    monkeypatch.setattr(hpipm.OcpQp, "set_warm_start", set_warm_start)
    monkeypatch.setattr(hpipm.OcpQp, "solve", solve)
    ctl(ctl.problem.dt, _obs(ctl.plan[0][1]))
    assert calls == [(True, 3), (False, 0)]
    assert _sig(ctl)["nmpc_status"] == NmpcStatus.SOLVED
