"""The design objective and constraints, evaluated on rollouts of the multibody plant's compiled
twin (``toolkit.compiled``; identical to the ``pin.aba`` loop to 1e-8), or of any plant of
:data:`toolkit.simulation.run.PLANTS` on its reference loop (``plant='design'``: the paper's setting).

Per rollout (a case of ``design.scenarios`` on the nominal plant or one of its seeded
perturbations; the controller always knows only the nominal plant):

    J = w_position * integral t |R_b - R_d| dt + w_swing * integral t (|alpha| + |beta|) dt
        + w_effort * integral |F - (M+m) g e3|^2 dt

summed over rollouts. Constraints, each written c(theta) >= 0 (worst over the rollouts):
barrier margin - min_barrier_margin, max_swing - peak |swing|, max_tilt - peak |tilt|, the rotor
demands' distance to [rotor_margin, f_max - rotor_margin], the run finished (1) or stopped (-1),
and -max Re(eig) - stability_margin for the closed loop linearised at each case's set point.
"""

from __future__ import annotations

import copy
import math
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass

import numpy as np

from toolkit.compiled import rollout
from toolkit.errors import QuadloadError
from toolkit.laws import make_controller
from toolkit.model.barrier import box_margin
from toolkit.model.design import DesignModel
from toolkit.model.linearise import closed_loop_linearisation
from toolkit.simulation.run import plant_setting, run_scenario, scenario_for, system_for
from toolkit.simulation.scenario import Scenario, load_scenario, scenario_from_mapping, with_tables
from toolkit.tuning.spec import DesignSpec

SCENARIOS_KEPT = 64  # scenarios with a decision vector's gains that an Objective keeps (see Objective.scenario_at)
CONSTRAINT_NAMES = ("barrier_margin", "swing", "tilt", "rotor", "finished", "stability")


@dataclass(frozen=True)
class Case:
    scenario: Scenario  # nominal plant, the case's task and initial state
    plant: dict  # dotted perturbations of the plant (empty: nominal)
    label: str
    # "design": the rollout enters the cost and every constraint; "safety": only the safety
    # constraint (SAFETY_CONSTRAINTS), no cost: a counterexample from a verification campaign,
    # whose initial state may ask for more than the rotor margins or the cost are meant for
    role: str = "design"


# what a "safety" case enters: the barrier margin only (a campaign's swing limit is Assumption 1's
# 90 deg, not the table's 30 deg design limit, which a counterexample's push may exceed by design)
SAFETY_CONSTRAINTS = ("barrier_margin",)


class Recent:
    """The values of the last ``size`` keys asked for (a bounded memo of immutable values)."""

    def __init__(self, size: int):
        self.size = int(size)
        self._d: OrderedDict[Hashable, object] = OrderedDict()

    def get(self, key: Hashable, make: Callable[[], object]):
        """The value kept for ``key``, else ``make()`` (kept; the oldest key beyond ``size`` dropped)."""
        if key in self._d:
            self._d.move_to_end(key)
            return self._d[key]
        value = make()
        self._d[key] = value
        if len(self._d) > self.size:
            self._d.popitem(last=False)
        return value


def with_theta(scenario: Scenario, spec: DesignSpec, theta: np.ndarray) -> Scenario:
    """``scenario`` with the decision vector's gains set (validated like any scenario; only the
    edited tables again when that is all that can change, :func:`with_tables`)."""
    edits: dict[str, dict] = {}
    for key, value in spec.overrides(theta):
        table, name = key.split(".", 1)
        if table == "inner_loop":  # the tuned gain is the roll and pitch axes' value
            current = list(scenario.raw["inner_loop"][name])
            current[0] = current[1] = value
            value = current
        edits.setdefault(table, {})[name] = value
    return with_tables(scenario, edits)


