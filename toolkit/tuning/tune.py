"""``quadload design``: tune one controller, write its gains as a TOML overlay and the record.

Gradient-based (SQP on the compiled CasADi graph of the rollouts and its discrete adjoint,
:mod:`toolkit.tuning.gradient`) for every law the compiled loop runs; derivative-free
(differential evolution on the exact compiled rollouts) for the others, on request
(``method='de'``), and whenever no SQP iterate passes the exact re-check. Every result is
re-simulated with the exact objective and constraints, on the compiled loop and on the
``pin.aba`` reference loop, before it is reported.
"""

from __future__ import annotations

import json
import math
import shlex
import sys
import time
from datetime import datetime, timezone
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from toolkit.errors import QuadloadError
from toolkit.io import atomic_write
from toolkit import __version__
from toolkit.compiled import compilable
from toolkit.laws import make_controller
from toolkit.progress import above
from toolkit.progress import bar as progress_bar
from toolkit.simulation.run import plant_setting
from toolkit.simulation.scenario import load_scenario
from toolkit.tuning.gradient import SMOOTH_CONSTRAINTS, GradientObjective
from toolkit.tuning.objective import CONSTRAINT_NAMES, Objective
from toolkit.tuning.optimise import TuneResult, de_tune, sqp_tune
from toolkit.tuning.spec import design_spec


# what the SQP solver sees per constraint: one unit is a step of this size [m, deg, deg, N, 1/s]
CONSTRAINT_SCALE = {"barrier_margin": 0.05, "swing": 1.0, "tilt": 1.0, "rotor": 0.1, "stability": 0.02}


