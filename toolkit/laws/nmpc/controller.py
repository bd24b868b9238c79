"""The NMPC as a controller: warm starts by shifting, visible fallbacks (last plan, then the
LQR), per-step signals; and its construction from a scenario."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from toolkit.errors import QuadloadError
from toolkit.laws import settings as law_settings
from toolkit.laws import spec_of
from toolkit.laws.contract import ControllerStop, ExitStatus
from toolkit.laws.nmpc.problem import BOXED, NmpcProblem
from toolkit.laws.nmpc.settings import PATHS, SIGNALS, VIOLATION_TOL, NmpcSettings, nmpc_settings
from toolkit.laws.nmpc.solvers import Fallback, NmpcStatus, make_solver
from toolkit.model.design import design_model
from toolkit.model.kinematics import DESIGN_FROM_OBS


class NmpcController:
    """The NMPC as a :class:`toolkit.laws.contract.Controller` (``path`` 'rti' or 'reference')."""
    def __init__(self, problem: NmpcProblem, path: str, name: str = "nmpc", reference=None):
        if path not in PATHS:
            raise QuadloadError(f"NMPC path '{path}' is not available; valid: {', '.join(PATHS)}")
        self.name, self.path, self.problem = name, path, problem
        # a moving reference (toolkit.model.reference.Reference) is followed over the horizon; a set
        # point is the problem's own x*, F*
        self.reference = reference if reference is not None and reference.moving else None
        self.signal_names = SIGNALS
        t0 = time.perf_counter()
        self.solver = make_solver(problem, path)
        self.solver_setup_s = time.perf_counter() - t0
        self.reset()

    def reset(self) -> None:
        """The controller as built: the solver's state too (HPIPM's solution and workspace), so a
        rollout does not depend on what ran before it."""
        self.solver.reset()
        self._started = False
        self._have_plan = False
        self._plan_age = 0.0
        self._sig = np.zeros(len(SIGNALS))
        self.failures = 0
        self.softened = 0
        self.counts = {s.name: 0 for s in NmpcStatus}
        self.fallbacks = {f.name: 0 for f in Fallback}
        self._last_warm = np.zeros(self.problem.nw)

    def track(self, t: float, r: np.ndarray) -> None:
        """The reference over the horizon, t + tau_k, from the scenario's reference (``r``, the
        value at t the loops feed, is its first row)."""
        if self.reference is not None:
            pb = self.problem
            pb.set_reference(self.reference.sample(t + pb.tau))
            self.solver.sync_bounds()

    @property
    def plan(self) -> tuple[np.ndarray, np.ndarray]:
        """The current plan (X (N+1, 10), F (N, 3)) on the problem's grid, starting now."""
        return self.problem.split(self.solver.w.copy())

    def solve(self, x: np.ndarray) -> tuple[NmpcStatus, np.ndarray]:
        """One control step's solve from design state x: (status, F). Updates the warm start."""
        pb, s, solver = self.problem, self.problem.settings, self.solver
        t0 = time.perf_counter()
        if self._have_plan:
            solver.w[:] = pb.shift @ solver.w
        else:  # the first step, or after the LQR took over: restart from an LQR rollout
            solver.w[:] = pb.rollout(x)
            solver.restart()
        self._last_warm[:] = solver.w
        shift_s = time.perf_counter() - t0
        if self.path == "reference" or not self._started:
            status = solver.iterate(x, s.max_iter, s.tol)
        else:
            status = solver.iterate(x, 1, None)
        solver.phases["shift"] = shift_s
        if status is not NmpcStatus.SOLVED and pb.state_violation(x) is not None:
            status = NmpcStatus.INFEASIBLE_STATE
        return status, solver.w[pb.iu[0]].copy()

    def __call__(self, t: float, obs: np.ndarray) -> np.ndarray:
        pb = self.problem
        x = np.take(obs, DESIGN_FROM_OBS)  # design_from_obs(obs), without its per-field loop
        t0 = time.perf_counter()
        status, F = self.solve(x)
        solve_time = time.perf_counter() - t0
        fallback = Fallback.NONE
        if status is NmpcStatus.SOLVED:
            self._have_plan, self._plan_age = True, 0.0
        elif not self._started:
            why = pb.state_violation(x)
            detail = (f"the initial state is infeasible ({why})" if why else
                      f"no plan from the initial state ({status.name} after {self.solver.iterations} iterations)")
            raise ControllerStop(ExitStatus.SOLVER_FAILED, f"NMPC ({self.path}): {detail}")
        else:
            self.failures += 1
            self._plan_age += pb.dt
            # the failed iterate is discarded; the shifted plan stays the warm start
            self.solver.w[:] = self._last_warm
            # the last plan, open loop, only briefly and only while its premise holds: a state
            # outside the constraint set is not on any plan, so the LQR (feedback) takes over
            if (self._have_plan and status is not NmpcStatus.INFEASIBLE_STATE
                    and self._plan_age < min(pb.settings.plan_hold_s, pb.tau[-1] - pb.dt) + 1e-12):
                fallback, F = Fallback.PLAN, self._last_warm[pb.iu[0]].copy()
            else:
                self._have_plan = False
                fallback, F = Fallback.LQR, pb.lqr_force(x)
        self._started = True
        self.counts[status.name] += 1
        self.fallbacks[fallback.name] += 1
        # the state constraints' violation, re-computed from the applied plan and the measured state
        plan = pb.plan_violation(self._last_warm if fallback is Fallback.PLAN else self.solver.w)
        plan = plan.max(axis=0) if fallback is not Fallback.LQR else np.zeros(BOXED.size)
        y = x[:BOXED.size]
        state = np.maximum(np.maximum(pb.node_lo[0] - y, y - pb.node_hi[0]), 0.0)
        box, swing = slice(0, 3), slice(3, BOXED.size)
        self.softened += int(plan.max() > VIOLATION_TOL)
        self._sig[:] = (int(status), int(fallback), solve_time, self.solver.iterations, self.failures,
                        self.fallbacks["PLAN"], self.fallbacks["LQR"], plan[box].max(), plan[swing].max(),
                        state[box].max(), state[swing].max(), self.softened)
        return F

    def signals(self) -> np.ndarray:
        return self._sig.copy()