def design_cases(scenario: Scenario, spec: DesignSpec, overrides=(), gains=()) -> list[Case]:
    """Every rollout of the objective: each case nominal, then ``perturbations`` seeded plants."""
    rng = np.random.default_rng(spec.perturbation_seed)
    cases = []
    for name in spec.scenarios:
        sc = load_scenario(name, overrides, gains=gains)
        raw = copy.deepcopy(dict(sc.raw))
        raw["duration_s"] = spec.duration_s
        sc = scenario_from_mapping(raw, sc.path)
        cases.append(Case(sc, {}, f"{name}/nominal"))
        for k in range(spec.perturbations):
            u = rng.uniform(size=3)
            plant = {
                "payload.mass": spec.ranges["payload_mass"][0] + u[0] * np.ptp(spec.ranges["payload_mass"]),
                "cable.rest_length": spec.ranges["cable_length"][0] + u[1] * np.ptp(spec.ranges["cable_length"]),
                "cable.stiffness": spec.ranges["cable_stiffness"][0] + u[2] * np.ptp(spec.ranges["cable_stiffness"]),
            }
            cases.append(Case(sc, {k2: float(v) for k2, v in plant.items()}, f"{name}/perturbed-{k}"))
    return cases


def trajectory_terms(traj, set_point, hover_force: float) -> dict:
    """The three objective integrals of one trajectory (trapezoid rule)."""
    t = traj.t
    e = np.linalg.norm(traj.quad_position - np.asarray(set_point), axis=1)
    sw = np.abs(traj.alpha) + np.abs(traj.beta)
    dF = traj.force_command - np.array([0.0, 0.0, hover_force])
    return {"itae_position": float(np.trapezoid(t * e, t)), "itae_swing": float(np.trapezoid(t * sw, t)),
            "effort": float(np.trapezoid(np.sum(dF**2, axis=1), t))}


def closed_loop_abscissa(controller, system) -> float:
    """Largest real part of the closed loop's physical modes, linearised at the set point on the
    design model (:func:`toolkit.model.linearise.closed_loop_linearisation` at the equilibrium the
    law declares: integrators that evolve are part of the loop, a neutral estimate is frozen)."""
    spec = controller.spec
    pd = DesignModel.params_vector(system.params)
    eq = spec.equilibrium(controller.params, pd)
    lin = closed_loop_linearisation(controller.law, controller.p, eq.x, eq.z, eq.frozen, system.design, pd)
    if not np.all(np.isfinite(lin.A)):
        return math.inf
    lam, physical = lin.physical_modes()
    return float(np.max(lam.real[physical]))


