"""The ``quadload`` command line. Bad input prints one line, ``quadload: error: ...``, exit 2."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from toolkit.errors import QuadloadError


def _add_scenario_args(p: argparse.ArgumentParser, case_default: str | None = None) -> None:
    p.add_argument("--case", default=case_default, required=case_default is None,
                   help="scenario name in examples/scenarios (case1, case2, case3, ...) or a .toml path")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario value, e.g. --set controller.k_h=3,3,3 (repeatable)")


def write_json(path: Path, data) -> None:
    """Write JSON whole or not at all."""
    from toolkit.simulate import atomic_write

    text = json.dumps(data, indent=2, default=_json_default)
    atomic_write(path, lambda tmp: tmp.write_text(text + "\n"))


def _json_default(value):
    import numpy as np

    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def simulate_to(out: Path, case: str, controller: str, overrides: list[str], html: bool = False,
                engine: str = "reference") -> dict:
    """Run one scenario and write ``trajectory.npz`` and ``metrics.json`` (and ``animation.html``).

    ``engine``: 'reference' (the pin.aba loop), 'compiled' or 'vm' (toolkit.compiled, C or
    CasADi's virtual machine; a controller that cannot be compiled runs on the reference)."""
    from toolkit import metrics
    from toolkit.run import run_scenario, system_for
    from toolkit.scenario import load_scenario
    from toolkit.simulate import save_trajectory

    scenario = load_scenario(case, overrides)
    system = system_for(scenario)
    t0 = time.perf_counter()
    if engine == "reference":
        traj = run_scenario(scenario, controller, system)
    else:
        from toolkit.compiled import rollout

        traj = rollout(scenario, controller, compile=engine == "compiled").trajectory
    wall = time.perf_counter() - t0
    p = scenario.plant
    m = metrics.compute(traj, scenario.task.k_c, p.total_mass * p.gravity)
    m["scenario"] = scenario.name
    m["controller"] = controller
    m["wall_time_s"] = wall
    m["engine"] = traj.meta.get("engine", "reference")
    m["scenario_as_run"] = scenario.raw
    out.mkdir(parents=True, exist_ok=True)
    save_trajectory(traj, out / "trajectory.npz")
    if html:
        from toolkit.viz.animation import write_animation

        write_animation(traj, out / "animation.html", k_c=scenario.task.k_c, title=f"{scenario.name} / {controller}")
        m["animation"] = "animation.html"
    write_json(out / "metrics.json", m)
    return m


def _summary_line(name: str, m: dict) -> str:
    st = m["settling_time_s"]["all"]
    return (f"{name:<14} {m['status']:<20} settle {('%.2f s' % st) if st is not None else 'never':>9}  "
            f"peak swing {max(m['peak_swing_deg'].values()):6.2f} deg  barrier margin {m['min_barrier_margin']:+.3f} m  "
            f"wall {m['wall_time_s']:.2f} s")


def cmd_simulate(args) -> int:
    m = simulate_to(Path(args.out), args.case, args.controller, args.overrides, html=args.html, engine=args.engine)
    print(_summary_line(args.controller, m))
    print(f"  {m['reason']}")
    print(f"wrote {Path(args.out) / 'trajectory.npz'} and {Path(args.out) / 'metrics.json'}")
    return 0


def cmd_demo(args) -> int:
    out = Path(args.out)
    print("quadload demo: the plant with the rotors off and at open-loop hover thrust (scenario 'swing')")
    for controller in ("uncontrolled", "hover"):
        m = simulate_to(out / controller, "swing", controller, [])
        print(_summary_line(controller, m))
        print(f"  final quad position {[round(v, 3) for v in m['final_position']]} m, "
              f"cable tension {m['cable_tension_N']['min']:.2f}..{m['cable_tension_N']['max']:.2f} N")
    print(f"wrote {out}/<case>/trajectory.npz and metrics.json")
    return 0


def cmd_bench(args) -> int:
    if args.what == "compiled":
        from toolkit.bench_compiled import main as bench_compiled_main

        return bench_compiled_main(args)
    from toolkit.bench import main as bench_main

    return bench_main(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="quadload", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="simulate one scenario with one controller on the multibody plant")
    _add_scenario_args(p)
    p.add_argument("--controller", required=True, help="controller name (see 'quadload controllers')")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--html", action="store_true", help="also write a self-contained animation.html")
    p.add_argument("--engine", choices=["reference", "compiled", "vm"], default="reference",
                   help="reference: the pin.aba loop; compiled: the closed loop as one compiled CasADi Function "
                        "(cached in $QUADLOAD_CACHE or .cache/quadload); vm: the same on CasADi's virtual machine")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("demo", help="the main job (what 'make demo' runs)")
    p.add_argument("--out", default="out/demo")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("controllers", help="list the controllers")
    p.set_defaults(func=lambda a: print("\n".join(__import__("toolkit.controllers", fromlist=["x"]).controller_names())) or 0)

    p = sub.add_parser("cases", help="list the scenarios")
    p.set_defaults(func=lambda a: print("\n".join(__import__("toolkit.scenario", fromlist=["x"]).available_cases())) or 0)

    p = sub.add_parser("bench", help="benchmarks (plant, compiled)")
    p.add_argument("what", nargs="?", default="plant", choices=["plant", "compiled"])
    p.add_argument("--json", dest="json_path", default=None, help="write the figures to this JSON file (merged into it if it exists)")
    p.add_argument("--seconds", type=float, default=30.0, help="simulated time per measurement [s]")
    g = p.add_argument_group("compiled")
    g.add_argument("--repeats", type=int, default=5, help="repeats per timing (median reported)")
    g.add_argument("--rollouts", type=int, default=200, help="rollouts for the throughput figure")
    g.add_argument("--rollout-seconds", type=float, default=20.0, help="simulated time per throughput rollout [s]")
    g.add_argument("--workers", type=int, default=2, help="threads for the batched rollouts")
    g.add_argument("--campaign", type=int, default=10_000, help="rollouts of the memory campaign (0: skip; 10,000 takes minutes)")
    g.add_argument("--no-equivalence", action="store_true", help="skip the 12 full-length compiled-vs-reference comparisons")
    g.add_argument("--no-compile", action="store_true", help="measure CasADi's virtual machine instead of the compiled C")
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except QuadloadError as exc:
        print(f"quadload: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("quadload: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
