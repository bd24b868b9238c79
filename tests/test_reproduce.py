"""quadload reproduce in both settings: every number of its tables recomputed from the saved
trajectories, the claims and the closest entries from those numbers, and figures that stay
legible with many runs (one hue per law, one line style per variant, the paper's law on top,
the paper's published values marked, captions naming the paper's figures)."""

import json
import tomllib

import pytest
from matplotlib.colors import to_hex

from toolkit.cli import main
from toolkit.laws import controller_names, spec_of
from toolkit.reproduction import figures
from toolkit.reproduction.claims import claims_by_setting, load_paper
from toolkit.reproduction.report import CALIBRATED, calibrated_bands, run_metrics
from toolkit.reproduction.tables import closest_entries, front_distances, render_markdown
from toolkit.simulation.paper_metrics import ENTRIES, Bands, entry, entry_label
from toolkit.simulation.run import scenario_for
from toolkit.simulation.scenario import load_scenario
from toolkit.simulation.trajectory import load_trajectory

CONTROLLERS = ["proposed", "lqr", "energy"]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    assert main(["reproduce", "--out", str(out), "--controllers", ",".join(CONTROLLERS), "--set", "duration_s=8"]) == 0
    return out, json.loads((out / "tables.json").read_text())


def test_every_number_is_recomputed_from_the_saved_trajectories(report):
    """Each run's row of tables.json, its metrics.json and the Markdown cells equal what the
    metrics give when recomputed from trajectory.npz alone (with the run's recorded bands)."""
    out, tables = report
    assert tables["plants"] == ["design", "multibody"]
    assert tables["runs"] == CONTROLLERS + [f"{c}-calibrated" for c in CONTROLLERS]
    md = (out / "tables.md").read_text()
    for plant in tables["plants"]:
        for case, rows in tables["cases"].items():
            for label, row in rows[plant].items():
                traj = load_trajectory(out / plant / case / label / "trajectory.npz")
                assert traj.meta["plant"] == plant
                sc = scenario_for(load_scenario(case, ["duration_s=8"]), plant)
                again = json.loads(json.dumps(run_metrics(traj, sc, Bands(**row["bands"]))))
                for key, value in row.items():
                    assert again[key] == value, (plant, case, label, key)
                assert json.loads((out / plant / case / label / "metrics.json").read_text())["table"] == row["table"]
    # a cell of the Markdown: paper · design · multibody of proposed's Case 1 settling time
    c1 = tables["cases"]["case1"]
    cell = " · ".join(["9.60"] + [f"{c1[p]['proposed']['table']['settling_time_s']:.2f}" if c1[p]["proposed"]["table"]["settling_time_s"]
                                 is not None else "never" for p in tables["plants"]])
    assert f"| proposed | {cell} |" in md


def test_calibrated_runs_use_the_overlay_and_its_bands(report):
    _, tables = report
    bands = calibrated_bands(CALIBRATED)
    overlay = tomllib.loads(CALIBRATED.read_text())
    for plant in tables["plants"]:
        row = tables["cases"]["case1"][plant]["proposed-calibrated"]
        assert row["bands"] == bands.as_dict() and tables["cases"]["case1"][plant]["proposed"]["bands"] == Bands().as_dict()
    assert tables["calibration"]["meta"]["command"] == overlay["meta"]["command"]
    # the attitude gains fitted to eq. (12)'s model apply in that setting only: the multibody plant keeps its own
    assert overlay["meta"]["setting_only"] == ["inner_loop"]
    out = report[0]
    as_run = {p: load_trajectory(out / p / "case1" / "proposed-calibrated" / "trajectory.npz").meta["scenario_as_run"] for p in tables["plants"]}
    assert as_run["design"]["inner_loop"]["k_p"] == overlay["inner_loop"]["k_p"]
    assert as_run["multibody"]["inner_loop"]["k_p"] == load_scenario("case1").raw["inner_loop"]["k_p"]
    assert as_run["multibody"]["controller"]["k_f"] == as_run["design"]["controller"]["k_f"] == overlay["controller"]["k_f"]
    fitted = tables["calibration"]["cases"][overlay["meta"]["fit_case"]]
    assert fitted["role"] == "fitted" and fitted["controllers"]["proposed"] == tables["cases"]["case1"]["design"]["proposed-calibrated"]["table"]
    assert "## The calibration: fitted entries and predicted ones" in render_markdown(tables)


def test_claims_and_closest_entries_follow_from_the_rows(report):
    _, tables = report
    results = {p: {case: tables["cases"][case][p] for case in tables["cases"]} for p in tables["plants"]}
    settings = {f"{figures.PLANT_TITLE[p]}, {v or 'paper'} gains": (results[p], f"-{v}" if v else "")
                for p in tables["plants"] for v in ("", "calibrated")}
    assert claims_by_setting(settings, load_paper()["claims"]) == tables["claims"]
    assert len({s for c in tables["claims"] for s in c["settings"]}) == 4
    assert closest_entries(tables, "proposed") == tables["closest"]
    entries = {entry_label(k, p): (k, p) for k, p in ENTRIES}
    for e in tables["closest"]:
        key, part = entries[e["entry"]]
        values = [entry(tables["cases"][e["case"]][p][r]["table"], key, part) for p in tables["plants"] for r in ("proposed", "proposed-calibrated")]
        values = [v for v in values if v is not None]
        if not values:
            assert e["closest"] is None
            continue
        assert e["closest"]["run"].startswith("proposed")
        assert abs(e["closest"]["error"]) == min(abs(v - e["paper"]) for v in values)