class Objective:
    """J(theta) and c(theta) >= 0 on compiled rollouts, for one controller."""

    def __init__(self, scenario: Scenario, spec: DesignSpec, overrides=(), gains=(), compile: bool = True,
                 engine: str = "compiled", extra_cases: tuple[Case, ...] = (), plant: str = "multibody"):
        """``extra_cases``: rollouts beyond the [design] table's (a counterexample-guided design
        adds the counterexamples its verification campaigns found); ``plant``: where they run
        (:data:`toolkit.simulation.run.PLANTS`; only the multibody plant has a compiled loop)."""
        if engine not in ("compiled", "reference"):
            raise QuadloadError(f"engine '{engine}' is unknown; valid: compiled, reference")
        if engine == "compiled" and not plant_setting(plant).compiled:
            raise QuadloadError(f"plant '{plant}' has no compiled loop: its objective runs on engine 'reference'")
        self.spec, self.compile, self.engine, self.plant = spec, compile, engine, plant
        self.cases = design_cases(scenario, spec, overrides, gains) + list(extra_cases)
        self.evaluations = 0
        # (id of a case's scenario, theta's bytes) -> that scenario with theta's gains: the cases
        # of one scenario, the stability constraint and its differences share them
        self._at = Recent(SCENARIOS_KEPT)
        self._results = Recent(SCENARIOS_KEPT)  # theta's bytes -> (J, c, rows) of evaluate (read-only)

    def scenario_at(self, scenario: Scenario, theta: np.ndarray) -> Scenario:
        """:func:`with_theta` of one of the cases' scenarios, memoised for the last
        :data:`SCENARIOS_KEPT` (scenario, theta) pairs (a Scenario is immutable)."""
        key = (id(scenario), np.asarray(theta, float).tobytes())
        return self._at.get(key, lambda: with_theta(scenario, self.spec, theta))

    def _simulate(self, case: Case, sc: Scenario, ctl):
        """One case's trajectory with the controller ``ctl`` built for ``sc`` (the nominal plant)."""
        if self.engine == "compiled":
            return rollout(sc, ctl, plant_params=case.plant or None, compile=self.compile).trajectory
        # the plant's reference loop (pin.aba on the multibody plant) on the true plant, the controller built for the nominal one
        true = copy.deepcopy(dict(sc.raw))
        true["plant"] = {**true.get("plant", {}), **case.plant}
        sc_true = scenario_from_mapping(true, sc.path)
        return run_scenario(sc_true, ctl, plant=self.plant)

    def evaluate(self, theta: np.ndarray, detail: bool = False, progress=None):
        """(J, c) at theta, from full rollouts (exact: no smoothing). ``detail`` adds per-case
        numbers; ``progress()`` is called after each rollout. A theta evaluated before (the
        start, an SQP iterate kept as the best) is not simulated again: the rollouts are
        deterministic, its numbers are returned as copies."""
        key = np.asarray(theta, float).tobytes()
        J, g, rows = self._results.get(key, lambda: self._evaluate(theta, progress)) if progress is None \
            else self._evaluate(theta, progress)
        return (J, g.copy(), copy.deepcopy(rows)) if detail else (J, g.copy())

    def _evaluate(self, theta: np.ndarray, progress):
        s, w = self.spec, self.spec.weights
        self.evaluations += 1
        J = 0.0
        worst = dict.fromkeys(CONSTRAINT_NAMES, math.inf)
        rows = []
        abscissa: dict[int, float] = {}  # per scenario: the law is built for its nominal plant whatever the case's
        for case in self.cases:
            try:
                sc = self.scenario_at(case.scenario, theta)
                system = system_for(sc)
                ctl = make_controller(s.controller, scenario_for(sc, self.plant))
            except QuadloadError as exc:  # e.g. an LQR weight set with no stabilising solution
                worst["finished"] = -1.0
                rows.append({"case": case.label, "error": str(exc)})
                J += 1e6
                continue
            traj = self._simulate(case, sc, ctl)
            hover = system.params.total_mass * system.params.gravity
            terms = trajectory_terms(traj, sc.task.set_point, hover)
            finished = traj.finished and traj.t[-1] >= s.duration_s - 1e-9
            cost = w["w_position"] * terms["itae_position"] + w["w_swing"] * terms["itae_swing"] + w["w_effort"] * terms["effort"]
            if not finished:  # a stopped run saved the cost of its missing time: charge it
                cost += 1e3 * (s.duration_s - traj.t[-1])
            if case.role == "safety":
                cost = 0.0
            J += cost
            margin = float(box_margin(traj.quad_position, sc.task.k_c).min())
            swing = float(np.degrees(np.abs(np.stack([traj.alpha, traj.beta])).max()))
            tilt = float(np.degrees(np.abs(traj.quad_euler[:, :2]).max()))
            demand = traj.signals["rotor_demand"]
            rotor = float(min(demand.min(), system.params.thrust_max - demand.max()))
            if id(case.scenario) not in abscissa:
                abscissa[id(case.scenario)] = closed_loop_abscissa(ctl, system)
            c = {
                "barrier_margin": margin - s.constraints["min_barrier_margin"],
                "swing": s.constraints["max_swing_deg"] - swing,
                "tilt": s.constraints["max_tilt_deg"] - tilt,
                "rotor": rotor - s.constraints["rotor_margin"],
                "finished": 1.0 if finished else -1.0,
                "stability": -abscissa[id(case.scenario)] - s.constraints["stability_margin"],
            }
            for k, v in c.items():
                if case.role == "design" or k in SAFETY_CONSTRAINTS:
                    worst[k] = min(worst[k], v)
            rows.append({"case": case.label, "status": traj.status.value, "reason": traj.reason, "cost": cost, **terms,
                         "barrier_margin_m": margin, "peak_swing_deg": swing, "peak_tilt_deg": tilt, "rotor_margin_N": rotor})
            if progress is not None:
                progress()
        g = np.array([worst[k] for k in CONSTRAINT_NAMES])
        g.flags.writeable = False
        return J, g, rows