# --- construction from a scenario ---------------------------------------------------------------

def check_feasible_setup(problem: NmpcProblem, scenario, params) -> None:
    """Constraints that exclude the set point or the initial state: a QuadloadError before running."""
    s = problem.settings
    R_d = np.asarray(scenario.task.set_point, float)
    for i, axis in enumerate("xyz"):
        if not abs(R_d[i]) < problem.box[i]:
            raise QuadloadError(
                f"the NMPC's box excludes the set point: |task.set_point[{i}]| = {abs(R_d[i]):g} m must be < "
                f"task.k_c[{i}] - nmpc.box_margin_m = {problem.box[i]:g} m")
    if scenario.reference.moving:
        out = scenario.reference.first_outside(s.box_margin_m, scenario.reference.end_s + problem.tau[-1], problem.dt)
        if out is not None:
            t, i, value, _, _ = out
            raise QuadloadError(f"the NMPC's box excludes the reference at t = {t:.2f} s: {'xyz'[i]}_d = {value:.3f} m "
                                f"is not inside the corridor shrunk by nmpc.box_margin_m = {s.box_margin_m:g} m")
    hover = params.total_mass * params.gravity
    if not hover < problem.F_max:
        raise QuadloadError(
            f"the NMPC's thrust limit excludes hover at the set point: nmpc.max_thrust_fraction = {s.max_thrust_fraction:g} "
            f"gives |F| <= {problem.F_max:.3f} N < (M + m) g = {hover:.3f} N; it must be > {hover / (4 * params.thrust_max):.4f}")
    if not problem.F_z_min < hover:
        raise QuadloadError(
            f"the NMPC's constraints exclude hover: inner_loop.min_vertical_force = {problem.F_z_min:g} N must be < (M + m) g = {hover:.3f} N")
    ini = scenario.initial
    for i, axis in enumerate("xyz"):
        if not abs(ini.quad_position[i]) < problem.box[i]:
            raise QuadloadError(
                f"infeasible initial state for the NMPC: |initial.quad_position[{i}]| = {abs(ini.quad_position[i]):g} m must be < "
                f"task.k_c[{i}] - nmpc.box_margin_m = {problem.box[i]:g} m")
    for k, name in enumerate(("alpha", "beta")):
        if not abs(ini.swing[k]) <= problem.max_swing:
            raise QuadloadError(
                f"infeasible initial state for the NMPC: |initial.swing[{k}]| ({name}) = {math.degrees(abs(ini.swing[k])):.2f} deg "
                f"exceeds nmpc.max_swing_deg = {s.max_swing_deg:g} deg")


def build_problem(scenario, params=None, settings: NmpcSettings | None = None, compiler: str | None = None,
                  cache: Path | None = None) -> NmpcProblem:
    """The scenario's OCP for plant parameters ``params`` (default the scenario's); ``compiler``,
    ``cache``: see :mod:`toolkit.codegen`. Checked against the set point and initial state."""
    params = scenario.plant if params is None else params
    settings = settings or nmpc_settings(law_settings(spec_of("nmpc"), scenario), scenario.rates.position_hz)
    pb = NmpcProblem(settings, design_model(), params, scenario.task.set_point, scenario.task.k_c,
                     scenario.inner, 1.0 / scenario.rates.position_hz, compiler=compiler, cache=cache)
    check_feasible_setup(pb, scenario, params)
    return pb


def make_nmpc(scenario, params=None, path: str | None = None, problem: NmpcProblem | None = None) -> NmpcController:
    """The 'nmpc' controller: the [nmpc] table's ``path`` unless ``path`` is given."""
    pb = problem or build_problem(scenario, params)
    path = path or pb.settings.path
    return NmpcController(pb, path, name="nmpc" if path == pb.settings.path else f"nmpc_{path}", reference=scenario.reference)
