"""The jobs the command line runs: one simulation written to a directory, and the main demo.

They compose the library (simulation, compiled loop, tuning, reproduction, verification, viz);
:mod:`toolkit.cli` only parses arguments and dispatches here.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

from toolkit.compiled import compilable, rollout
from toolkit.errors import QuadloadError
from toolkit.io import write_json
from toolkit.laws import controller_names, make_controller, spec_of
from toolkit.reproduction.claims import paper_law
from toolkit.reproduction.report import CASES, reproduce
from toolkit.simulation import metrics
from toolkit.simulation.figures import run_figures
from toolkit.simulation.paper_metrics import load_paper
from toolkit.simulation.run import plant_setting, run_scenario, scenario_for
from toolkit.simulation.scenario import SCENARIO_DIR, load_scenario
from toolkit.simulation.trajectory import save_trajectory
from toolkit.tuning.pareto import design_sweep, write_fronts
from toolkit.tuning.tune import provenance_of, tune
from toolkit.viz.animation import write_animation, write_comparison
from verification.campaign import CampaignSpec, evaluate_index
from verification.verify import run_verification

ENGINES = ("reference", "compiled", "vm")


def simulate_to(out: Path, case: str, controller: str, overrides: list[str], html: bool = False, gains=(),
                engine: str = "reference", plot: bool = False, plant: str = "multibody") -> dict:
    """Run one scenario and write ``trajectory.npz`` and ``metrics.json`` (and ``animation.html``,
    and with ``plot`` the PNGs of :func:`toolkit.simulation.figures.run_figures` in figures/).

    ``plant``: a name of :data:`toolkit.simulation.run.PLANTS` (the multibody plant, or the
    paper's own setting ``design`` / ``design-ideal``). ``engine`` (multibody only): 'reference'
    (the pin.aba loop), 'compiled' or 'vm' (toolkit.compiled, C or CasADi's virtual machine; a
    controller that cannot be compiled runs on the reference). A scenario with a ``[true_plant]``
    (a counterexample file) builds the controller on ``[plant]`` and simulates the true plant, on
    every engine."""
    setting = plant_setting(plant)
    if engine != "reference" and not setting.compiled:
        raise QuadloadError(f"--engine {engine} compiles the multibody loop; plant '{plant}' runs on --engine reference")
    scenario = load_scenario(case, overrides, gains=gains)
    t0 = time.perf_counter()
    if engine == "reference":
        traj = run_scenario(scenario, controller, plant=plant)
    elif scenario.true_plant is not None:
        traj = rollout(scenario, controller, plant_params=scenario.true_plant, controller_params="nominal",
                       compile=engine == "compiled").trajectory
    else:
        traj = rollout(scenario, controller, compile=engine == "compiled").trajectory
    wall = time.perf_counter() - t0
    p = scenario.simulated_plant
    m = metrics.compute(traj, scenario.task.k_c, p.total_mass * p.gravity)
    m["scenario"] = scenario.name
    m["controller"] = controller
    m["wall_time_s"] = wall
    m["engine"] = traj.meta.get("engine", "reference")
    m["plant"] = setting.name
    m["scenario_as_run"] = scenario_for(scenario, plant).raw
    out.mkdir(parents=True, exist_ok=True)
    save_trajectory(traj, out / "trajectory.npz")
    if html:
        write_animation(traj, out / "animation.html", k_c=scenario.task.k_c, title=f"{scenario.name} / {controller}")
        m["animation"] = "animation.html"
    if plot:
        paths = run_figures(traj, scenario.task.k_c, p.thrust_max, out / "figures", title=f"{scenario.name} / {controller}")
        m["figures"] = [path.name for path in paths]
    write_json(out / "metrics.json", m)
    return m


def summary_line(name: str, m: dict) -> str:
    """One line of a run's metrics for the console."""
    st = m["settling_time_s"]["all"]
    return (f"{name:<14} {m['status']:<20} settle {('%.2f s' % st) if st is not None else 'never':>9}  "
            f"peak swing {max(m['peak_swing_deg'].values()):6.2f} deg  barrier margin {m['min_barrier_margin']:+.3f} m  "
            f"wall {m['wall_time_s']:.2f} s")


# examples/gains/tuned: tuned overlays and fronts, each with its provenance (a 'quadload design' run directory of its
# own: examples/gains itself holds quadload calibrate's files, which that command writes without a run manifest)
SHIPPED_GAINS = SCENARIO_DIR.parent / "gains" / "tuned"
SHIPPED_LIVE = SCENARIO_DIR.parent / "gains" / "live"  # the live tuning's command, run once and shipped (a reference)
PARETO_WEIGHTS = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0)  # swing weights of the fronts (w_position = 1)
# the fast demo's live tuning: one case, the nominal plant, a short horizon (seconds, not minutes)
LIVE_TUNING = ['design.scenarios=["case1"]', "design.perturbations=0", "design.duration_s=6"]


