"""The design objective and constraints as one compiled CasADi graph, with derivatives.

The same rollouts as :class:`toolkit.tuning.objective.Objective`, built from the compiled loop's
disturbance-free period Function (``CompiledLoop.period_free``, the twin's RK4 around the
generated ABA, the inner loop and the law) with ``mapaccum`` over the horizon: one compiled
Function per case that also returns the trajectory (the states after each period, each period's
worst values), and its discrete adjoint (:meth:`GradientObjective._adjoint_function`: backwards
over the periods from those states, for one output or all five), the cases run on two threads
(the C calls release the GIL), combined across the cases in NumPy (the sum of the costs, the minimum of the
margins and its soft minimum's weights). The gains enter through each case's loop-constant
vector c (the law's parameters, the inner-loop gains, the plant's runtime parameters), so
derivatives split by the chain rule

    dJ/dtheta = sum_k dJ/dc_k  dc_k/dtheta

into the rollouts' part (the adjoint sweep, reverse-mode AD one period at a time) and
the controller's part: c_k(theta) is affine for a law that declares ``gradient_tuning`` (its
matrix is taken once, from unit steps, and checked at a random point) and is differentiated by
central differences of the law's own construction otherwise (the LQR's Riccati solve: a few
milliseconds a gain).

What the optimiser sees, and how it matches the exact objective:

* **constraint values are the exact ones**: the worst barrier margin, swing, tilt and rotor
  margin over every plant step of every case, the final row (t = duration) included
  (``mmin``/``mmax`` of ``|.|``, no smoothing), as :meth:`Objective.evaluate` computes them
  from the trajectories (equal to 1e-9, tests/test_design.py); the closed-loop stability
  constraint is computed exactly (:func:`~toolkit.tuning.objective.closed_loop_abscissa` on
  each distinct scenario of the cases: the law is built for the nominal plant) with forward
  differences over the law's own gains (the attitude gains do not enter the design model);
* **constraint gradients** are those of a Kreisselmeier-Steinhauser soft minimum of the same
  signals (per control period, then over periods and cases): the derivative of a minimum over
  time is that of whichever instant is worst, which jumps; the soft minimum averages the
  derivatives of the near-worst instants. (The first version of this module gave the soft
  minimum as the constraint *value*: it lies up to log(n)/rho below the true worst, 0.8 deg of
  swing and 0.08 N of rotor margin at a tuned point, so the optimiser's points were either
  needlessly conservative or, pushed by the exact merit, infeasible for it, and the result
  "failed the exact re-check". Exact values remove that mismatch.)
* **the cost** is the same three integrals with ``|x|`` smoothed to sqrt(x^2 + eps^2)
  (eps = :data:`EPS_ABS`, so the position error is differentiable at zero) and the rectangle
  rule over the plant steps: within 0.1 % of the exact (trapezoid) value at tuned gains.

The same graph also gives, as values only (never differentiated), what the SQP's re-check of an
iterate needs (:meth:`GradientObjective.exact`): the exact cost (trapezoid rule, ``|x|``, the
nominal hover force and the last row's held force command, as :meth:`Objective.evaluate`) and
the compiled loop's stop test (every observation inside the stop rules' bounds, every domain
margin above 1e-12, every entry finite). When no case can stop, the exact rollouts would record
the same rows, so their numbers come from the graph (equal to 1e-9, tested); else they run.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import casadi as ca
import numpy as np

from toolkit.codegen import compile_cached
from toolkit.compiled import get_loop
from toolkit.compiled.native import _BufferCaller, _NativeCaller, _NativeLibrary
from toolkit.errors import QuadloadError
from toolkit.laws import make_controller, spec_of
from toolkit.model.layouts import OBS, Layout
from toolkit.plant.inner_loop import INNER_OUT
from toolkit.simulation.run import system_for
from toolkit.simulation.stops import StopRules
from toolkit.tuning.objective import CONSTRAINT_NAMES, SAFETY_CONSTRAINTS, Objective, closed_loop_abscissa, with_theta

EPS_ABS = 1e-4  # smoothing of |.| in the cost's integrands [m, rad]
# soft-minimum sharpness per unit of m, deg, deg, N (only the constraint gradients use it)
KS_RHO = {"barrier_margin": 2000.0, "swing": 20.0, "tilt": 20.0, "rotor": 100.0}
GRAPH_CONSTRAINTS = tuple(KS_RHO)  # the constraints the graph gives, in CONSTRAINT_NAMES order
SMOOTH_CONSTRAINTS = GRAPH_CONSTRAINTS + ("stability",)  # what values() and gradients() return
# a soft minimum's weight on a case below this (relative to their sum, 1) is dropped: below the
# rounding of the weights themselves, so the gradient is the same to rounding; such a case's
# derivative of that constraint is not computed
WEIGHT_CUT = 1e-17
N_OUT = 1 + len(KS_RHO)  # what a case's adjoint differentiates: J and the four soft minima
# a case needing at most this many of its 5 derivatives gets one adjoint sweep per output, else one
# sweep for all 5 (measured, proposed, 20 s, per case, median CPU: the values 0.029 s, one output's
# sweep 0.109 s, all five's 0.262 s; CasADi's reverse mode through the rollout took 0.24 and 0.45 s)
ONE_BY_ONE_UP_TO = 2
# (measured, proposed, 20 s: one product 0.24 s of CPU, the Jacobian 0.45 s, the values 0.03 s)
FD_STEP = 1e-6  # relative step of the central differences of c(theta) for laws not affine in their gains
# a case's task input: its set point and box [m], its plant's hover force [N] (the smoothed cost's effort),
# the three weights, the nominal plant's hover force [N] (the exact cost's, as Objective.evaluate takes it)
TASK = Layout("design_task", [("R_d", 3), ("k_c", 3), ("hover", 1), ("w_position", 1), ("w_swing", 1), ("w_effort", 1),
                              ("hover_nominal", 1)])
TASK_SIZE = TASK.size
# what one period's graph computes as values only (no derivative is taken of them): the exact cost's
# integrand summed over the period's rows, its first row's, the held force's effort term, the stop test
# as a margin (> 0: no stop rule can fire) and a sum that is finite only if every entry is
PERIOD_CHECK = Layout("design_period_check", [("integrand_sum", 1), ("first_integrand", 1), ("effort", 1), ("quiet", 1),
                                              ("finite", 1)])
# the same for the trajectory's last row (t = duration): its tracking integrand, stop margin and finiteness sum
LAST_CHECK = Layout("design_last_check", [("tracking", 1), ("quiet", 1), ("finite", 1)])
# one case's values (the compiled "Jgs" output): the smoothed J, the four worst values over time
# (exact) and their soft minima, then the exact J, the stop margin and the finiteness sum
CASE_VALUES = Layout("design_case_values", [("J", 1), ("exact", len(KS_RHO)), ("soft", len(KS_RHO)), ("J_exact", 1),
                                            ("quiet", 1), ("finite", 1)])
MASKED = 1e4  # a masked entry's value: above every real margin, and exp(-rho * 1e4) is 0 for every rho above


def _ks_min(g, rho):
    """Soft minimum of the entries of g: -(1/rho) log sum exp(-rho g) <= min g."""
    m = ca.mmin(g)
    return m - ca.log(ca.sum2(ca.exp(-rho * (g - m)))) / rho


class GradientObjective:
    """J(theta) and the graph's constraints (exact values, soft-minimum gradients) on compiled
    rollouts; ``compile`` generates C for the values and the Jacobian (cached by hash, see
    :mod:`toolkit.codegen`); ``threads``: the cases on that many threads (compiled only)."""

    def __init__(self, objective: Objective, compile: bool = True, threads: int = 2):
        self.objective = objective
        spec = self.spec = objective.spec
        theta0 = spec.start()
        self.affine = spec_of(spec.controller).gradient_tuning
        self.build_checks: list[float] = []
        self.loop, y0s, z0s, tasks = None, [], [], []
        for case in objective.cases:
            sc0 = with_theta(case.scenario, spec, theta0)
            system = system_for(sc0)
            ctl0 = make_controller(spec.controller, sc0)
            loop = get_loop(system, ctl0, sc0.rates, compile=False)
            if self.loop is None:
                self.loop, self._system, self._nz = loop, system, ctl0.z0.size
            elif loop is not self.loop:
                raise QuadloadError("design: the cases need different compiled loops (rates or fixed plant parameters differ)")
            params = sc0.plant.with_overrides(case.plant) if case.plant else sc0.plant
            y0s.append(sc0.initial_state(system.model.layout, params))
            z0s.append(ctl0.z0)
            # the hover force of the case's plant (the graph's smoothed cost) and of the nominal one
            # (Objective.evaluate's exact cost takes its effort about the nominal hover force)
            tasks.append(dict(R_d=sc0.task.set_point, k_c=sc0.task.k_c, hover=params.total_mass * params.gravity,
                              hover_nominal=system.params.total_mass * system.params.gravity))
        self._z0 = np.array(z0s)
        self.c0 = self.constants(theta0)
        self._G = self._affine_map(theta0) if self.affine else None
        n_cases = len(objective.cases)
        # a "safety" case (a counterexample) enters no cost and only the safety constraints:
        # elsewhere its entries are lifted out of the minimum's reach (MASKED)
        self._design = np.array([case.role == "design" for case in objective.cases], float)
        self._keep = np.array([[1.0 if case.role == "design" or name in SAFETY_CONSTRAINTS else 0.0 for case in objective.cases]
                               for name in KS_RHO])
        weights = {name: spec.weights[name] for name in ("w_position", "w_swing", "w_effort")}
        # per case, the inputs that do not depend on theta (the weights are an input of the
        # compiled Functions: one artifact serves a whole Pareto sweep)
        self._case_inputs = [(np.ascontiguousarray(y0s[k], float), np.ascontiguousarray(self._z0[k], float).reshape(self._nz),
                              TASK.pack(**tasks[k], **weights))
                             for k in range(n_cases)]
        step, last, N = self._rollout_parts(self.loop, self._system, spec)
        self._N = N
        # per case: (J, its exact worst margins, their soft minima over time) and the trajectory
        # the adjoint sweeps back over (the states after each period, the worst values per period)
        self.case_function = self._rollout_function(self.loop, step, last, N)
        name = f"design_{spec.controller}_case"
        y0, z0 = ca.MX.sym("y0", self.loop.ny), ca.MX.sym("z0", self.loop.nz)
        c, task = ca.MX.sym("c", self.loop.C.size), ca.MX.sym("task", TASK_SIZE)
        J_k, exact_k, soft_k, Y, Z, M, check_k = self.case_function(y0, z0, c, task)
        Jgs = ca.vertcat(J_k, exact_k, soft_k, check_k)  # CASE_VALUES
        assert Jgs.numel() == CASE_VALUES.size
        fg = ca.Function(name, [y0, z0, c, task], [Jgs, Y, Z, M], ["y0", "z0", "c", "task"], ["Jgs", "Y", "Z", "M"])
        # the adjoint for one output and for all five (one sweep for several outputs shares the
        # periods' recomputed forward passes; a case that needs only a few takes them one by one).
        # A single case needs all five always (each soft minimum over the cases is its own): no
        # one-output sweep to compile
        directions = (N_OUT,) if n_cases == 1 else (1, N_OUT)
        adjoints = [self._adjoint_function(self.loop, step, last, N, f"{name}_adjoint{d}", d) for d in directions]
        self.compile_info = None
        lib = None
        if compile:  # (uncompiled: CasADi's VM on the MX graphs)
            (fg, *adjoints), info = compile_cached([fg, *adjoints], f"{name}_adj")
            self.compile_info = info
            lib = _NativeLibrary(info.path, info.prefix) if info.compiled else None
        self._fg, self._adjoints, self._lib = fg, dict(zip(directions, adjoints)), lib
        # compiled: the cases on threads (the C calls release the GIL); the VM holds it: serial
        self.threads = max(1, min(int(threads), n_cases)) if lib is not None else 1
        # the per-case values and trajectories at the last theta (read-only)
        self._last: tuple[bytes, np.ndarray, list] | None = None
        self.evaluations = self.gradient_evaluations = 0
        self.exact_from_graph = self.exact_rollouts = 0
        self._stability_at: tuple[bytes, float] | None = None  # the last theta's stability margin

    # -- the controller's part: c_k(theta) -----------------------------------------------------------
    def constants(self, theta: np.ndarray) -> np.ndarray:
        """C(theta): every case's loop constants (nc x cases); the law is built for the nominal
        plant of the case's scenario, the plant's runtime parameters are the case's."""
        cols, built = [], {}
        spec = self.spec
        for case in self.objective.cases:
            key = id(case.scenario)
            if key not in built:
                sc = self.objective.scenario_at(case.scenario, theta)
                built[key] = (sc, make_controller(spec.controller, sc))
            sc, ctl = built[key]
            params = sc.plant.with_overrides(case.plant) if case.plant else sc.plant
            # the stop rules' bounds (the graph's stop test, as the compiled chunk's quiet flags)
            stop = StopRules(sc.task.set_point, sc.limits, params.cable_min_length).bounds()
            cols.append(self.loop.constants(ctl.p, params, sc.inner.vector(), sc.task.yaw, 1.0 / sc.rates.position_hz,
                                            ctl.z_lower, ctl.z_upper, stop_bounds=stop))
            if not np.array_equal(ctl.z0, self._z0[len(cols) - 1]):
                raise QuadloadError(f"design: the {spec.controller} law's initial state depends on its gains; the graph holds it fixed")
        return np.array(cols).T

    def _affine_map(self, theta0: np.ndarray) -> np.ndarray:
        """dC/dtheta (nc x cases x n) of a law affine in its gains, from unit steps; checked at
        a random point of the bounds (entries that are infinite must not move)."""
        n = theta0.size
        fin = np.isfinite(self.c0)
        G = np.zeros(self.c0.shape + (n,))
        for k in range(n):
            step = np.zeros(n)
            step[k] = 1e-3 * max(1.0, abs(theta0[k]))
            ck = self.constants(theta0 + step)
            if np.any(ck[~fin] != self.c0[~fin]):
                raise QuadloadError(f"design: gain {self.spec.labels()[k]} moves an unbounded entry of the loop constants")
            G[..., k][fin] = (ck[fin] - self.c0[fin]) / step[k]
        lo, hi = self.spec.bounds()
        probe = lo + (hi - lo) * np.random.default_rng(1).uniform(size=n)
        cp = self.constants(probe)
        err = float(np.abs(cp[fin] - (self.c0 + G @ (probe - theta0))[fin]).max())
        self.build_checks.append(err)
        if err > 1e-6 * max(1.0, np.abs(cp[fin]).max()):
            raise QuadloadError(f"design: the {self.spec.controller} law's parameters are not affine in its gains "
                                f"(error {err:.2e}); do not declare gradient_tuning for it")
        return G

    def constants_jacobian(self, theta: np.ndarray) -> np.ndarray:
        """dC/dtheta (nc x cases x n): the affine map, or central differences of the law's construction."""
        if self._G is not None:
            return self._G
        n = theta.size
        lo, hi = self.spec.bounds()
        out = np.zeros(self.c0.shape + (n,))
        for k in range(n):
            h = FD_STEP * max(1.0, abs(theta[k]))
            up, down = theta.copy(), theta.copy()
            up[k], down[k] = min(theta[k] + h, hi[k]), max(theta[k] - h, lo[k])
            cu, cd = self.constants(up), self.constants(down)
            fin = np.isfinite(cu) & np.isfinite(cd)
            out[..., k][fin] = (cu[fin] - cd[fin]) / (up[k] - down[k])
        return out

    # -- values and derivatives ----------------------------------------------------------------------
    def _C(self, theta: np.ndarray) -> np.ndarray:
        if self._G is not None:
            return self.c0 + self._G @ (np.asarray(theta, float) - self.spec.start())
        return self.constants(np.asarray(theta, float))

    def _per_case(self, C: np.ndarray, jobs: list[tuple[int, object]], trajectories: list | None = None,
                  alongside: Callable[[], object] | None = None) -> tuple[list, object]:
        """Case outputs at loop constants C (nc x cases), one per job (case k, what): "values":
        (:data:`CASE_VALUES`: J, the exact worst margins, their soft minima, the exact re-check's
        numbers) and the trajectory (Y, Z, M) the adjoint needs; a tuple of output indices (0: J, 1-4: the soft minima; 1 or all 5 of them):
        their derivatives d/dc (len x nc) by an adjoint sweep over ``trajectories[k]``. The jobs
        run on :attr:`threads` threads, each with its own callers (work arrays). Returns the
        results in job order and what ``alongside()`` returned (None without it): a function called
        on this thread while the jobs run, Python work that fills the core the jobs' tail leaves idle."""
        C = np.asarray(C, float)
        out: list = [None] * len(jobs)
        # one queue of jobs for every thread (each takes the next when its last is done: the jobs
        # differ in length by 2.4x, so a fixed share left a thread idle)
        queue, lock = iter(range(len(jobs))), threading.Lock()

        def run() -> None:
            callers = {}
            while True:
                with lock:
                    i = next(queue, None)
                if i is None:
                    return
                k, what = jobs[i]
                fn = self._fg if what == "values" else self._adjoints[len(what)]
                if fn.name() not in callers:
                    caller = _NativeCaller(self._lib, fn.name()) if self._lib is not None else _BufferCaller(fn)
                    callers[fn.name()] = caller
                caller = callers[fn.name()]
                res = [np.empty(fn.nnz_out(j)) for j in range(fn.n_out())]  # fresh: values keep their trajectory
                for j, r in enumerate(res):
                    caller.bind_res(j, r)
                y0, z0, task = self._case_inputs[k]
                args = [y0, z0, np.ascontiguousarray(C[:, k]), task] + ([] if what == "values" else self._seeds(trajectories[k], what))
                for j, a in enumerate(args):
                    caller.bind_arg(j, a)
                caller()
                if what == "values":
                    for r in res:
                        r.flags.writeable = False
                    out[i] = res
                else:
                    out[i] = res[0].reshape(fn.size2_out(0), fn.size1_out(0))  # (nc x D), column-major: rows of (D, nc)

        n_threads, beside = min(self.threads, len(jobs)), None
        if n_threads <= 1:
            run()
            if alongside is not None:
                beside = alongside()
        else:
            with ThreadPoolExecutor(max_workers=n_threads) as pool:
                futures = [pool.submit(run) for _ in range(n_threads)]
                if alongside is not None:
                    beside = alongside()
                for f in futures:
                    f.result()  # a failed call raises here
        return out, beside

    def _case_values(self, theta: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, list]:
        """(CASE_VALUES.size x cases) every case's values (:data:`CASE_VALUES`) at theta, and each
        case's trajectory (Y, Z, M) (the last theta's are kept: SLSQP asks for the gradient
        where it has just asked for the values)."""
        key = theta.tobytes()
        if self._last is None or self._last[0] != key:
            res, _ = self._per_case(C, [(k, "values") for k in range(len(self._case_inputs))])
            V = np.array([r[0] for r in res]).T
            V.flags.writeable = False
            self._last = (key, V, [r[1:] for r in res])
        return self._last[1], self._last[2]

    def values(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        """(J, :data:`SMOOTH_CONSTRAINTS` >= 0): the graph's exact worst values from the compiled
        rollouts and the stability margin. Gains the law rejects (an LQR weight set without a
        stabilising Riccati solution) give NaN."""
        self.evaluations += 1
        theta = np.asarray(theta, float)
        try:
            C = self._C(theta)
            stab = self.stability(theta)
        except QuadloadError:
            return math.nan, np.full(len(SMOOTH_CONSTRAINTS), math.nan)
        V = self._case_values(theta, C)[0]
        J, g = self._across_cases(V, V[CASE_VALUES.J])
        return J, np.append(g, stab)

    def _across_cases(self, V: np.ndarray, costs: np.ndarray) -> tuple[float, np.ndarray]:
        """(J, the graph's constraints >= 0) across the cases from their values V: the sum of the
        design cases' ``costs``, each constraint's worst case (masked where a case does not count)
        less its bound."""
        J = 0.0
        for k in range(V.shape[1]):  # in case order, as the sum over the cases always ran
            J += float(costs[k] * self._design[k])
        G = V[CASE_VALUES.exact] * self._keep + (1.0 - self._keep) * MASKED
        worst = np.fmin.reduce(G, axis=1)  # C's fmin, as the compiled minimum (a NaN entry is passed over)
        return J, worst - self._bounds()

    def exact(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        """:meth:`Objective.evaluate`'s (J, c) at theta (:data:`CONSTRAINT_NAMES` order) from the
        graph's rollouts when they show that every case runs to the end: no stop rule can fire
        at any row (the compiled loop's quiet test, every row and the last), every entry finite.
        Then the exact rollouts would record these same rows, and J (trapezoid rule, |.|
        unsmoothed) and the worst values are theirs (equal to 1e-9, tests/test_design.py).
        Otherwise (a run that may stop, gains the law rejects, a moving reference) the exact
        rollouts run: :meth:`Objective.evaluate`. :attr:`exact_from_graph` and
        :attr:`exact_rollouts` count the two ways."""
        theta = np.asarray(theta, float)
        if not any(case.scenario.reference.moving for case in self.objective.cases):
            try:
                C = self._C(theta)
                stab = self.stability(theta)
            except QuadloadError:
                C = None
            if C is not None:
                V = self._case_values(theta, C)[0]
                J_exact, quiet = V[CASE_VALUES.J_exact], V[CASE_VALUES.quiet]  # the finiteness sum: tested with all of V
                if np.all(quiet > 0) and np.all(np.isfinite(V)):
                    self.exact_from_graph += 1
                    J, worst = self._across_cases(V, J_exact)
                    g = dict(zip(GRAPH_CONSTRAINTS, worst)) | {"finished": 1.0, "stability": stab}
                    out = np.array([g[k] for k in CONSTRAINT_NAMES])
                    out.flags.writeable = False
                    return J, out
        self.exact_rollouts += 1
        return self.objective.evaluate(theta)

    def gradients(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dJ/dtheta, d constraints/dtheta (len(SMOOTH_CONSTRAINTS) x n)): the graph's by
        reverse-mode AD of the soft minima, the stability margin's by forward differences.

        Per case k the compiled Jacobian gives d(J_k, s_k)/dc_k (s_k: the case's soft minima over
        time); across the cases J = sum of the design cases' J_k and each constraint's soft
        minimum over the cases has d/ds_k = its softmax weight exp(-rho (s_k - min s)) / sum (a
        masked entry: weight 0)."""
        self.gradient_evaluations += 1
        theta = np.asarray(theta, float)
        C = self._C(theta)
        V, trajectories = self._case_values(theta, C)
        n_g, n_cases = len(KS_RHO), V.shape[1]
        S = V[CASE_VALUES.soft] * self._keep + (1.0 - self._keep) * MASKED  # the soft minima over time, masked
        weights = np.empty((1 + n_g, n_cases))
        weights[0] = self._design
        for j, name in enumerate(KS_RHO):
            e = np.exp(-KS_RHO[name] * (S[j] - np.fmin.reduce(S[j])))
            weights[1 + j] = e / e.sum() * self._keep[j]
        weights[weights < WEIGHT_CUT] = 0.0
        # per case, the outputs whose weight counts: one adjoint sweep each when they are few
        # (at most ONE_BY_ONE_UP_TO), else one sweep for all five; each seeded with the
        # derivative of its soft minimum over time by the instants (softmax weights of M's rows)
        jobs = []
        for k in range(n_cases):
            outputs = tuple(int(j) for j in np.flatnonzero(weights[:, k]))
            one_by_one = 1 in self._adjoints and len(outputs) <= ONE_BY_ONE_UP_TO
            jobs += [(k, (j,)) for j in outputs] if one_by_one else [(k, tuple(range(N_OUT)))]
        jobs.sort(key=lambda job: -len(job[1]))  # the longest first: the threads share them out
        dcs = [np.zeros((1 + n_g, self.loop.C.size)) for _ in range(n_cases)]
        # the stability margin's differences (Python, the GIL) while the sweeps (C, GIL released) run
        parts, stability = self._per_case(C, jobs, trajectories, alongside=lambda: self.stability_gradient(theta))
        for (k, outputs), part in zip(jobs, parts):
            dcs[k][list(outputs)] = part
        dC = np.hstack([weights[:, k:k + 1] * dcs[k] for k in range(n_cases)])  # (1 + 4) x (nc * cases), case by case
        dCdth = self.constants_jacobian(theta)
        D = dCdth.transpose(1, 0, 2).reshape(-1, theta.size)  # vec(C) column-major: case by case
        d = dC @ D
        return d[0], np.vstack([d[1:], stability])

    def _scenarios(self):
        seen = {}
        for case in self.objective.cases:
            if case.role == "design":  # a safety case checks only the safety constraints
                seen.setdefault(id(case.scenario), case.scenario)
        return list(seen.values())

    def stability(self, theta: np.ndarray) -> float:
        """-max Re(physical closed-loop eigenvalues) - stability_margin, worst over the cases'
        scenarios (exactly as :meth:`Objective.evaluate`: the law for the nominal plant)."""
        key = np.asarray(theta, float).tobytes()
        if self._stability_at is not None and self._stability_at[0] == key:  # values() and exact() at one iterate
            return self._stability_at[1]
        worst = math.inf
        for sc0 in self._scenarios():
            sc = self.objective.scenario_at(sc0, theta)
            worst = min(worst, -closed_loop_abscissa(make_controller(self.spec.controller, sc), system_for(sc)))
        self._stability_at = (key, worst - self.spec.constraints["stability_margin"])
        return self._stability_at[1]

    def stability_gradient(self, theta: np.ndarray) -> np.ndarray:
        """Forward differences of :meth:`stability` over the law's gains (the attitude gains,
        absent from the design model, have zero derivative)."""
        base = self.stability(theta)
        lo, hi = self.spec.bounds()
        out, k = np.zeros(theta.size), 0
        for v in self.spec.variables:
            for _ in range(v.size):
                if not v.key.startswith("inner_loop."):
                    h = FD_STEP * max(1.0, abs(theta[k]))
                    h = h if theta[k] + h <= hi[k] else -h
                    th = theta.copy()
                    th[k] += h
                    out[k] = (self.stability(th) - base) / h
                k += 1
        return out

    def _bounds(self) -> np.ndarray:
        m = self.spec.constraints
        return np.array([m["min_barrier_margin"], -m["max_swing_deg"], -m["max_tilt_deg"], m["rotor_margin"]])

    def _seeds(self, trajectory, outputs: tuple[int, ...]) -> list[np.ndarray]:
        """The adjoint's inputs beyond (y0, z0, c, task) for one case's trajectory (Y, Z, M from
        its values) and the outputs to differentiate (0: J, 1-4: the soft minima): Y, Z, each
        period's seed (5 x D, column-major, one column per output) and the last row's (4 x D).
        J is the sum of the periods' stage costs (seed 1 on each); a soft minimum
        s_j = -(1/rho) log sum_k exp(-rho M_jk) has ds_j/dM_jk = its softmax weight."""
        Y, Z, M = trajectory
        N, D = self._N, len(outputs)
        M = M.reshape(N + 1, len(KS_RHO)).T  # column-major (4, N + 1): the periods, then the last row
        sig = np.zeros((N, D, N_OUT))  # period, output, row of the period's outputs
        last = np.zeros((D, len(KS_RHO)))
        for col, d in enumerate(outputs):
            if d == 0:
                sig[:, col, 0] = 1.0
                continue
            name = GRAPH_CONSTRAINTS[d - 1]
            e = np.exp(-KS_RHO[name] * (M[d - 1] - np.fmin.reduce(M[d - 1])))
            w = e / e.sum()
            sig[:, col, d], last[col, d - 1] = w[:N], w[N]
        return [Y, Z, np.ascontiguousarray(sig.ravel()), np.ascontiguousarray(last.ravel())]

    @staticmethod
    def _rollout_parts(loop, system, spec) -> tuple[ca.Function, ca.Function, int]:
        """(step, last, N): one control period ``step(y, z, c, t, task) -> (y+, z+, (stage cost,
        the period's worst barrier margin, -swing, -tilt, rotor margin))``; the trajectory's last
        row (t = duration) ``last(y_N, z_N, c, task) -> its four worst values``; N periods."""
        P, dt = loop.P, loop.dt
        N = int(round(spec.duration_s / (P * dt)))
        f_max = system.params.thrust_max
        y, z, cc, tk = ca.MX.sym("y", loop.ny), ca.MX.sym("z", loop.nz), ca.MX.sym("c", loop.C.size), ca.MX.sym("t")
        task = ca.MX.sym("task", TASK_SIZE)  # R_d, k_c, hover force, weights (position, swing, effort), nominal hover force
        out = loop.period_free(y, z, cc, ca.MX.zeros(6, P), loop.own_reference(cc))  # the set point the law was built with
        y_end, z_end, Y_sub, O, S, F, dom = out[0], out[1], out[2], out[3], out[5], out[7], out[9]
        sp, k_c, hover = task[TASK.R_d], task[TASK.k_c], task[TASK.hover]
        w_pos, w_swing, w_eff = task[TASK.w_position], task[TASK.w_swing], task[TASK.w_effort]
        t_sub = tk + dt * ca.DM(np.arange(P)).T  # times of the period's plant steps

        def sabs(x):
            return ca.sqrt(x**2 + EPS_ABS**2)

        e = O[OBS.R_b, :] - ca.repmat(sp, 1, P)
        pos = ca.sqrt(ca.sum1(e**2) + EPS_ABS**2)
        swing = sabs(O[OBS.alpha, :]) + sabs(O[OBS.beta, :])
        dF = F - ca.vertcat(0, 0, hover)
        stage = dt * ca.sum2(w_pos * t_sub * pos + w_swing * t_sub * swing) + w_eff * P * dt * ca.sumsqr(dF)
        # the exact integrand at each plant step (|.| unsmoothed: Objective.evaluate's), the
        # period's part of the stop test, and a sum that is finite only if every entry is
        track, effort = _exact_tracking(O, t_sub, task), _exact_effort(F, task)
        check = _vertcat_of(PERIOD_CHECK, integrand_sum=ca.sum2(track) + P * effort, first_integrand=track[0] + effort,
                            effort=effort, quiet=_quiet_margin(O, dom, cc[loop.C["stop_lo"]], cc[loop.C["stop_hi"]]),
                            finite=ca.sum1(ca.sum2(O)) + ca.sum1(ca.sum2(Y_sub)) + ca.sum1(y_end) + ca.sum1(F))
        step = ca.Function("design_period", [y, z, cc, tk, task], [y_end, z_end, ca.vertcat(stage, _worst_of(O, S, k_c, f_max)), check])
        # the trajectory's last row (t = duration): the first plant step of a period from the last
        # state, as the compiled loop computes it (the same period expression as the step's)
        check_last = _vertcat_of(LAST_CHECK, tracking=_exact_tracking(O[:, 0], tk, task),
                                 quiet=_quiet_margin(O[:, 0], dom, cc[loop.C["stop_lo"]], cc[loop.C["stop_hi"]]),
                                 finite=ca.sum1(O[:, 0]) + ca.sum1(F))
        last = ca.Function("design_last_row", [y, z, cc, tk, task], [_worst_of(O[:, 0], S[:, 0], task[TASK.k_c], f_max), check_last])
        return step, last, N

    @staticmethod
    def _rollout_function(loop, step: ca.Function, last: ca.Function, N: int) -> ca.Function:
        """One rollout: (y0, z0, c, task = (R_d, k_c, hover force, weights)) -> (J, the worst
        barrier margin, -swing, -tilt and rotor margin over time (exact), their soft minima, and
        the trajectory: Y (ny x N) and Z (nz x N) the states after each period, M (4 x N+1) each
        period's worst values and the last row's)."""
        P, dt = loop.P, loop.dt
        roll = step.mapaccum("design_rollout", N, [0, 1], [0, 1])
        y0, z0, c, tsk = ca.MX.sym("y0", loop.ny), ca.MX.sym("z0", loop.nz), ca.MX.sym("c", loop.C.size), ca.MX.sym("task", TASK_SIZE)
        res = roll(y0, z0, ca.repmat(c, 1, N), ca.DM(np.arange(N) * P * dt).T, ca.repmat(tsk, 1, N))
        end, check_end = last(res[0][:, -1], res[1][:, -1], c, N * P * dt, tsk)
        M = ca.horzcat(res[2][1:, :], end)
        exact = ca.vertcat(*[ca.mmin(M[k, :]) for k in range(4)])
        soft = ca.vertcat(*[_ks_min(M[k, :], KS_RHO[name]) for k, name in enumerate(KS_RHO)])
        # J on the trapezoid rule over the N P + 1 rows: dt (sum of every row's integrand) - dt/2 (first + last);
        # the last row (t = duration) holds the last period's force command, as the record does
        check, pc, lc = res[3], PERIOD_CHECK, LAST_CHECK
        f_first, f_end = check[pc.first_integrand, 0], check_end[lc.tracking] + check[pc.effort, N - 1]
        J_exact = dt * (ca.sum2(check[pc.integrand_sum, :]) + f_end) - dt / 2 * (f_first + f_end)
        quiet = ca.fmin(ca.mmin(check[pc.quiet, :]), check_end[lc.quiet])
        finite = ca.sum2(check[pc.finite, :]) + check_end[lc.finite]
        return ca.Function("design_case", [y0, z0, c, tsk], [ca.sum2(res[2][0, :]), exact, soft, res[0], res[1], M,
                                                             ca.vertcat(J_exact, quiet, finite)])  # CASE_VALUES's tail

    @staticmethod
    def _adjoint_function(loop, step: ca.Function, last: ca.Function, N: int, name: str, D: int) -> ca.Function:
        """The discrete adjoint of one rollout in D directions: (y0, z0, c, task, Y, Z, sig
        (5 D x N: each period's 5 x D seed, column-major), sig_last (4 D)) -> dc (nc x D), the
        derivative of sum_k sig_k^T out_k + sig_last^T last by c (out_k: period k's stage cost
        and four worst values, last: the last row's four worst values).

        Backwards over the periods, k = N-1 .. 0, with lambda the state adjoint (ny + nz x D):

            lambda_k = (d x_{k+1}/d x_k)^T lambda_{k+1} + (d out_k/d x_k)^T sig_k
            dc      += (d x_{k+1}/d c)^T lambda_{k+1}   + (d out_k/d c)^T sig_k

        (one period's reverse-mode derivative each, its forward pass recomputed from the stored
        y_k, z_k): the work memory of one period, not the whole rollout's tape that reverse mode
        through ``mapaccum`` keeps (tests/test_design.py checks it against that Jacobian)."""
        nc, n_w = loop.C.size, len(KS_RHO)
        rev, rev_last = step.reverse(D), last.reverse(D)
        ly, lz, dc = ca.MX.sym("ly", loop.ny, D), ca.MX.sym("lz", loop.nz, D), ca.MX.sym("dc", nc, D)
        yk, zk, tk, sig = ca.MX.sym("y", loop.ny), ca.MX.sym("z", loop.nz), ca.MX.sym("t"), ca.MX.sym("sig", N_OUT * D)
        ck, tsk = ca.MX.sym("c", nc), ca.MX.sym("task", TASK_SIZE)
        nom = [ca.MX(rev.sparsity_in(5 + i)) for i in range(4)]  # the nominal outputs it asks for: none, in practice
        if any(n.nnz() for n in nom):  # the derivative reuses a nominal output: give it the real ones
            nom = step(yk, zk, ck, tk, tsk)
        # the stop test and the exact cost are values only: a structurally zero seed
        sens = rev(yk, zk, ck, tk, tsk, *nom, ly, lz, ca.reshape(sig, N_OUT, D), ca.MX(step.size1_out(3), D))
        back_step = ca.Function(f"{name}_period", [ly, lz, dc, yk, zk, tk, sig, ck, tsk], [sens[0], sens[1], dc + sens[2]])
        sweep = back_step.mapaccum(f"{name}_sweep", N, [0, 1, 2], [0, 1, 2])

        y0, z0, c, task = ca.MX.sym("y0", loop.ny), ca.MX.sym("z0", loop.nz), ca.MX.sym("c", nc), ca.MX.sym("task", TASK_SIZE)
        Y, Z = ca.MX.sym("Y", loop.ny, N), ca.MX.sym("Z", loop.nz, N)
        S, s_last = ca.MX.sym("sig", N_OUT * D, N), ca.MX.sym("sig_last", n_w * D)
        T = N * loop.P * loop.dt
        nom_last = [ca.MX(rev_last.sparsity_in(5 + i)) for i in range(2)]
        if any(n.nnz() for n in nom_last):
            nom_last = last(Y[:, N - 1], Z[:, N - 1], c, T, task)
        end = rev_last(Y[:, N - 1], Z[:, N - 1], c, T, task, *nom_last, ca.reshape(s_last, n_w, D), ca.MX(last.size1_out(1), D))
        backwards = list(range(N - 1, -1, -1))
        Y_start, Z_start = ca.horzcat(y0, Y[:, :N - 1]), ca.horzcat(z0, Z[:, :N - 1])  # each period's starting state
        t = ca.DM(np.arange(N) * loop.P * loop.dt).T
        res = sweep(end[0], end[1], end[2], Y_start[:, backwards], Z_start[:, backwards], t[:, backwards], S[:, backwards],
                    ca.repmat(c, 1, N), ca.repmat(task, 1, N))
        dc_total = ca.densify(res[2][:, (N - 1) * D:])
        return ca.Function(name, [y0, z0, c, task, Y, Z, S, s_last], [dc_total], ["y0", "z0", "c", "task", "Y", "Z", "sig", "sig_last"],
                           ["dc"])


def _exact_tracking(O, t, task):
    """Objective.evaluate's tracking integrand at each column of O (plant steps at times t [s]):
    w_pos t |R_b - R_d| + w_swing t (|alpha| + |beta|), |.| unsmoothed."""
    n = O.size2()
    e = O[OBS.R_b, :] - ca.repmat(task[TASK.R_d], 1, n)
    return (task[TASK.w_position] * t * ca.sqrt(ca.sum1(e**2))
            + task[TASK.w_swing] * t * (ca.fabs(O[OBS.alpha, :]) + ca.fabs(O[OBS.beta, :])))


def _exact_effort(F, task):
    """Objective.evaluate's effort integrand of a held force command F [N]: w_eff |F - hover e_z|^2
    (hover: the nominal plant's, as Objective.evaluate takes it)."""
    return task[TASK.w_effort] * ca.sumsqr(F - ca.vertcat(0, 0, task[TASK.hover_nominal]))


def _vertcat_of(layout: Layout, **parts):
    """The column of a layout's scalar fields, in its order, from CasADi expressions named by field."""
    if set(parts) != set(layout.fields):
        raise ValueError(f"layout {layout.name}: got {sorted(parts)}, expected {sorted(layout.fields)}")
    return ca.vertcat(*(parts[f] for f in layout.fields))


def _quiet_margin(O, dom, lo, hi):
    """The stop test of :meth:`toolkit.compiled.loop.CompiledLoop._chunk_c`'s quiet flag as a
    margin: > 0 when every observation entry lies inside the stop rules' bounds [lo, hi]
    (:meth:`toolkit.simulation.stops.StopRules.bounds`) and every domain margin exceeds 1e-12,
    so no stop rule can fire (NaN is passed over by the minima: the finiteness sum tests it)."""
    n = O.size2()
    m = ca.fmin(ca.mmin(O - ca.repmat(lo, 1, n)), ca.mmin(ca.repmat(hi, 1, n) - O))
    return ca.fmin(m, ca.mmin(dom) - 1e-12) if dom.numel() else m


def _worst_of(O, S, k_c, f_max):
    """(barrier margin, -swing [deg], -tilt [deg], rotor margin [N]), worst over the columns of
    observations O and inner-loop signals S, as Objective.evaluate takes them from a trajectory."""
    n = O.size2()
    barrier = ca.mmin(ca.repmat(k_c, 1, n) - ca.fabs(O[OBS.R_b, :]))
    sw = ca.mmax(ca.fabs(ca.vertcat(O[OBS.alpha, :], O[OBS.beta, :]))) * 180 / math.pi
    tilt = ca.mmax(ca.fabs(O[OBS.euler.start:OBS.euler.start + 2, :])) * 180 / math.pi
    demand = S[INNER_OUT.rotor_demand, :]
    rotor = ca.fmin(ca.mmin(demand), f_max - ca.mmax(demand))
    return ca.vertcat(barrier, -sw, -tilt, rotor)
