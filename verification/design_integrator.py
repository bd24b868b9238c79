"""The design-plant rollout on a compiled integrator: :class:`DesignRollout`'s answers, faster.

:class:`CompiledDesignRollout` integrates the same continuous-time closed loop as
:class:`verification.rollout.DesignRollout` (x_dot = f(x, F(x, z)), z_dot = the law's, the
proof's setting; the symbolic pieces are one :func:`verification.rollout.design_loop`), with the
compiled DOP853 of :mod:`toolkit.compiled.ode` instead of CVODES, and returns the same
:class:`RolloutData` for the same arguments (one post-processing,
:func:`verification.rollout.design_rollout_data`):

* the state y = (x, z, Q1): the quadrature Q1 = integral of V_dot is a component of the ODE,
  integrated by the same stages and under the same error control; Q2 = integral of
  max(V_dot, 0) over each node interval comes from Q1's dense output (its derivative is V_dot
  along the step), its rising parts summed between the located zeros of V_dot
  (:meth:`toolkit.compiled.dense.Solution.positive_increase`). Integrating max(V_dot, 0) as a
  component instead would spread each kink's area over a whole step (about 0.1 s here); CVODES'
  Q2, not error-controlled as the campaign runs it, counts ~14 % more positive-V_dot nodes than
  the truth (up to 234 of a sample's 4001; docs/design-integrator.md);
* the domain D = {|R_b,i| < k_c,i, |alpha|, |beta| < pi/2}: no step evaluates the law across the
  barrier's wall or the swing limit (where the barrier's gradient and the design model are
  singular); a crossing is located to within ``event_tol_s`` and the rollout stops there: its last
  row is the first point outside (margin <= 0), so the status is ``constraint violated`` with
  ``t = <crossing>`` as DesignRollout's semantics give it (DesignRollout reports the first node
  after the crossing);
* nodes ``dt`` apart from the 7th-order dense output, V, V_dot, F and T at the nodes from the
  compiled monitor; a step-size floor or the attempt budget ends a rollout with ``solver failed``.

Its error against CVODES on the campaign's own samples is measured by :func:`compare_engines`
(and bounded in ``tests/test_design_integrator.py``; the figures are in docs/design-integrator.md).
"""

from __future__ import annotations

import dataclasses
import math
import threading

import casadi as ca
import numpy as np

from toolkit.codegen import compile_functions, symbol_name
from toolkit.compiled.native import _BufferCaller, _NativeCaller, _NativeLibrary
from toolkit.compiled.ode import BAD_START, FINISHED, LEFT_DOMAIN, Dop853
from toolkit.errors import QuadloadError, warn_once
from toolkit.model.barrier import box_margin
from toolkit.model.design import DesignModel
from toolkit.model.layouts import DESIGN, DESIGN_PARAMS
from verification import constraints
from verification.lyapunov import design_closed_loop
from verification.rollout import DesignRollout, RolloutData, check_deadline, design_loop, design_rollout_data

NODES_PER_CALL = 1024  # monitor rows per compiled call (the last call is padded): few calls, few GIL hand-overs


# A closed loop larger than this (SX instructions of x_dot, z_dot) is not compiled for the design
# plant: gcc -O3 takes over 15 minutes on the 66,000 of a CBF-filtered law (its interior point
# unrolled), against seconds for the plain laws' 200-300; CVODES runs it instead
MAX_COMPILED_INSTRUCTIONS = 10_000


def compiles_quickly(controller, design: DesignModel) -> bool:
    """Whether the design-model closed loop of ``controller`` is small enough to compile (else a
    one-line warning, and the campaign uses CVODES)."""
    n = design_closed_loop(controller, design).n_instructions()
    if n > MAX_COMPILED_INSTRUCTIONS:
        warn_once(f"the design-model closed loop of '{controller.name}' has {n} instructions (compiled engine limit "
                  f"{MAX_COMPILED_INSTRUCTIONS}): the design plant runs on CVODES")
        return False
    return True