def tune(case: str, controller: str, overrides=(), gains=(), method: str | None = None, log=print,
         extra_cases: tuple = (), start: np.ndarray | None = None, progress: bool = True, plant: str = "multibody") -> dict:
    """Tune ``controller`` on the [design] table of ``case`` (plus ``extra_cases``, rollouts
    :class:`toolkit.tuning.objective.Case` beyond the table's); returns the JSON-ready record.

    ``start``: the decision vector to start from (a warm start: a neighbouring Pareto point);
    default the scenario's gains. The record's 'start' is always the scenario's gains.
    ``progress``: a progress bar per solver on stderr (tqdm; off when stderr is not a terminal).
    ``plant``: where the rollouts run (:data:`toolkit.simulation.run.PLANTS`): the multibody
    plant's compiled loop (gradients available), or another plant's reference loop (the paper's
    setting: derivative-free only)."""
    log = above(log)
    setting = plant_setting(plant)
    scenario = load_scenario(case, overrides, gains=gains)
    spec = design_spec(scenario, controller)
    if setting.compiled:
        reason = compilable(make_controller(controller, scenario))
    else:
        reason = f"plant '{plant}' has none"
    method = method or ("sqp" if reason is None else "de")
    if method not in ("sqp", "de"):
        raise QuadloadError(f"design method '{method}' is unknown; valid: sqp, de")
    if method == "sqp" and reason is not None:
        raise QuadloadError(f"design method 'sqp' differentiates the compiled multibody loop; {reason}: use 'de'")
    objective = Objective(scenario, spec, overrides, gains, engine="compiled" if setting.compiled else "reference",
                          extra_cases=tuple(extra_cases), plant=plant)
    theta_s = spec.start()
    lo, hi = spec.bounds()
    J0, g0, rows0 = objective.evaluate(theta_s, detail=True)
    theta0 = theta_s if start is None else np.clip(np.asarray(start, float), lo, hi)
    log(f"design {controller}: {spec.size} gains, {len(objective.cases)} rollouts of {spec.duration_s:g} s; start J = {J0:.4g}, "
        f"worst constraint {g0.min():+.3g} ({CONSTRAINT_NAMES[int(np.argmin(g0))]})"
        + ("" if start is None else "; warm start from a neighbouring design"))
    t0 = time.perf_counter()
    runs = []
    if method == "sqp":
        go = GradientObjective(objective)
        if go.compile_info is not None:
            log(f"  rollout cost, constraints and their adjoint compiled to C in {go.compile_info.seconds:.1f} s"
                f"{' (cached)' if go.compile_info.cached else ''}")
        scale = np.maximum(np.abs(theta0), (hi - lo) / 100)
        phases = 2 if start is None and g0.min() < 0 else 1  # a feasibility phase first from an infeasible start
        with _bar(f"design {controller} (sqp)", phases * spec.max_iter + 2, progress) as show:
            # each iterate's exact re-check: from the graph's rollouts when they show every case runs to the end
            # (the exact rollouts' own numbers, to 1e-9), else on the exact rollouts themselves
            res = sqp_tune(go, go.exact, theta0, lo, hi, max_iter=spec.max_iter, scale=scale,
                           constraint_scale=np.array([CONSTRAINT_SCALE[k] for k in SMOOTH_CONSTRAINTS]), log=log, progress=show)
        runs.append(res)
        log(f"  sqp: {res.iterations} iterations, {res.evaluations} evaluations, {res.gradient_evaluations} gradients, "
            f"{res.wall_s:.1f} s ({res.message}); best exact re-check: J = {res.cost:.4g}, worst constraint {res.constraints.min():+.3g} "
            f"({go.exact_from_graph} re-checks from the graph's rollouts, {go.exact_rollouts} on the exact rollouts)")
        if not res.feasible:
            log("  no iterate passes the exact re-check: differential evolution from the least violating one")
            method = "de"
            theta0 = res.theta
    if method == "de":
        with _bar(f"design {controller} (de)", spec.generations + 1, progress) as show:
            res = de_tune(objective.evaluate, theta0, lo, hi, max_iter=spec.generations, popsize=spec.popsize,
                          seed=spec.perturbation_seed, progress=show)
        runs.append(res)
        log(f"  differential evolution: {res.iterations} generations, {res.evaluations} evaluations, {res.wall_s:.1f} s; "
            f"J = {res.cost:.4g}, worst constraint {res.constraints.min():+.3g}")
    best = _best(runs)
    J1, g1, rows1 = objective.evaluate(best.theta, detail=True)
    wall = time.perf_counter() - t0
    # re-simulated on the plant's reference loop (on the multibody plant: pin.aba, not only the compiled twin it was tuned on)
    reference = Objective(scenario, spec, overrides, gains, engine="reference", extra_cases=tuple(extra_cases), plant=plant)
    where = "the pin.aba loop" if setting.compiled else f"the {plant} plant's reference loop"
    with progress_bar(f"design {controller}: re-check on {where}", len(reference.cases), unit="rollout",
                      enabled=progress) as b:
        J_ref, g_ref = reference.evaluate(best.theta, progress=lambda: b.update(1))
    log(f"  re-simulated on {where}: J = {J_ref:.5g}, worst constraint {g_ref.min():+.3g}")
    record = {
        "controller": controller, "case": case, "plant": plant, "overrides": list(overrides), "labels": spec.labels(),
        "seed": spec.perturbation_seed,
        "start": {"theta": theta_s.tolist(), "J": J0, "constraints": dict(zip(CONSTRAINT_NAMES, g0.tolist())), "cases": rows0},
        "warm_start": None if start is None else theta0.tolist(),
        "tuned": {"theta": best.theta.tolist(), "J": J1, "constraints": dict(zip(CONSTRAINT_NAMES, g1.tolist())), "cases": rows1,
                  "gains": spec.as_table(best.theta, scenario)},
        "reference_recheck": {"J": J_ref, "constraints": dict(zip(CONSTRAINT_NAMES, g_ref.tolist()))},
        "feasible": bool(g1.min() >= 0 and g_ref.min() >= 0), "improved": bool(J1 < J0),
        "solvers": [r.as_dict(spec.labels()) for r in runs], "wall_s": wall,
        "objective_evaluations": objective.evaluations, "weights": spec.weights, "constraint_bounds": spec.constraints,
    }
    return record


