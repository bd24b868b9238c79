"""The argument parser of ``quadload``: every subcommand, its options and their defaults."""

from __future__ import annotations

import argparse
import sys

from toolkit import __version__
from toolkit.cli.bench import BENCHMARKS


class Parser(argparse.ArgumentParser):
    """argparse with a one-line error (``quadload CMD: error: ...``, exit 2) instead of the usage
    block, and every default shown in ``--help``."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", argparse.ArgumentDefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        print(f"{self.prog}: error: {message} (see '{self.prog} --help')", file=sys.stderr)
        raise SystemExit(2)


CASE_HELP = "scenario name in examples/scenarios (case1, case2, case3, ...) or a .toml path"


def _add_scenario_args(p: argparse.ArgumentParser, case_default: str | None = None, required: bool | None = None,
                       case_help: str = CASE_HELP, scope: str = "a scenario value") -> None:
    """``--case`` (required when it has no default, unless ``required`` says otherwise), ``--set``,
    ``--gains`` and ``--robot``: the arguments every command that builds a scenario shares."""
    p.add_argument("--case", default=case_default, required=case_default is None if required is None else required, help=case_help)
    _add_override_args(p, scope)
    add_robot_arg(p)


def _add_override_args(p: argparse.ArgumentParser, scope: str = "a scenario value") -> None:
    """``--set KEY=VALUE`` and ``--gains FILE`` (both repeatable; the overlays first, then --set)."""
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help=f"override {scope}, e.g. --set controller.k_h=3,3,3 (repeatable)")
    p.add_argument("--gains", action="append", default=[], metavar="FILE",
                   help="a gains overlay (TOML, e.g. from 'quadload design'), applied before --set (repeatable)")


def add_robot_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default=None, metavar="DIR",
                   help="the vehicle: a directory with one URDF and its params.toml (default: the bundled robot/; "
                        "e.g. examples/robots/iris)")


def _add_plant_arg(p: argparse.ArgumentParser, default: str = "multibody") -> None:
    # no choices=: the names are toolkit.simulation.run.PLANTS, checked by the command (help stays light)
    p.add_argument("--plant", default=default,
                   help="multibody: the pin.aba plant (elastic cable, rotor lag and limits); design: the paper's own setting, "
                        "rigid-cable design model with the attitude model of eq. (12) and the law of eq. (30); "
                        f"design-ideal: the design model with ideal attitude tracking (default: {default})")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="quadload", description="Design, compare and verify controllers for a quadrotor carrying a payload on an elastic cable.")
    parser.add_argument("--version", action="version", version=f"quadload {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="simulate one scenario with one controller on the multibody plant (or the paper's setting)",
                       description="Simulate one scenario with one controller on the multibody plant (--plant: or the paper's setting); writes trajectory.npz, "
                       "metrics.json and run.json into --out.",
                       epilog="exit codes: 0 finished (settled or not, as printed); 3 constraint violated; 4 diverged or "
                       "non-finite; 5 solver failed; 2 bad input; 130 interrupted")
    _add_scenario_args(p)
    _add_plant_arg(p)
    p.add_argument("--controller", required=True, help="controller name (see 'quadload controllers')")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--html", action="store_true", help="also write a self-contained animation.html")
    p.add_argument("--plot", action="store_true", help="also write figures/*.png: position vs set point, swing, rotor thrusts "
                   "and limits, cable tension, barrier margins")
    p.add_argument("--engine", choices=["reference", "compiled", "vm"], default="reference",
                   help="reference: the pin.aba loop; compiled: the closed loop as one compiled CasADi Function "
                        "(cached in $QUADLOAD_CACHE or .cache/quadload); vm: the same on CasADi's virtual machine")
    p.set_defaults(run="toolkit.cli.simulate:run")

    p = sub.add_parser("reproduce", help="the paper's Cases 1-3 with every controller in the paper's setting and on the multibody plant: tables, figures, index.html")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--controllers", default=None, help="comma-separated subset (default: all closed-loop controllers)")
    _add_override_args(p, "a value in every case")
    p.add_argument("--tuned", default=None, metavar="DIR", help="a 'quadload design' output directory: adds a tuned run per controller found there, and its fronts")
    p.add_argument("--engine", default="compiled", choices=["compiled", "reference"],
                   help="compiled: CasADi laws on the compiled loop (the pin.aba loop's trajectories to 1e-8), the NMPC on pin.aba; reference: all on pin.aba")
    add_robot_arg(p)
    p.add_argument("--plant", action="append", default=[], metavar="NAME",
                   help="a setting to run every case in (repeatable; default: design and multibody, the paper's own setting "
                        "and the realistic plant; also design-ideal)")
    p.add_argument("--calibrated", default=None, metavar="FILE",
                   help="calibrated gains overlay from 'quadload calibrate' (default: examples/gains/paper-calibrated.toml)")
    p.add_argument("--no-calibrated", action="store_true", help="no calibrated runs")
    p.set_defaults(run="toolkit.cli.reproduce:run")

    p = sub.add_parser("mission", help="fly a mission scenario (a reference through a corridor) with every controller: metrics, figures, index.html",
                       description="Fly one mission scenario (a [reference] through [[corridor]] boxes, e.g. --case transport) with "
                       "every controller on the multibody plant; writes <controller>/trajectory.npz, metrics.json, mission.json, "
                       "and mission.md, mission.json, figures/, index.html, run.json into --out.")
    _add_scenario_args(p, case_default="transport")
    p.add_argument("--controllers", default=None, help="comma-separated subset (default: all closed-loop controllers)")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(run="toolkit.cli.mission:run")

    p = sub.add_parser("verify", help="sampling campaign: constraint margins and V_dot, falsification, certificate, report",
                       description="A sampling campaign on one controller (--controller) or several on the same samples "
                       "(--controllers A,B,...: each gets its own report and there is one comparison), or the replay of "
                       "one counterexample file (--replay FILE, nothing else needed) or of one sample (--replay-index N).")
    _add_scenario_args(p, required=False, case_help=CASE_HELP + " (not with --replay)")
    p.add_argument("--controller", default=None, help="the controller to verify (see 'quadload controllers'; '<law>+cbf' too)")
    p.add_argument("--controllers", default=None, metavar="A,B,...", help="several controllers on the same samples, side by side")
    p.add_argument("--plant", default="design", choices=["design", "multibody"], help="the proof's setting or the real plant")
    p.add_argument("--samples", default="256", help="number of Sobol samples, 1..10^7")
    p.add_argument("--seed", default="0", help="seed of the scrambled Sobol sequence (an integer >= 0)")
    p.add_argument("--out", default=None, help="output directory (report.json, report.html, samples/, counterexamples/, run.json)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted campaign in --out (same arguments)")
    p.add_argument("--scheduler", default="local", help="'serial', 'local' (a Dask LocalCluster of 2 workers) or tcp://HOST:PORT")
    p.add_argument("--timeout", default="120", help="per-sample wall-time limit [s] (> 0); a sample past it is reported as timed out")
    p.add_argument("--engine", default="compiled", choices=["compiled", "reference"],
                   help="multibody plant: the compiled loop (V_dot at each control step) or the pin.aba loop (every plant "
                        "step); design plant: the compiled adaptive DOP853 or CVODES")
    p.add_argument("--falsify-budget", default=None, help="rollouts per falsification search (an integer >= 0; 0: none; default 60 design, 8 multibody)")
    p.add_argument("--replay", default=None, metavar="FILE", help="re-run a counterexample file (it carries its campaign)")
    p.add_argument("--replay-index", default=None, metavar="N", help="re-run sample N of the campaign given by the other arguments")
    p.set_defaults(run="toolkit.cli.verify:run")

    p = sub.add_parser("robustness", help="robustness maps: a small campaign per grid cell per controller, heatmaps side by side + JSON",
                       description="A small verification campaign in every cell of a grid over scenario keys (e.g. "
                       "--grid plant.payload.mass=0.02:0.3:12 --grid wind.speed=0:8:9), for each controller, on Dask: "
                       "heatmaps side by side (violation rate with its Clopper-Pearson interval, worst margin, peak swing, "
                       "mission completion) and robustness.json. A cell is the campaign 'quadload verify' runs with the "
                       "cell's values as --set.")
    _add_scenario_args(p, case_default="transport")
    p.add_argument("--controllers", required=True, metavar="A,B,...", help="the controllers, side by side")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=LOW:HIGH:N",
                   help="a grid axis: any scenario key, N >= 2 evenly spaced values (one or two axes)")
    p.add_argument("--samples-per-cell", dest="samples_per_cell", default="8", help="Sobol samples per cell (the campaign's --samples)")
    p.add_argument("--seed", default="0", help="the campaigns' seed (every cell: the same samples of the sampling box)")
    p.add_argument("--plant", default="multibody", choices=["design", "multibody"], help="the real plant or the proof's setting")
    p.add_argument("--engine", default="compiled", choices=["compiled", "reference"], help="multibody plant: compiled loop or pin.aba loop")
    p.add_argument("--scheduler", default="local", help="'serial', 'local' (a Dask LocalCluster of 2 workers) or tcp://HOST:PORT")
    p.add_argument("--timeout", default="600", help="per-sample wall-time limit [s]")
    p.add_argument("--out", required=True, help="output directory (robustness.json, figures/, run.json)")
    p.set_defaults(run="toolkit.cli.robustness:run")

    p = sub.add_parser("view", help="play a run (or several) in the live meshcat viewer on 127.0.0.1",
                       description="Simulate a scenario (--case with --controller, or --compare for several "
                       "controllers, each quad in its own colour) or load --trajectory files, serve the meshcat "
                       "viewer on 127.0.0.1, print its URL and play in real time. Nothing opens a browser.")
    _add_scenario_args(p, required=False, case_help=CASE_HELP + " (simulates; --set and --gains apply to it)")
    p.add_argument("--controller", default=None, help="controller to simulate (with --case)")
    p.add_argument("--compare", default=None, metavar="A,B,...", help="several controllers side by side (with --case)")
    p.add_argument("--trajectory", action="append", default=[], metavar="FILE",
                   help="trajectory.npz written by 'quadload simulate' (repeat to compare several)")
    p.add_argument("--k-c", dest="k_c", default=None, metavar="X,Y,Z",
                   help="barrier box [m] for trajectory files that do not record it")
    p.add_argument("--port", type=int, default=7000,
                   help="first web port to try on 127.0.0.1 (the next free one of 20 is taken; 0: any free port)")
    p.add_argument("--loop", action="store_true", help="replay until Ctrl-C")
    p.add_argument("--once", action="store_true", help="exit after one pass (scripts, tests)")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed, 1 = real time")
    p.add_argument("--fps", type=float, default=30.0, help="frames per second sent to the browser")
    p.add_argument("--wait-s", dest="wait_s", type=float, default=30.0,
                   help="before playing, wait up to this long for a browser to connect (0: play at once)")
    p.set_defaults(run="toolkit.cli.view:run")

    p = sub.add_parser("design", help="tune a controller's gains on the [design] objective (or sweep Pareto fronts)")
    _add_scenario_args(p, case_default="case1")
    _add_plant_arg(p)
    p.add_argument("--controller", default=None, help="the controller to tune: proposed, energy, pid or lqr")
    p.add_argument("--out", required=True, help="output directory (<controller>.toml overlay, design_<controller>.json)")
    p.add_argument("--method", default=None, choices=["sqp", "de"], help="default: sqp for every law the compiled loop runs, else de")
    p.add_argument("--budget", type=int, default=None, help="SQP iterations (differential evolution gets a third as generations)")
    p.add_argument("--pareto", action="store_true", help="sweep the swing weight and write fronts.png / fronts.json")
    p.add_argument("--controllers", default=None, help="with --pareto: comma-separated controllers (default: all four)")
    p.add_argument("--weights", default="0.1,0.2,0.5,1,2,5,10,20", help="with --pareto: swing weights to sweep (w_position = 1)")
    p.add_argument("--jobs", type=int, default=1, help="with --pareto: controllers swept in parallel processes")
    p.add_argument("--verify-samples", default=None, metavar="N",
                   help="counterexample-guided: after each tuning a multibody campaign of N fresh samples; its worst "
                        "violations join the design set, until a campaign finds none (or --rounds)")
    p.add_argument("--rounds", default="5", help="with --verify-samples: at most this many tune-and-verify rounds")
    p.add_argument("--scheduler", default="local", help="with --verify-samples: 'serial', 'local' or tcp://HOST:PORT")
    p.set_defaults(run="toolkit.cli.design:run")

    p = sub.add_parser("calibrate", help="fit what the paper leaves out (k_f, attitude gains, settling bands) to its Case 1 "
                       "numbers in its own setting; predict Case 2 with no refit; write the calibrated gains overlay")
    p.add_argument("--out", required=True, help="output directory (paper-calibrated.toml, calibration.json)")
    p.add_argument("--spec", default=None, metavar="FILE", help="calibration spec (default: examples/paper/calibration.toml)")
    p.add_argument("--seed", default=None, help="differential evolution's seed (default: the spec's)")
    p.add_argument("--generations", default=None, help="differential-evolution generations (default: the spec's)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario value in every case the calibration runs (repeatable)")
    p.set_defaults(run="toolkit.cli.calibrate:run")

    p = sub.add_parser("demo", help="the main job (what 'make demo' runs)")
    p.add_argument("--out", default="out/demo")
    p.add_argument("--controllers", default=None, help="comma-separated subset (default: all)")
    p.add_argument("--design-budget", type=int, default=12, help="SQP iterations per tuning with --full, and of the fast demo's live tuning")
    p.add_argument("--full", action="store_true", help="re-tune every controller and its Pareto front (minutes) instead of using the shipped examples/gains/tuned")
    add_robot_arg(p)
    p.set_defaults(run="toolkit.cli.demo:run")

    p = sub.add_parser("controllers", help="list the controllers")
    p.set_defaults(run="toolkit.cli.info:controllers")

    p = sub.add_parser("cases", help="list the scenarios")
    p.set_defaults(run="toolkit.cli.info:cases")

    p = sub.add_parser("bench", help="benchmarks (plant, verify, nmpc, compiled, campaign, campaign-phases)")
    p.add_argument("what", nargs="?", default="plant", choices=list(BENCHMARKS))
    p.add_argument("--json", dest="json_path", default=None, help="write the figures to this JSON file (merged into it if it exists)")
    p.add_argument("--seconds", type=float, default=30.0, help="simulated time per measurement [s] (nmpc: the Case 1 run)")
    g = p.add_argument_group("compiled")
    g.add_argument("--repeats", type=int, default=5, help="repeats per timing (median reported; campaign too)")
    g.add_argument("--rollouts", type=int, default=200, help="rollouts for the throughput figure")
    g.add_argument("--rollout-seconds", type=float, default=20.0, help="simulated time per throughput rollout [s]")
    g.add_argument("--workers", type=int, default=2, help="threads for the batched rollouts")
    g.add_argument("--campaign", type=int, default=10_000, help="rollouts of the memory campaign (0: skip; 10,000 takes minutes)")
    g.add_argument("--no-equivalence", action="store_true", help="skip the 12 full-length compiled-vs-reference comparisons")
    g.add_argument("--no-compile", action="store_true", help="measure CasADi's virtual machine instead of the compiled C")
    g = p.add_argument_group("campaign")
    g.add_argument("--samples", type=int, default=512, help="multibody samples per timed campaign (LocalCluster of 2 workers)")
    g.add_argument("--design-samples", type=int, default=128, help="design-plant samples per timed campaign")
    g.add_argument("--full-samples", dest="full_samples", type=int, default=256,
                   help="campaign: samples of the full-horizon rate (--controller)")
    g.add_argument("--controller", default="pid+cbf",
                   help="campaign: the controller of the full-horizon rate (its samples run the whole 20 s); campaign-phases: the controller profiled")
    p.set_defaults(run="toolkit.cli.bench:run")
    return parser