class CompiledDesignRollout:
    """The design-model closed loop of one controller on the compiled DOP853, built (and compiled,
    or loaded from the cache) once; call with (x0, z0, p_design) like :class:`DesignRollout`.

    ``rtol``/``atol``: the local error tolerances of x, z and Q1; ``event_tol_s``: how precisely a
    crossing of the barrier or the swing limit is located [s]; ``min_step_s``: the step-size floor
    [s]; ``max_attempts``: the step-attempt budget of one rollout (a typical 20 s Case 2 rollout
    takes about 220, at most ~320). Thread-safe: each thread gets its own callers (the C calls release the GIL)."""

    def __init__(self, controller, design: DesignModel, dt: float, duration_s: float, k_c, thrust_max: float, set_point, *,
                 rtol: float = 1e-10, atol: float = 1e-10, event_tol_s: float = 1e-9, min_step_s: float = 1e-14,
                 max_attempts: int = 200_000, compile: bool = True, cache=None):
        self.controller, self.dt = controller, float(dt)
        self.n = int(round(duration_s / dt))
        self.k_c, self.thrust_max = np.asarray(k_c, float), thrust_max
        self.set_point = np.asarray(set_point, float)
        self.z_bounds = constraints.z_bounds(controller)
        self.tolerances = dict(rtol=float(rtol), atol=float(atol), event_tol_s=float(event_tol_s),
                               min_step_s=float(min_step_s), max_attempts=int(max_attempts))
        loop = design_loop(controller, design)
        self.has_v = loop.has_v
        self.nw = nw = loop.w.numel()
        self.q1 = nw  # the component of y holding Q1
        y, pd = ca.SX.sym("y", nw + 1), ca.SX.sym("p_design", DESIGN_PARAMS.size)
        rhs_w = ca.Function("design_rhs_w", [loop.w, loop.p_design], [ca.vertcat(loop.w_dot, loop.vdot)])
        rhs = ca.Function("design_rhs", [y, pd], [rhs_w(y[:nw], pd)])
        x = y[:DESIGN.size]
        # D: inside the barrier box and the swing limit (the first five design margins)
        domain = ca.Function("design_domain", [y, pd], [ca.vertcat(
            box_margin(x[DESIGN.R_b], ca.DM(self.k_c)), math.pi / 2 - ca.fabs(x[DESIGN.alpha]), math.pi / 2 - ca.fabs(x[DESIGN.beta]))])
        tag = symbol_name(f"design_{controller.name}")
        self.ode = Dop853(rhs, domain, name=tag, compile=compile, cache=cache)
        self._monitor_fn = loop.monitor.map(NODES_PER_CALL, [False, True], [False])  # p_design shared by the nodes
        self._monitor_lib = None
        if compile:
            art = compile_functions([self._monitor_fn], f"monitor_{tag}", cache)
            self._monitor_lib = _NativeLibrary(art.path, art.prefix) if art.compiled else None
        self.engine = self.ode.engine
        self._local = threading.local()

    def _monitor(self, W: np.ndarray, p_design: np.ndarray) -> np.ndarray:
        """(len(W), 6) the monitor rows (V, V_dot, F, T) at the nodes W = (x, z)."""
        caller = getattr(self._local, "monitor", None)
        if caller is None:
            caller = (_NativeCaller(self._monitor_lib, self._monitor_fn.name()) if self._monitor_lib is not None
                      else _BufferCaller(self._monitor_fn))
            self._local.monitor = caller
        n_rows, n_out = W.shape[0], self._monitor_fn.size1_out(0)
        chunks = -(-n_rows // NODES_PER_CALL)
        pad = np.empty((chunks * NODES_PER_CALL, self.nw))
        pad[:n_rows], pad[n_rows:] = W, W[-1]
        out = np.empty((chunks * NODES_PER_CALL, n_out))
        p = np.ascontiguousarray(p_design, dtype=float)
        caller.bind_arg(1, p)
        for k in range(chunks):
            rows = slice(k * NODES_PER_CALL, (k + 1) * NODES_PER_CALL)
            caller.bind_arg(0, pad[rows]), caller.bind_res(0, out[rows])  # column-major blocks = C-contiguous rows
            caller()
        return out[:n_rows]

    def solution(self, x0: np.ndarray, z0: np.ndarray, p_design: np.ndarray, deadline: float | None = None):
        """The integrator's run (:class:`toolkit.compiled.dense.Solution`) from (x0, z0) over the
        horizon; past ``deadline`` (a ``time.perf_counter()`` value) it raises RunTimeout."""
        y0 = np.concatenate([x0, z0, [0.0]])
        return self.ode.solve(y0, p_design, self.n * self.dt, **self.tolerances,
                              before_call=lambda t: check_deadline(deadline, t))

    def __call__(self, x0: np.ndarray, z0: np.ndarray, p_design: np.ndarray, deadline: float | None = None) -> RolloutData:
        """The rollout from (x0, z0) with parameters ``p_design`` (:meth:`DesignRollout.__call__`'s
        arguments and answer; a Ctrl-C or the deadline is checked between C calls)."""
        sol = self.solution(x0, z0, p_design, deadline)
        t = np.arange(self.n + 1) * self.dt
        if sol.status in (LEFT_DOMAIN, BAD_START) and not sol.steps.size:
            t = t[:1]  # the run stopped at t = 0
        else:
            t = t[: int(np.searchsorted(t, sol.t_accepted, side="right"))]
        Y = sol.at(t)
        rises = sol.positive_increase(self.q1, t)
        status, reason = "finished", "ran the full horizon"
        if sol.exit_point is not None:
            t_c, y_c = sol.exit_point  # the first point outside: the post-processing names the crossing
            last = sol.positive_increase(self.q1, np.array([t[-1], sol.t_accepted])) if sol.t_accepted > t[-1] else np.zeros(1)
            euler = max(y_c[self.q1] - sol.at(np.array([sol.t_accepted]))[0, self.q1], 0.0)  # the Euler step's rise
            t, Y, rises = np.append(t, t_c), np.vstack([Y, y_c]), np.append(rises, last.sum() + euler)
        elif sol.status not in (FINISHED, LEFT_DOMAIN):
            status = "solver failed"
            reason = f"t = {sol.t_accepted:.3f} s: the compiled DOP853 integrator stopped ({sol.message()})"
        # Q2 cumulated: an interval with no rise adds exactly 0, so its mean positive part is exactly 0
        Q = np.column_stack([Y[:, self.q1], np.concatenate([[0.0], np.cumsum(rises)])])
        W = Y[:, :self.nw]
        return design_rollout_data(t, W, Q, self._monitor(W, p_design), status, reason, self.k_c, self.thrust_max, self.z_bounds,
                                   self.set_point, x0, p_design, self.has_v)


def compiled_design_rollout(ctx, **options) -> CompiledDesignRollout:
    """The compiled engine for a campaign context (:func:`verification.campaign.context`): the same
    controller, design model, node spacing, horizon, barrier box, thrust limit and set point as its
    CVODES one (a :class:`DesignRollout`: a law that is one CasADi Function)."""
    ref = ctx.design_rollout
    if not isinstance(ref, (DesignRollout, CompiledDesignRollout)):
        raise QuadloadError(f"controller '{ctx.controller.name}' is not one CasADi law: its design plant is sampled "
                            "(SampledDesignRollout), not an ODE for the compiled integrator")
    return CompiledDesignRollout(ctx.controller, ctx.system.design, ref.dt, ref.n * ref.dt, ref.k_c, ref.thrust_max,
                                 ref.set_point, **options)


def with_engine(ctx, engine):
    """A copy of a campaign context whose design plant is ``engine`` (the cached context is untouched)."""
    return dataclasses.replace(ctx, design_rollout=engine)
