"""Your own vehicle: ``--robot DIR`` on every command, and the second vehicle (issue 15, part 4)."""

import json
import shutil
from pathlib import Path

import pytest

from toolkit.cli import main
from toolkit.cli.parser import build_parser
from toolkit.errors import QuadloadError
from toolkit.laws import make_controller
from toolkit.model.params import load_plant_params
from toolkit.plant.system import build_system
from toolkit.simulation.scenario import load_scenario, robot_override

IRIS = Path(__file__).resolve().parents[1] / "examples" / "robots" / "iris"
COMMANDS = {  # every command that builds a plant, with its other required arguments
    "simulate": ["--case", "case1", "--controller", "lqr", "--out", "OUT"],
    "reproduce": ["--out", "OUT"],
    "verify": ["--case", "case2", "--controller", "lqr", "--out", "OUT"],
    "view": ["--case", "case1", "--controller", "lqr"],
    "design": ["--controller", "lqr", "--out", "OUT"],
    "demo": ["--out", "OUT"],
    "mission": ["--out", "OUT"],
    "robustness": ["--controllers", "lqr", "--grid", "wind.speed=0:2:2", "--out", "OUT"],
}


def test_the_second_vehicle_is_another_airframe():
    bundled, iris = load_plant_params(), load_plant_params(robot=IRIS)
    for field in ("quad_mass", "arm_length", "thrust_max", "cable_rest_length", "payload_mass"):
        assert getattr(iris, field) != getattr(bundled, field), field
    system = build_system(iris, 1e-3)
    assert system.model.urdf_path == IRIS / "iris_payload.urdf"
    assert system.model.pin_model.inertias[system.model.quad_joint].mass == 1.5
    ctl = make_controller("lqr", load_scenario("case1", [robot_override(IRIS)]))
    assert ctl.p.size  # the LQR designed on the Iris's design model


@pytest.mark.parametrize("command", list(COMMANDS))
def test_every_command_takes_robot(command, tmp_path):
    argv = [command] + [a.replace("OUT", str(tmp_path / "o")) for a in COMMANDS[command]] + ["--robot", str(IRIS)]
    args = build_parser().parse_args(argv)
    assert args.robot == str(IRIS)


def test_simulate_on_the_second_vehicle(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["simulate", "--case", "transport", "--controller", "lqr", "--robot", str(IRIS), "--set", "duration_s=3",
                 "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["scenario_as_run"]["robot"] == str(IRIS)
    run = json.loads((out / "run.json").read_text())
    assert any(str(IRIS) in o for o in run["arguments"]["overrides"])


def test_verify_on_the_second_vehicle(tmp_path):
    """The campaign's workers rebuild the vehicle from the spec's overrides: a multibody campaign
    on the Iris, serial, 2 samples."""
    out = tmp_path / "v"
    assert main(["verify", "--case", "case2", "--controller", "lqr", "--plant", "multibody", "--samples", "2", "--scheduler", "serial",
                 "--falsify-budget", "0", "--robot", str(IRIS), "--set", "verify.duration_s=2", "--out", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert any(str(IRIS) in o for o in rep["overrides"])


def _broken(tmp_path, drop: str) -> Path:
    d = tmp_path / f"no_{drop.replace('*', 'x')}"
    shutil.copytree(IRIS, d)
    for f in d.glob(drop):
        f.unlink()
    return d


@pytest.mark.parametrize("case,message", [
    ("missing_dir", "no such directory"),
    ("no_urdf", "no URDF (*.urdf) in"),
    ("no_params", "no params.toml in"),
    ("two_urdfs", "2 URDF files in"),
])
def test_a_bad_robot_directory_is_one_line(tmp_path, capsys, case, message):
    if case == "missing_dir":
        d = tmp_path / "nowhere"
    elif case == "no_urdf":
        d = _broken(tmp_path, "*.urdf")
    elif case == "no_params":
        d = _broken(tmp_path, "params.toml")
    else:
        d = _broken(tmp_path, "nothing")
        shutil.copy(d / "iris_payload.urdf", d / "second.urdf")
    with pytest.raises(QuadloadError, match="--robot"):
        load_plant_params(robot=d)
    out = tmp_path / "out"
    assert main(["simulate", "--case", "case1", "--controller", "lqr", "--robot", str(d), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()


def test_a_urdf_that_disagrees_with_its_params_is_one_line(tmp_path, capsys):
    d = _broken(tmp_path, "nothing")
    (d / "params.toml").write_text((d / "params.toml").read_text().replace('value = 1.5, unit = "kg"', 'value = 1.6, unit = "kg"'))
    out = tmp_path / "out"
    assert main(["simulate", "--case", "case1", "--controller", "lqr", "--robot", str(d), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "quad.mass = 1.5 but params.toml says 1.6" in err[0], err


def test_the_shipped_iris_gains_are_iris_s_and_settle_case_1(tmp_path):
    """examples/robots/iris/gains/proposed.toml: made by `quadload design --robot examples/robots/iris`
    (its recorded command); on iris Case 1 with it settles inside every limit (docs/findings-mission.md:
    14.04 s), which the bundled vehicle's gains never do in 30 s."""
    import tomllib

    gains = IRIS / "gains" / "proposed.toml"
    meta = tomllib.loads(gains.read_text())["meta"]
    assert meta["controller"] == "proposed" and "--robot examples/robots/iris" in meta["command"]
    assert meta["objective_tuned"] < meta["objective_start"]
    out = tmp_path / "out"
    code = main(["simulate", "--robot", str(IRIS), "--case", "case1", "--controller", "proposed", "--gains", str(gains),
                 "--out", str(out)])
    metrics = json.loads((out / "metrics.json").read_text())
    assert code == 0 and metrics["status"] == "finished" and metrics["settled"]
    assert abs(metrics["settling_time_s"]["all"] - 14.04) < 0.01