def demo(out: Path, names: list[str] | None, design_budget: int, full: bool = False, log=print, overrides=()) -> int:
    """The main job: a plant sanity check; the tuned gains (shipped in examples/gains/tuned with their
    provenance, and one small live tuning; ``full``: every controller re-tuned on one objective,
    with its Pareto front); the reproduction of the paper's Cases 1-3 with the paper's and the
    tuned gains; two small verification campaigns (design model and multibody plant).
    ``overrides`` apply to every scenario (``--robot DIR`` arrives as one); the shipped gains were
    tuned for the bundled vehicle, so with overrides step 2 re-tunes as ``full`` does."""
    overrides = list(overrides)
    out = Path(out)
    names = names or controller_names(closed_loop=True)
    with Prefetch(names, overrides):
        return _demo(out, names, design_budget, full, log, overrides)


def _demo(out: Path, names: list[str], design_budget: int, full: bool, log, overrides: list) -> int:
    log("quadload demo (1/4): the plant alone, rotors off and at open-loop hover thrust (scenario 'swing')")
    for controller in (n for n in controller_names() if not spec_of(n).closed_loop):
        m = simulate_to(out / "plant" / controller, "swing", controller, overrides)
        log("  " + summary_line(controller, m))
    tunable = [n for n in names if spec_of(n).tunable]
    if full or overrides:
        log(f"quadload demo (2/4): {', '.join(tunable)} tuned on one objective (budget {design_budget}, 15 s rollouts), "
            f"swing weights {', '.join(f'{w:g}' for w in PARETO_WEIGHTS)}")
        # the demo's budget: a short horizon and one perturbed plant per case (quadload design runs the full table)
        design_sweep("case1", tunable, list(PARETO_WEIGHTS), out / "design",
                     overrides + [f"design.max_iter={design_budget}", f"design.generations={max(1, design_budget // 4)}",
                                  "design.perturbations=1", "design.duration_s=15"],
                     log=lambda s: log("  " + s), provenance=provenance_of(), jobs=2)
    else:
        log(f"quadload demo (2/4): the tuned gains shipped in {SHIPPED_GAINS} (quadload demo --full re-tunes them), "
            "and one small live tuning")
        shipped_design(tunable, out / "design", log=lambda s: log("  " + s))
        if tunable:
            live_tuning(tunable[0], design_budget, out / "design" / "live", log=lambda s: log("  " + s))
    # the calibrated gains exist to hold the laws against the paper's own numbers: the demo runs
    # them for the laws the paper reports (quadload reproduce runs every one); the NMPC's
    # calibrated runs, 1 kHz solves in the paper's setting, were a third of the step's CPU time
    paper = load_paper()
    reported = [n for n in names if any(n in paper.get(case, {}) for case in CASES)]
    log("quadload demo (3/4): the paper's Cases 1-3, every controller with the paper's and the tuned gains, "
        f"{', '.join(reported) or 'none'} with the calibrated ones too (the laws the paper reports), "
        "in the paper's setting and on the multibody plant")
    tables = reproduce(out / "reproduce", names, overrides, log=log, tuned=out / "design", animate=write_comparison, jobs=2,
                       calibrated_controllers=reported)
    for setting in dict.fromkeys(s for c in tables["claims"] for s in c["settings"]):
        rows = [c["settings"][setting] for c in tables["claims"] if setting in c["settings"]]
        log(f"  the paper's claims, {setting}: {sum(r['holds'] for r in rows)} of {len(rows)} hold in this run")
    law = paper_law()
    log(f"quadload demo (4/4): verification of the paper's controller ({law}), Case 2, Table 1 gains")
    reports = []
    for plant, samples, budget in (("design", 64, 30), ("multibody", 64, 6)):
        spec = CampaignSpec(case="case2", controller=law, plant=plant, seed=0, samples=samples, overrides=tuple(overrides))
        rep = run_verification(spec, out / "verify" / plant, scheduler="local", falsify_budget=budget, log=lambda s: None,
                               animate=write_animation)
        lyap, bar = rep["lyapunov"], rep["barrier"]
        log(f"  {plant:<9} {samples} samples: barrier violated in {bar['violations']}, min margin {bar['min_margin']:+.4f} m; "
            f"V_dot > tol in {lyap['positive_fraction']:.1%} of the time, max {lyap['max_vdot']:+.3g}; "
            f"{len(rep['counterexamples'])} counterexamples")
        reports.append(out / "verify" / plant / "report.html")
    log(f"reports: {out / 'reproduce' / 'index.html'}, " + ", ".join(str(r) for r in reports))
    return 0