def test_front_distance_to_the_papers_point():
    fronts = {"proposed": {"front_swing": [{"settling_time_s": 9.6, "peak_swing_deg": 19.34, "label": "a"},
                                           {"settling_time_s": 19.2, "peak_swing_deg": 9.67, "label": "b"},
                                           {"settling_time_s": None, "peak_swing_deg": 1.0}]}}
    d = front_distances(fronts, load_paper())["proposed"]
    assert d["paper"] == {"settling_time_s": 9.6, "peak_swing_deg": 9.67}
    assert d["distance"] == pytest.approx(1.0) and d["nearest"]["label"] in ("a", "b")


def test_every_law_has_its_own_colour():
    colours = [spec_of(n).colour.lower() for n in controller_names()]
    assert len(set(colours)) == len(colours)


def test_figures_are_legible_with_many_runs(report):
    """Fig. 10 with ten runs in two settings: every line in its law's colour and its variant's
    style, the paper's law drawn over the others, the paper's published values marked, one
    column per setting; the captions name each of the paper's Figs. 3-16."""
    out, tables = report
    trajs = {p: {label: load_trajectory(out / p / "case2" / label / "trajectory.npz") for label in tables["runs"]} for p in tables["plants"]}
    spec = next(f for f in figures.figure_set("case2") if f.number == 10)
    fig = figures.draw(spec, trajs, [0, 0, 0], load_paper()["case2"])
    axes = fig.axes
    assert len(axes) == 2 * len(tables["plants"])
    for ax in axes:
        lines = {ln.get_label(): ln for ln in ax.get_lines() if not ln.get_label().startswith("_")}
        assert set(lines) == set(tables["runs"])
        for label, ln in lines.items():
            law, _, variant = label.partition("-")
            assert to_hex(ln.get_color()) == spec_of(law).colour.lower()
            assert ln.get_linestyle() == {"": "-", "calibrated": "-."}[variant]
        assert max(lines.values(), key=lambda ln: ln.get_zorder()).get_label().partition("-")[0] == "proposed"
        assert len(ax.collections) >= 3  # the paper's peaks for proposed, energy and LQR
    captions = [f["caption"] for f in tables["figures"]]
    for n in range(3, 17):
        assert any(c.startswith(f"Fig. {n} (") and f"The paper's Fig. {n} showed" in c for c in captions)
    assert all(" Ours" in c or " The paper" in c for c in captions)
    for f in tables["figures"]:
        assert (out / f["path"]).is_file()


def test_reproduce_bad_plant_is_one_line(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path), "--plant", "rigid"]) == 2
    assert main(["reproduce", "--out", str(tmp_path), "--calibrated", str(tmp_path / "none.toml")]) == 2
    err = capsys.readouterr().err
    assert "unknown plant 'rigid'" in err and "none.toml: no such file" in err and "Traceback" not in err


def test_runs_in_worker_processes_give_the_serial_report(report, tmp_path):
    """reproduce(jobs=2) (what the demo uses: every run simulated in spawned processes, the report
    made from their saved trajectories) equals the serial report row for row, timings aside."""
    from toolkit.reproduction.report import reproduce

    out, serial = report
    parallel = reproduce(tmp_path, CONTROLLERS, ["duration_s=8"], log=lambda s: None, jobs=2, progress=False)
    assert parallel["runs"] == serial["runs"] and parallel["plants"] == serial["plants"]
    untimed = lambda row: {k: v for k, v in row.items() if k != "controller_time_ms"}  # noqa: E731
    for case, rows in serial["cases"].items():
        for plant in serial["plants"]:
            for label, row in rows[plant].items():
                assert untimed(parallel["cases"][case][plant][label]) == untimed(row), (case, plant, label)
    assert parallel["claims"] == serial["claims"]


def test_calibrated_runs_only_for_the_controllers_asked(tmp_path):
    """plan_runs gives every controller its calibrated run by default and only the named ones
    when asked (the demo asks for the laws the paper reports); paper and tuned runs are kept."""
    from toolkit.reproduction.report import plan_runs

    names = ["proposed", "pid", "nmpc"]
    (tmp_path / "pid.toml").write_text("[pid]\n")
    every = [r.label for r in plan_runs(names, (), tmp_path, CALIBRATED)]
    assert every == names + [f"{c}-calibrated" for c in names] + ["pid-tuned"]
    some = [r.label for r in plan_runs(names, (), tmp_path, CALIBRATED, calibrated_controllers=["proposed"])]
    assert some == names + ["proposed-calibrated", "pid-tuned"]
    assert [r.label for r in plan_runs(names, (), None, None, calibrated_controllers=["proposed"])] == names
