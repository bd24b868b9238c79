"""``quadload reproduce``: the paper's Cases 1-3 with every controller, in the paper's own setting
and on the multibody plant, with the paper's gains, the calibrated ones and (optionally) tuned ones.

Writes, under the output directory: ``<plant>/<case>/<run>/trajectory.npz`` and ``metrics.json``
(a run is '<controller>', '<controller>-calibrated' or '<controller>-tuned'), ``figures/*.png``
(the paper's Figs. 3-16 as small multiples, one column per setting), ``tables.md`` and
``tables.json`` (the paper's Tables 3, 4, 6 and 7 with three numbers per entry: the paper's, ours
in the paper's setting, ours on the multibody plant; a Case 3 table; the calibration's residuals;
each claim in each setting; the closest any run comes to each published number) and
``index.html``. Every number in them is computed by this run from its trajectories (the paper's
entries by :func:`toolkit.simulation.paper_metrics.table_numbers`, with the calibrated settling
bands for the calibrated runs).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import shutil
import time
import tomllib
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from toolkit.compiled import compilable, rollout
from toolkit.errors import QuadloadError
from toolkit.io import write_json, write_text
from toolkit.laws import make_controller, spec_of
from toolkit.progress import above
from toolkit.progress import bar as progress_bar
from toolkit.reproduction import figures
from toolkit.reproduction.claims import claims_by_setting, load_paper
from toolkit.reproduction.tables import closest_entries, front_distances, render_html, render_markdown
from toolkit.simulation import metrics
from toolkit.simulation.paper_metrics import Bands, table_numbers
from toolkit.simulation.run import plant_setting, run_scenario, scenario_for
from toolkit.simulation.scenario import SCENARIO_DIR, load_scenario
from toolkit.simulation.trajectory import load_trajectory, save_trajectory

CASES = ("case1", "case2", "case3")
PLANTS = ("design", "multibody")  # the paper's own setting, then the realistic plant
CALIBRATED = SCENARIO_DIR.parent / "gains" / "paper-calibrated.toml"
ENGINES = ("compiled", "reference")

DEVIATIONS = [
    "Case 1's k_c,z = 2 (Table 2) puts the goal z_d = 2 on its own barrier; we use k_c,z = 2.5.",
    "The paper's setting ('design'): the rigid-cable design model of eqs. (9)-(11) flown through the attitude model of eq. (12) under the attitude law of eq. (30), the desired attitude and thrust f = abs(F) of eq. (54), continuous in time (the law at every 1 ms step); no rotor, tilt or rate limits, as in the paper. The rigid cable cannot show the elastic stretch of the paper's Figs. 6 and 12.",
    "On the multibody plant the attitude law eq. (30) is mapped to body torques exactly (Euler kinematics and Euler's equations) instead of the near-hover model Lambda'' = chi + u; the paper's k_r Lambda term is set to 0; the rate set point the angle error asks for is capped (inner_loop.max_rate_rad_s), which leaves eq. (30) unchanged below the cap.",
    "The multibody plant's cable is elastic and unilateral (k_s = 200 N/m), its rotors have a 20 ms lag and a 4.5 N limit, and the mixer keeps torque authority before total thrust: the paper's MATLAB model gives none of these.",
    "The paper does not define its Case 3 disturbance: we use a 1 N, 0.2 s horizontal pulse on the payload at 10.5 s, identical for every controller.",
    "Settling ('adjusting') bands are not stated in the paper: the paper-gains and tuned runs use 2 % of the step or 2 cm (positions) and 1 deg (swing); the calibrated runs use the calibrated bands (a fraction of each signal's largest excursion, in the overlay's [meta]).",
    "The paper's Case 2 'overshoot' of alpha and beta (about 8 deg) is below its own initial swing (pi/8 = 22.5 deg): for a run released from a swing we report the largest abs(angle) after its first zero crossing; for one that starts hanging, the peak abs(angle).",
]


@dataclass(frozen=True)
class Run:
    """One column of the comparison: a run label, the law it runs, its gains overlays, its bands.
    ``setting_gains``: an overlay whose ``[meta] setting_only`` tables apply only on its ``plant``."""

    label: str
    law: str
    gains: tuple[str, ...]
    bands: Bands = Bands()
    provenance: str = ""
    setting_gains: str | None = None

    def gains_on(self, plant: str, out: Path) -> list[str]:
        """The overlays of this run on ``plant`` (a setting's own tables left out elsewhere)."""
        if self.setting_gains is None:
            return list(self.gains)
        return list(self.gains) + [str(setting_overlay(Path(self.setting_gains), plant, out))]


def calibrated_bands(path: Path) -> Bands:
    """The settling bands a calibrated overlay records in its ``[meta]`` (quadload calibrate writes them)."""
    meta = _meta(path)
    if "position_band_fraction" not in meta or "swing_band_fraction" not in meta:
        raise QuadloadError(f"gains file {path} records no settling bands ([meta] position_band_fraction, swing_band_fraction): "
                            "write it with quadload calibrate")
    return Bands(position_fraction=float(meta["position_band_fraction"]), swing_fraction=float(meta["swing_band_fraction"]))


def _meta(path: Path) -> dict:
    return tomllib.loads(Path(path).read_text()).get("meta", {})


def setting_overlay(path: Path, plant: str, out: Path) -> Path:
    """``path`` itself on the plant it was calibrated on; elsewhere a copy under ``out/gains``
    without its ``[meta] setting_only`` tables (the attitude gains of the paper's attitude model
    do not belong to the multibody plant's attitude loop)."""
    data = tomllib.loads(Path(path).read_text())
    meta = data.get("meta", {})
    drop = [t for t in meta.get("setting_only", []) if t in data]
    if meta.get("plant") == plant or not drop:
        return Path(path)
    lines = [f"# {path} on plant '{plant}': its tables {', '.join(drop)} apply only on plant '{meta.get('plant')}' and are left out", ""]
    for section, table in data.items():
        if section in drop or section == "meta":
            continue
        lines.append(f"[{section}]")
        lines += [f"{key} = {json.dumps(value)}" for key, value in table.items()]
        lines.append("")
    return write_text(out / "gains" / f"{Path(path).stem}-on-{plant}.toml", "\n".join(lines))


def _shown(path: Path) -> str:
    """``path`` relative to the repository when it is inside it (reports read the same on every checkout)."""
    try:
        return str(Path(path).resolve().relative_to(SCENARIO_DIR.parents[1]))
    except ValueError:
        return str(path)


def plan_runs(controllers: Sequence[str], gains: Sequence[str], tuned: Path | None, calibrated: Path | None,
              calibrated_controllers: Sequence[str] | None = None) -> list[Run]:
    """Every run: each controller with the paper's gains, calibrated (when the overlay is given;
    only those of ``calibrated_controllers`` when that is given) and tuned (when ``tuned`` holds
    its overlay)."""
    runs = [Run(c, c, tuple(gains), provenance=spec_of(c).gains_provenance) for c in controllers]
    if calibrated is not None:
        bands, meta = calibrated_bands(calibrated), _meta(calibrated)
        text = (f"calibrated to the paper's {meta.get('fit_case')} numbers in its own setting ({meta.get('command')}): {_shown(calibrated)}; "
                f"its {', '.join(meta.get('setting_only', [])) or 'no'} tables apply only on plant '{meta.get('plant')}'")
        runs += [Run(f"{c}-calibrated", c, tuple(gains), bands, text, str(calibrated)) for c in controllers
                 if calibrated_controllers is None or c in calibrated_controllers]
    if tuned is not None:
        for c in controllers:
            overlay = Path(tuned) / f"{c}.toml"
            if overlay.is_file():
                runs.append(Run(f"{c}-tuned", c, tuple(gains) + (str(overlay),),
                                provenance=f"tuned by quadload design on one objective and constraint set for every controller: {overlay}"))
    return runs


ROW_KEYS = ("status", "reason", "settling_time_s", "peak", "percent_overshoot", "peak_swing_deg", "swing_overshoot_deg",
            "swing_settling_time_s", "min_barrier_margin", "control_effort_N2s", "rotor_saturation_fraction",
            "tilt_limited_fraction", "peak_tilt_deg", "cable_tension_N", "cable_length_m", "controller_time_ms", "L_hat_final_m",
            "cable_length_final_m", "after_disturbance", "settling_band", "table", "bands", "plant")


def run_metrics(traj, scenario, bands: Bands) -> dict:
    """metrics.json of one run: every metric, the paper's entries with the run's bands (``table``),
    and, after a disturbance, the recovery (all from the trajectory alone)."""
    m = metrics.compute(traj, scenario.task.k_c, scenario.plant.total_mass * scenario.plant.gravity)
    if scenario.disturbances:
        m["after_disturbance"] = metrics.after_disturbance(traj, scenario.disturbances[0].start_s)
    m["table"], m["bands"], m["plant"] = table_numbers(traj, bands), bands.as_dict(), traj.meta.get("plant", "multibody")
    return m


def reproduce(out: Path, controllers: Sequence[str], overrides: Sequence[str] = (),
              log: Callable[[str], None] = print, animate=None, gains: Sequence[str] = (),
              tuned: Path | None = None, plants: Sequence[str] = PLANTS, calibrated: Path | None = CALIBRATED,
              engine: str = "compiled", progress: bool = True, jobs: int = 1,
              calibrated_controllers: Sequence[str] | None = None) -> dict:
    """Run every case with every controller on every plant and write the report; returns tables.json's content.

    ``calibrated``: a ``quadload calibrate`` overlay (default the committed one; None: no
    calibrated runs). ``tuned``: a directory of ``quadload design`` outputs; each
    ``<controller>.toml`` there adds a '<controller>-tuned' run, and its ``fronts.json`` /
    ``fronts.png`` are shown with their distance to the paper's points. ``animate(trajectories,
    path, k_c, title)``, when given, writes a side-by-side animation per plant, case and variant.
    ``engine``: 'compiled' runs every CasADi law on the multibody plant's compiled closed loop
    (the same trajectories as the reference loop to 1e-8, tests/test_compiled.py) and the others
    (the NMPC), and every other plant, on the reference loop; 'reference' runs all of them there.
    ``calibrated_controllers``: the controllers that get a calibrated run (None: every one).
    ``jobs`` > 1: the runs simulated in that many spawned processes first (each writes its
    trajectory.npz; the report is then made from those files, as :func:`run_metrics` would
    from any saved run), since the NMPC's runs take most of the time."""
    if engine not in ENGINES:
        raise QuadloadError(f"reproduce engine '{engine}' is unknown; valid: {', '.join(ENGINES)}")
    log = above(log)
    out = Path(out)
    plants = [plant_setting(p).name for p in plants]
    if calibrated is not None and not Path(calibrated).is_file():
        raise QuadloadError(f"calibrated gains file {calibrated} not found (quadload calibrate writes it)")
    runs = plan_runs(controllers, gains, tuned, calibrated, calibrated_controllers)
    results: dict[str, dict[str, dict[str, dict]]] = {p: {} for p in plants}
    all_figs: list[tuple[str, Path]] = []
    anims: dict[str, str] = {}
    paper = load_paper()
    subject = paper["claims"]["subject"]
    t_start = time.perf_counter()
    with progress_bar("reproduce", len(CASES) * len(plants) * len(runs), unit="run", enabled=progress) as bar:
        walls = _simulate_in_parallel(runs, plants, overrides, engine, out, jobs, bar) if jobs > 1 else {}
        for case in CASES:
            trajs: dict[str, dict] = {p: {} for p in plants}
            for plant in plants:
                results[plant][case] = {}
                for run in runs:
                    scenario = scenario_for(load_scenario(case, overrides, gains=run.gains_on(plant, out)), plant)
                    d = out / plant / case / run.label
                    if (case, plant, run.label) in walls:
                        traj, wall = load_trajectory(d / "trajectory.npz"), walls[case, plant, run.label]
                    else:
                        bar.set_postfix_str(f"{case} {plant} {run.label}", refresh=True)
                        t0 = time.perf_counter()
                        traj = _simulate(scenario, run.law, plant, engine)
                        wall = time.perf_counter() - t0
                        save_trajectory(traj, d / "trajectory.npz")
                        bar.update(1)
                    m = run_metrics(traj, scenario, run.bands)
                    m["wall_time_s"] = wall
                    m["engine"] = traj.meta.get("engine", "reference")
                    write_json(d / "metrics.json", m)
                    results[plant][case][run.label] = m
                    trajs[plant][run.label] = traj
                    st = m["table"]["settling_time_s"]
                    log(f"  {case:<6} {plant:<12} {run.label:<20} {m['status']:<20} settle {('%.2f s' % st) if st is not None else 'never':>8}  "
                        f"peak swing {max(m['peak_swing_deg'].values()):5.1f} deg  margin {m['min_barrier_margin']:+.3f} m  ({m['wall_time_s']:.1f} s, {m['engine']})")
                if animate is not None:
                    for variant in sorted({r.label.partition("-")[2] for r in runs}):
                        group = {r.label: trajs[plant][r.label] for r in runs if r.label.partition("-")[2] == variant}
                        path = out / plant / case / f"animation{'-' + variant if variant else ''}.html"
                        animate(group, path, k_c=scenario.task.k_c, title=f"{scenario.name} on {plant}: {', '.join(group)}")
                        anims[f"{case} on {plant}" + (f" ({variant} gains)" if variant else "")] = str(path.relative_to(out))
            t_d = scenario.disturbances[0].start_s if scenario.disturbances else None
            rows = {p: results[p][case] for p in plants}
            all_figs += figures.case_figures(case, trajs, scenario.task.set_point, out / "figures", rows, paper.get(case, {}), subject, t_d)
    labels = [r.label for r in runs]
    tables = {"paper_source": paper["source"], "controllers": list(controllers), "runs": labels, "plants": plants, "cases": {}}
    for case in CASES:
        tables["cases"][case] = {p: {label: _row(results[p][case][label]) for label in labels} for p in plants}
        tables["cases"][case]["paper"] = dict(paper.get(case, {}))
    variants = sorted({r.label.partition("-")[2] for r in runs}, key=lambda v: ("", "calibrated", "tuned").index(v))
    settings = {f"{figures.PLANT_TITLE.get(p, p)}, {v or 'paper'} gains": (results[p], f"-{v}" if v else "") for p in plants for v in variants}
    tables["claims"] = claims_by_setting(settings, paper["claims"])
    tables["closest"] = closest_entries(tables, subject)
    tables["gains"] = {r.label: r.provenance for r in runs}
    tables["engines"] = {p: {label: results[p][CASES[0]][label]["engine"] for label in labels} for p in plants}
    tables["calibration"] = _calibration_summary(calibrated, results, paper) if calibrated is not None else None
    if tuned is not None and (Path(tuned) / "fronts.json").is_file():
        tables["fronts"] = front_distances(json.loads((Path(tuned) / "fronts.json").read_text()), paper)
        if (Path(tuned) / "fronts.png").is_file():
            (out / "figures").mkdir(parents=True, exist_ok=True)
            shutil.copyfile(Path(tuned) / "fronts.png", out / "figures" / "fronts.png")
            all_figs.append(("Pareto fronts of every controller (quadload design --pareto) on the multibody plant", out / "figures" / "fronts.png"))
    tables["figures"] = [{"caption": c, "path": str(Path(p).relative_to(out))} for c, p in all_figs]
    tables["deviations"] = DEVIATIONS
    tables["wall_time_s"] = time.perf_counter() - t_start
    write_json(out / "tables.json", tables)
    write_text(out / "tables.md", render_markdown(tables))
    write_text(out / "index.html", render_html(tables, all_figs, anims, out))
    return tables


def _simulate(scenario, controller: str, plant: str, engine: str):
    """One run: on the multibody plant the compiled closed loop for a CasADi law (unless
    ``engine`` is 'reference'), else the plant's reference loop (the NMPC calls its solver every
    step: it cannot be compiled; the paper's setting has no compiled loop)."""
    if engine == "compiled" and plant_setting(plant).compiled:
        ctl = make_controller(controller, scenario)
        if compilable(ctl) is None:
            return rollout(scenario, ctl).trajectory
    return run_scenario(scenario, controller, plant=plant)


def _simulate_to(case: str, overrides: list, gains: list, plant: str, law: str, engine: str, path: Path) -> float:
    """One run simulated and saved to ``path`` (in a worker process); its wall time [s]."""
    scenario = scenario_for(load_scenario(case, overrides, gains=gains), plant)
    t0 = time.perf_counter()
    traj = _simulate(scenario, law, plant, engine)
    wall = time.perf_counter() - t0
    save_trajectory(traj, path)
    return wall


def _simulate_in_parallel(runs, plants, overrides, engine: str, out: Path, jobs: int, bar) -> dict:
    """Every (case, plant, run) simulated in ``jobs`` spawned processes, each trajectory saved
    where the report reads it; {(case, plant, label): wall time}. Longest first (the NMPC)."""
    tasks = [(case, plant, run) for case in CASES for plant in plants for run in runs]
    tasks.sort(key=lambda t: (spec_of(t[2].law).law is not None, t[1] == "multibody"))  # solver-per-step laws, the paper's setting first
    walls = {}
    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(_simulate_to, case, list(overrides), run.gains_on(plant, out), plant, run.law, engine,
                               out / plant / case / run.label / "trajectory.npz"): (case, plant, run.label)
                   for case, plant, run in tasks}
        for f in as_completed(futures):
            walls[futures[f]] = f.result()
            bar.set_postfix_str(" ".join(futures[f]), refresh=False)
            bar.update(1)
    return walls


def _row(m: dict) -> dict:
    return {k: m[k] for k in ROW_KEYS if k in m}


def _calibration_summary(calibrated: Path, results: dict, paper: dict) -> dict:
    """The calibration's provenance and, from this run's own calibrated runs in the calibration's
    setting, each fitted and predicted entry against the paper."""
    meta = _meta(calibrated)
    plant = meta.get("plant")
    out = {"overlay": _shown(calibrated), "meta": meta, "cases": {}}
    if plant not in results:
        return out
    for role, case in (("fitted", meta.get("fit_case")), ("predicted", meta.get("predict_case"))):
        rows = results[plant].get(case, {})
        out["cases"][case] = {"role": role, "plant": plant,
                              "controllers": {c: rows[f"{c}-calibrated"]["table"] for c in paper.get(case, {}) if f"{c}-calibrated" in rows}}
    return out
