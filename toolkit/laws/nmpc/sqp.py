"""The NMPC's SQP: step statuses, fallbacks, the re-check tolerances and the loop its QP backends
share (:mod:`.ocp_sqp`: HPIPM directly; :mod:`.sparse`: CasADi's conic and nlpsol)."""

from __future__ import annotations

import enum
import math
import time

import numpy as np

from toolkit.laws.nmpc.problem import NmpcProblem
from toolkit.laws.nmpc.settings import VIOLATION_TOL


class NmpcStatus(enum.IntEnum):
    """``nmpc_status``: how the step's solve went."""

    SOLVED = 0  # reference: KKT tolerances met; rti: the QP was solved and its step taken
    NOT_CONVERGED = 1  # the SQP hit max_iter (or the nlpsol did not report success)
    QP_FAILED = 2  # the QP solver failed (infeasible linearisation, its iteration limit, NaN)
    INFEASIBLE_STATE = 3  # the solve failed and the measured state is outside the constraint set


class Fallback(enum.IntEnum):
    """``nmpc_fallback``: where the applied F came from."""

    NONE = 0  # the step's own solution
    PLAN = 1  # the last good plan, shifted to now
    LQR = 2  # the LQR (no usable plan left)


# accepted violation of a QP's own (linearised) constraints and stationarity when re-checking its
# answer: the converged reference's QPs (tight) and the real-time one
CHECK_TOL = {True: 1e-7, False: 1e-4}
# where a step's time goes (wall clock [s], summed over its SQP iterations; ``shift`` is the
# controller's warm start): the bench's breakdown
# (``lq``: the direct HPIPM path's inequality-free LQ solve, :meth:`.ocp_sqp.OcpSqp._shortcut`)
PHASES = ("shift", "linearise", "lq", "qp_set", "qp_solve", "qp_get", "recheck")
SOFT_CURVATURE = 1e-6  # the sparse path's quadratic weight on its slacks [cost per m^2 or rad^2]


class SqpSolver:
    """Gauss-Newton SQP: the loop shared by the backends.

    The cost Hessian is the constant H of :class:`NmpcProblem` (Gauss-Newton: the constraints'
    curvature is left out, so every QP is convex). ``iterate`` linearises at ``self.w`` (x_0 set to
    the measurement), solves the QP for the step and takes it in full, ``max_iter`` times or until
    the KKT residuals are <= tol. A backend provides ``linearise()``, ``step(tight) -> bool`` (False:
    the QP failed or its answer did not pass the re-check), ``residuals() -> (primal, dual)`` at
    ``self.w`` with the last QP's multipliers, and ``slacks()``: the plan's state-constraint slacks
    (N, 5) as the solver holds them (zero with hard constraints).
    """

    def __init__(self, problem: NmpcProblem, real_time: bool):
        self.problem = problem
        self.real_time = real_time
        self.iterations = 0
        self.qp_iterations = 0  # the QP solver's own iterations, summed over the step's SQP iterations
        self.shortcuts = 0  # the step's QPs answered by the LQ solve without the QP solver (OcpSqp)
        self.kkt = (math.inf, math.inf)
        self.qp_violation = 0.0
        self.phases = dict.fromkeys(PHASES, 0.0)

    def _tick(self, phase: str, t0: float) -> float:
        t = time.perf_counter()
        self.phases[phase] += t - t0
        return t

    def iterate(self, x_meas: np.ndarray, max_iter: int, tol: float | None) -> NmpcStatus:
        """SQP iterations from self.w with x_0 = x_meas. ``tol`` None: one real-time iteration
        (fast QP); else up to ``max_iter`` iterations (tight QP) until the KKT residuals <= tol."""
        self.fix_initial_state(x_meas)
        self.iterations = self.qp_iterations = self.shortcuts = 0
        for k in PHASES[1:]:
            self.phases[k] = 0.0
        if tol is None:
            self.linearise()
            ok = self.step(tight=False)
            self.iterations = 1
            return NmpcStatus.SOLVED if ok else NmpcStatus.QP_FAILED
        for _ in range(max_iter + 1):
            self.linearise()
            if self.iterations > 0:
                self.kkt = self.residuals()
                if self.kkt[0] <= tol and self.kkt[1] <= tol:
                    return NmpcStatus.SOLVED
                if self.iterations == max_iter:
                    break
            if not self.step(tight=True):
                return NmpcStatus.QP_FAILED
            self.iterations += 1
        return NmpcStatus.NOT_CONVERGED

    def fix_initial_state(self, x_meas: np.ndarray) -> None:
        self.w[self.problem.ix[0]] = x_meas

    def restart(self) -> None:
        """The warm start is a new rollout: forget what the last QP's answer knew."""

    def sync_bounds(self) -> None:
        """Take the problem's state bounds (``node_lo``, ``node_hi``: a moving reference's corridor)
        into the solver's own arrays; a backend that reads them at each linearisation has none."""

    def reset(self) -> None:
        """The solver as built (the controller's reset): no warm start, counters cleared."""
        self.restart()
        self.iterations = self.qp_iterations = self.shortcuts = 0
        self.kkt = (math.inf, math.inf)
        self.qp_violation = 0.0
        self.phases = dict.fromkeys(PHASES, 0.0)

    def step_scale(self, tight: bool, dw: np.ndarray) -> float:
        """1 (the full step), except for a real-time step whose plan violates a state constraint:
        then every input changes by at most ``softened_step_N``. The Gauss-Newton Hessian leaves
        out the dynamics' curvature weighted by their multipliers, and with an active slack those
        are soft_weight-sized: the full step is then no longer a good one (on Case 3 near the wall
        the plans went bang-bang between F = 0 and the thrust limit and left the box by 2.2 m)."""
        if tight or not self.real_time or not self.problem.soft:
            return 1.0
        if float(self.slacks().max()) <= VIOLATION_TOL:
            return 1.0
        largest = float(np.abs(dw[self.problem.iu]).max())
        limit = self.problem.settings.softened_step_N
        return 1.0 if largest <= limit else limit / largest


