"""The two optimisers every controller gets, with the same bookkeeping.

* :func:`sqp_tune`: SLSQP on the compiled rollouts' cost and constraints with their derivatives
  (:class:`toolkit.tuning.gradient.GradientObjective`), every iterate re-checked exactly;
* :func:`gradient_tune`: IPOPT on ``cost(theta)`` and ``g(theta) >= 0`` given as CasADi
  Functions (a known-answer test uses it);
* :func:`de_tune`: scipy's differential evolution on a Python callable (for controllers or
  constraints where gradients do not serve: the LQR's Riccati solve, the stability check),
  constraints as scipy ``NonlinearConstraint``.

Both return a :class:`TuneResult` with iterations, evaluations and wall time; an infeasible
problem is reported as such, with the closest point found.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.optimize import NonlinearConstraint, differential_evolution, minimize

from toolkit.errors import QuadloadError


@dataclass
class TuneResult:
    theta: np.ndarray
    cost: float
    constraints: np.ndarray  # g(theta) >= 0 means satisfied
    feasible: bool
    method: str
    iterations: int
    evaluations: int
    gradient_evaluations: int
    wall_s: float
    message: str
    history: list = field(default_factory=list)  # (evaluations, cost, max violation)

    @property
    def max_violation(self) -> float:
        return float(max(0.0, -self.constraints.min())) if self.constraints.size else 0.0

    def as_dict(self, labels=None) -> dict:
        return {
            "theta": dict(zip(labels, self.theta.tolist())) if labels else self.theta.tolist(),
            "cost": self.cost, "constraints": self.constraints.tolist(), "feasible": self.feasible,
            "max_violation": self.max_violation, "method": self.method, "iterations": self.iterations,
            "evaluations": self.evaluations, "gradient_evaluations": self.gradient_evaluations,
            "wall_s": self.wall_s, "message": self.message,
            "history": [list(h) for h in self.history],  # (evaluation or iterate, exact J, max violation)
        }


def gradient_tune(cost: ca.Function, g: ca.Function | None, theta0: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                  max_iter: int = 50, tol: float = 1e-8, scale: np.ndarray | None = None, print_level: int = 0) -> TuneResult:
    """IPOPT on min cost(theta) s.t. g(theta) >= 0, lb <= theta <= ub (``scale``: theta = scale * u)."""
    n = theta0.size
    scale = np.ones(n) if scale is None else np.asarray(scale, float)
    u = ca.MX.sym("u", n)
    theta = u * ca.DM(scale)
    f = cost(theta)
    gg = g(theta) if g is not None else ca.MX.zeros(0)
    counts = {"f": 0, "grad": 0}
    nlp = {"x": u, "f": f, "g": gg}
    opts = {"ipopt.max_iter": int(max_iter), "ipopt.tol": tol, "ipopt.print_level": print_level, "print_time": False,
            "ipopt.sb": "yes", "show_eval_warnings": False,
            "ipopt.hessian_approximation": "limited-memory", "ipopt.acceptable_tol": 1e-5, "ipopt.acceptable_iter": 5}
    solver = ca.nlpsol("design_ipopt", "ipopt", nlp, opts)
    t0 = time.perf_counter()
    res = solver(x0=theta0 / scale, lbx=lb / scale, ubx=ub / scale, lbg=0.0, ubg=ca.inf)
    wall = time.perf_counter() - t0
    stats = solver.stats()
    th = np.asarray(res["x"]).ravel() * scale
    # re-check: evaluate the cost and constraints again at the returned point
    c = float(cost(th))
    gv = np.asarray(g(th)).ravel() if g is not None else np.zeros(0)
    counts["f"] = int(stats.get("n_call_nlp_f", 0))
    counts["grad"] = int(stats.get("n_call_nlp_grad_f", 0))
    return TuneResult(theta=th, cost=c, constraints=gv, feasible=bool(gv.size == 0 or gv.min() >= -1e-6), method="ipopt",
                      iterations=int(stats.get("iter_count", 0)), evaluations=counts["f"], gradient_evaluations=counts["grad"],
                      wall_s=wall, message=str(stats.get("return_status", "")))


def de_tune(evaluate: Callable[[np.ndarray], tuple[float, np.ndarray]], theta0: np.ndarray, lb: np.ndarray, ub: np.ndarray,
            max_iter: int = 30, popsize: int = 6, seed: int = 0, workers: int = 1, progress=None) -> TuneResult:
    """Differential evolution (scipy) with constraints g(theta) >= 0 and theta0 in the first population;
    ``progress(generation, J, g)`` after each generation, with its best member."""
    if np.any(lb >= ub):
        raise QuadloadError("design bounds are empty (low >= high)")
    cache: dict[bytes, tuple[float, np.ndarray]] = {}
    count = [0]
    history = []

    def ev(th):
        key = np.asarray(th, float).tobytes()
        if key not in cache:
            count[0] += 1
            cache[key] = evaluate(np.asarray(th, float))
            c, gv = cache[key]
            history.append((count[0], float(c), float(max(0.0, -gv.min())) if gv.size else 0.0))
        return cache[key]

    n = theta0.size
    rng = np.random.default_rng(seed)
    pop = lb + (ub - lb) * rng.uniform(size=(max(5, popsize * n), n))
    pop[0] = theta0
    n_g = ev(theta0)[1].size
    constraints = [NonlinearConstraint(lambda th: ev(th)[1], 0.0, np.inf)] if n_g else ()
    generation = [0]

    def after_generation(xk, convergence=None):
        generation[0] += 1
        if progress is not None:
            progress(generation[0], *ev(xk))

    t0 = time.perf_counter()
    res = differential_evolution(lambda th: ev(th)[0], list(zip(lb, ub)), maxiter=int(max_iter), init=pop, seed=seed,
                                 constraints=constraints, polish=False, tol=1e-6, updating="immediate", workers=workers,
                                 callback=after_generation)
    wall = time.perf_counter() - t0
    th = np.asarray(res.x, float)
    c, gv = evaluate(th)
    return TuneResult(theta=th, cost=float(c), constraints=np.asarray(gv, float), feasible=bool(gv.size == 0 or gv.min() >= -1e-9),
                      method="differential_evolution", iterations=int(res.nit), evaluations=count[0], gradient_evaluations=0,
                      wall_s=wall, message=str(res.message), history=history)


FEASIBILITY_TOP = 0.5  # the feasibility phase aims this far inside every constraint (solver units)


def sqp_tune(problem, exact: Callable[[np.ndarray], tuple[float, np.ndarray]], theta0: np.ndarray, lb: np.ndarray,
             ub: np.ndarray, max_iter: int = 30, scale: np.ndarray | None = None, constraint_scale: np.ndarray | None = None,
             log=None, progress=None) -> TuneResult:
    """SLSQP (scipy: an SQP method with a BFGS Hessian, suited to a dozen variables and a few
    dense constraints) on ``problem.values(theta) -> (J, g)`` with g >= 0 and
    ``problem.gradients(theta) -> (dJ, dg)``; every iterate is re-evaluated by ``exact`` (the
    exact objective of the compiled rollouts: :meth:`GradientObjective.exact` reads it from the
    graph's rollouts when no run can stop) and the best exactly-feasible one is returned
    (the least violating one when none is). Each point's values are computed once (scipy asks
    for the cost and the constraints separately), its derivatives once.

    Two phases: from a start that violates a constraint, first a feasibility phase (maximise t
    subject to g / scale >= t, up to :data:`FEASIBILITY_TOP`; at most ``max_iter`` iterations,
    ended by the first iterate the exact re-check finds feasible), then ``max_iter`` iterations
    of the optimisation itself from the best point so far. An SQP iterate from an infeasible
    start otherwise trades cost against violation all the way and may end just outside.

    ``scale``: theta = scale * u (the solver works in u); ``constraint_scale``: g / scale is
    what the solver sees (units: one step of each constraint's natural size). A failed rollout
    (a CasADi error) ends the search with its message in the result, never swallowed."""
    t0 = time.perf_counter()
    theta0 = np.asarray(theta0, float)
    n = theta0.size
    scale = np.ones(n) if scale is None else np.asarray(scale, float)
    values: dict[bytes, tuple[float, np.ndarray]] = {}
    grads: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
    J0, g0 = problem.values(theta0)
    Js = max(abs(J0), 1e-9) if np.isfinite(J0) else 1.0
    gs = np.ones(np.size(g0)) if constraint_scale is None else np.asarray(constraint_scale, float)
    big = 1e6
    bounds = list(zip(lb / scale, ub / scale))

    def at(u):
        key = np.asarray(u, float).tobytes()
        if key not in values:
            J, g = problem.values(u * scale)
            g = np.asarray(g, float)
            # a rollout that blew up: a large finite cost and violation, so the line search backs off
            values[key] = (J / Js if np.isfinite(J) else big, np.where(np.isfinite(g), g / gs, -big))
        return values[key]

    def deriv(u):
        key = np.asarray(u, float).tobytes()
        if key not in grads:
            dJ, dg = problem.gradients(u * scale)
            grads[key] = (np.nan_to_num(dJ * scale / Js), np.nan_to_num(dg * scale[None, :] / gs[:, None]))
        return grads[key]

    points = []  # (theta, J, g) re-evaluated exactly

    def check(u):
        th = np.clip(np.asarray(u, float) * scale, lb, ub)
        J, g = exact(th)
        points.append((th, float(J), np.asarray(g, float)))
        if progress is not None:
            progress(len(points) - 1, J, g)
        return points[-1]

    def best():
        feasible = [p for p in points if p[2].min() >= 0]
        if feasible:
            return min(feasible, key=lambda p: p[1])
        return min(points, key=lambda p: (max(0.0, -p[2].min()), p[1]))

    def stop_when_feasible(v):
        if check(v[:-1])[2].min() >= 0:
            raise StopIteration

    check(theta0 / scale)
    messages, its = [], 0
    try:
        if points[0][2].min() < 0:
            u0 = theta0 / scale
            v0 = np.append(u0, min(float(np.min(at(u0)[1])), 0.0))
            res = minimize(lambda v: -v[-1], v0, jac=lambda v: np.append(np.zeros(n), -1.0), method="SLSQP",
                           bounds=bounds + [(None, FEASIBILITY_TOP)], callback=stop_when_feasible,
                           constraints=[{"type": "ineq", "fun": lambda v: at(v[:-1])[1] - v[-1],
                                         "jac": lambda v: np.hstack([deriv(v[:-1])[1], -np.ones((gs.size, 1))])}],
                           options={"maxiter": int(max_iter), "ftol": 1e-6})
            its += int(res.nit)
            messages.append(f"feasibility phase: {'a feasible iterate' if best()[2].min() >= 0 else res.message} "
                            f"after {int(res.nit)} iterations")
        u1 = best()[0] / scale
        res = minimize(lambda u: at(u)[0], u1, jac=lambda u: deriv(u)[0], method="SLSQP", bounds=bounds, callback=check,
                       constraints=[{"type": "ineq", "fun": lambda u: at(u)[1], "jac": lambda u: deriv(u)[1]}],
                       options={"maxiter": int(max_iter), "ftol": 1e-6})
        its += int(res.nit)
        messages.append(str(res.message))
        if not np.array_equal(np.clip(res.x * scale, lb, ub), points[-1][0]):
            check(res.x)
    except RuntimeError as exc:  # CasADi's error from a rollout: kept in the record
        messages.append(f"SQP failed: {_last_line(exc)}")
        if log:
            log(f"    {messages[-1]}")
    th, J, g = best()
    history = [(k, J_k, float(max(0.0, -g_k.min()))) for k, (_, J_k, g_k) in enumerate(points)]
    return TuneResult(theta=th, cost=float(J), constraints=g, feasible=bool(g.min() >= 0), method="sqp", iterations=its,
                      evaluations=len(values) + 1, gradient_evaluations=len(grads), wall_s=time.perf_counter() - t0,
                      message="; ".join(messages), history=history)


def _last_line(exc: BaseException) -> str:
    """The informative line of a CasADi error (its last non-empty line, without the SWIG source prefix)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    text = lines[-1] if lines else type(exc).__name__
    return text.split(": ", 1)[1] if text.startswith("/") and ": " in text else text