@contextmanager
def _bar(label: str, total: int, enabled: bool):
    """A progress bar over a solver's iterations (or generations), showing the best exact J so far."""
    best = [math.inf]
    with progress_bar(label, total, unit="it", enabled=enabled) as b:
        def show(k: int, J: float, g: np.ndarray) -> None:
            if g.min() >= 0:
                best[0] = min(best[0], J)
            b.set_postfix_str(f"J {J:.4g}, worst {g.min():+.3g}, best feasible {best[0]:.4g}", refresh=False)
            b.update(1)

        yield show


def _best(runs: list[TuneResult]) -> TuneResult:
    feasible = [r for r in runs if r.feasible]
    pool = feasible or runs
    return min(pool, key=lambda r: (r.max_violation if not feasible else 0.0, r.cost))


def provenance_of(argv=None) -> dict:
    """Who made an overlay: the exact command line, the date (UTC) and quadload's version."""
    argv = sys.argv[1:] if argv is None else list(argv)
    return {"command": shlex.join(["quadload", *argv]), "date": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "quadload_version": __version__}


def write_outputs(record: dict, out: Path, provenance: dict | None = None) -> tuple[Path, Path]:
    """``<controller>.toml`` (the overlay, usable with --gains) and ``design_<controller>.json``.
    An infeasible result writes only the record (named so) and raises. ``provenance``
    (:func:`provenance_of`; default: the equivalent single-controller command, now) is written
    into both: the command, the date, quadload's version, beside the seed and the objective."""
    out = Path(out)
    ctl = record["controller"]
    if provenance is None:
        plant = record.get("plant", "multibody")
        provenance = provenance_of(["design", "--case", record["case"], "--controller", ctl,
                                    *([] if plant == "multibody" else ["--plant", plant]),
                                    *[a for o in record["overrides"] for a in ("--set", o)]])
    prov = {**provenance, "seed": int(record["seed"]), "objective_start": record["start"]["J"],
            "objective_tuned": record["tuned"]["J"], "objective_reference": record["reference_recheck"]["J"]}
    record = {**record, "provenance": prov}
    text = json.dumps(record, indent=2, default=float) + "\n"
    if not record["feasible"]:
        path = out / f"design_{ctl}.infeasible.json"
        atomic_write(path, lambda tmp: tmp.write_text(text))
        worst = min(record["tuned"]["constraints"].items(), key=lambda kv: kv[1])
        raise QuadloadError(f"no {ctl} gains within the bounds satisfy every constraint: the closest point found violates "
                            f"'{worst[0]}' by {-worst[1]:.4g}; it is recorded in {path}")
    plant = record.get("plant", "multibody")
    tuned_on, recheck = (("the compiled multibody rollouts", "the pin.aba loop") if plant == "multibody"
                         else (f"the {plant} plant's rollouts", f"the {plant} plant's reference loop"))
    lines = [f"# Tuned by: {prov['command']}",
             f"# quadload {prov['quadload_version']}, {prov['date']}; case {record['case']}, w_swing = {record['weights']['w_swing']:g}, "
             f"perturbation seed {prov['seed']}",
             f"# objective {prov['objective_start']:.6g} -> {prov['objective_tuned']:.6g} on {tuned_on} "
             f"({prov['objective_reference']:.6g} re-simulated on {recheck}); every constraint holds on both",
             "[meta]", f'controller = "{ctl}"', f'plant = "{plant}"']
    lines += [f"{key} = {json.dumps(value)}" for key, value in prov.items()]
    lines += [f"overrides = {json.dumps(record['overrides'])}", ""]
    for section, table in record["tuned"]["gains"].items():
        lines.append(f"[{section}]")
        for key, value in table.items():
            lines.append(f"{key} = {json.dumps(value)}")
        lines.append("")
    overlay = out / f"{ctl}.toml"
    atomic_write(out / f"design_{ctl}.json", lambda tmp: tmp.write_text(text))
    atomic_write(overlay, lambda tmp: tmp.write_text("\n".join(lines)))
    return overlay, out / f"design_{ctl}.json"