def prefetch_compiles(names: list[str], overrides: list) -> None:
    """Build, and compile into the cache, what the demo's steps 3 and 4 will ask for, in the order
    they ask: per controller (solver-per-step laws first, as the reproduction runs them) its
    multibody run's compiled loop or the NMPC's QP data, then one sample of each verification
    campaign (the design-plant ODE and monitors, the multibody loop with its monitors). The same
    calls as those steps make (the same cache keys); what is in the cache already is only loaded."""
    scenario = scenario_for(load_scenario("case1", [*overrides, "duration_s=0.1"]), "multibody")
    for name in sorted(names, key=lambda n: spec_of(n).law is not None):
        ctl = make_controller(name, scenario)  # the NMPC compiles its QP data here
        if compilable(ctl) is None:
            rollout(scenario, ctl)
    for plant in ("design", "multibody"):
        evaluate_index(CampaignSpec(case="case2", controller=paper_law(), plant=plant, seed=0, samples=1,
                                    overrides=tuple(overrides)), 0)


class Prefetch:
    """:func:`prefetch_compiles` in a background process at the lowest CPU priority (nice 19), from
    the start of the demo: its compilers take the core the demo's own work leaves idle (steps 1-2
    run one process) and give it back at once when the demo wants it. Quiet: a compile it fails
    is tried again, and reported, by the step that needs it. Closed (Ctrl-C, an error, the end):
    interrupted like the demo, so it kills its compilers and leaves no file in the cache."""

    def __init__(self, names: list[str], overrides: list):
        code = "import json, sys; from toolkit.jobs import prefetch_compiles; prefetch_compiles(*json.loads(sys.argv[1]))"
        # the child imports this checkout's toolkit (first on its PYTHONPATH), whatever its working directory holds
        root = str(Path(__file__).resolve().parents[1])
        path = os.pathsep.join([root] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))
        self.proc = subprocess.Popen([sys.executable, "-c", code, json.dumps([list(names), list(overrides)])],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                     env={**os.environ, "QUADLOAD_PROGRESS": "0", "PYTHONPATH": path}, preexec_fn=_lowest_priority)

    def __enter__(self) -> Prefetch:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.proc.poll() is None:  # still compiling: stop it the way Ctrl-C does
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _lowest_priority() -> None:
    os.nice(19)


def live_tuning(controller: str, budget: int, out: Path, log=print, source: Path = SHIPPED_LIVE) -> dict:
    """A small real tuning (case1 alone, nominal plant, 6 s: :data:`LIVE_TUNING`) and how it
    compares with the overlay shipped for the same command in ``source`` (SQP and the compiled
    rollouts are deterministic: the same gains to rounding on the machine that made them)."""
    live = [*LIVE_TUNING, f"design.max_iter={budget}", f"design.generations={max(1, budget // 3)}"]
    rec = tune("case1", controller, live, log=lambda s: log("  " + s))
    log(f"live: {controller} on case1 alone (nominal plant, 6 s rollouts): objective {rec['start']['J']:.4g} -> "
        f"{rec['tuned']['J']:.4g}, {'every constraint holds' if rec['feasible'] else 'INFEASIBLE'} "
        f"(pin.aba re-check {rec['reference_recheck']['J']:.4g}); {rec['wall_s']:.1f} s")
    write_json(out / f"design_{controller}.json", rec)
    shipped = source / f"{controller}.toml"
    if shipped.is_file():
        meta = tomllib.loads(shipped.read_text()).get("meta", {})
        same = meta.get("overrides") == rec["overrides"]
        diff = abs(rec["tuned"]["J"] - meta.get("objective_tuned", float("nan"))) / max(abs(rec["tuned"]["J"]), 1e-12)
        log(f"  the shipped {shipped} ({meta.get('command')}): objective {meta.get('objective_tuned', float('nan')):.6g}, "
            + (f"relative difference {diff:.1e}" if same else "made with other settings"))
    return rec


def shipped_design(names: list[str], out: Path, log=print, source: Path = SHIPPED_GAINS) -> dict:
    """Copy the shipped overlays of ``names`` and their fronts into ``out`` (as a design run
    writes them: ``<controller>.toml``, fronts.json, fronts.png) and log each one's provenance."""
    out.mkdir(parents=True, exist_ok=True)
    copied = {}
    for name in names:
        path = source / f"{name}.toml"
        if not path.is_file():
            log(f"{name}: no shipped overlay in {source} (quadload demo --full tunes it)")
            continue
        meta = tomllib.loads(path.read_text()).get("meta", {})
        log(f"{name}: objective {meta.get('objective_start', float('nan')):.4g} -> {meta.get('objective_tuned', float('nan')):.4g} "
            f"(pin.aba {meta.get('objective_reference', float('nan')):.4g}), seed {meta.get('seed')}, "
            f"quadload {meta.get('quadload_version')}, {meta.get('date')}")
        log(f"  made by: {meta.get('command')}")
        shutil.copyfile(path, out / path.name)
        copied[name] = out / path.name
    fronts = source / "fronts.json"
    if fronts.is_file():
        data = json.loads(fronts.read_text())
        points = {k: v["points"] for k, v in data.items() if k in names}
        write_fronts(points, out)
        log("fronts: " + ", ".join(f"{k} {sum(1 for p in v if p.get('w_swing') is not None)} feasible points"
                                   for k, v in points.items()) + f" ({out / 'fronts.png'})")
    return copied
