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
    p.add_argument("--gains", action="append", default=[], metavar="FILE",
                   help="a gains overlay (TOML, e.g. from 'quadload design'), applied before --set (repeatable)")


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


def simulate_to(out: Path, case: str, controller: str, overrides: list[str], html: bool = False, gains=(),
                engine: str = "reference") -> dict:
    """Run one scenario and write ``trajectory.npz`` and ``metrics.json`` (and ``animation.html``).

    ``engine``: 'reference' (the pin.aba loop), 'compiled' or 'vm' (toolkit.compiled, C or
    CasADi's virtual machine; a controller that cannot be compiled runs on the reference)."""
    from toolkit import metrics
    from toolkit.run import run_scenario, system_for
    from toolkit.scenario import load_scenario
    from toolkit.simulate import save_trajectory

    scenario = load_scenario(case, overrides, gains=gains)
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
    m = simulate_to(Path(args.out), args.case, args.controller, args.overrides, html=args.html, gains=args.gains,
                    engine=args.engine)
    print(_summary_line(args.controller, m))
    print(f"  {m['reason']}")
    print(f"wrote {Path(args.out) / 'trajectory.npz'} and {Path(args.out) / 'metrics.json'}")
    if args.html:
        print(f"wrote {Path(args.out) / 'animation.html'} (self-contained: open it in a browser)")
    return 0


def cmd_demo(args) -> int:
    """The main job: a plant sanity check; every controller tuned on one objective (a small
    budget) with its Pareto front; the reproduction of the paper's Cases 1-3 with the paper's and
    the tuned gains; two small verification campaigns (design model and multibody plant)."""
    from toolkit.report import reproduce
    from verification.campaign import CampaignSpec
    from verification.verify import run_verification

    out = Path(args.out)
    names = args.controllers.split(",") if args.controllers else _closed_loop_names()
    print("quadload demo (1/4): the plant alone, rotors off and at open-loop hover thrust (scenario 'swing')")
    for controller in ("uncontrolled", "hover"):
        m = simulate_to(out / "plant" / controller, "swing", controller, [])
        print("  " + _summary_line(controller, m))
    tunable = [n for n in names if n in ("proposed", "energy", "pid", "lqr")]
    print(f"quadload demo (2/4): {', '.join(tunable)} tuned on one objective (budget {args.design_budget}, 15 s rollouts), swing weights 0.2, 1, 5")
    # the demo's budget: a short horizon and one perturbed plant per case (quadload design runs the full table)
    design_sweep("case1", tunable, [0.2, 1.0, 5.0], out / "design",
                 [f"design.max_iter={args.design_budget}", f"design.generations={max(1, args.design_budget // 4)}",
                  "design.perturbations=1", "design.duration_s=15"],
                 log=lambda s: print("  " + s))
    print("quadload demo (3/4): the paper's Cases 1-3, every controller with the paper's and the tuned gains, multibody plant")
    tables = reproduce(out / "reproduce", names, [], log=lambda s: print(s), tuned=out / "design")
    held = sum(c["holds"] for c in tables["claims"])
    print(f"  the paper's claims: {held} of {len(tables['claims'])} hold in this run")
    print("quadload demo (4/4): verification of the paper's controller, Case 2, Table 1 gains")
    reports = []
    for plant, samples, budget in (("design", 64, 30), ("multibody", 64, 6)):
        spec = CampaignSpec(case="case2", controller="proposed", plant=plant, seed=0, samples=samples)
        rep = run_verification(spec, out / "verify" / plant, scheduler="local", falsify_budget=budget, log=lambda s: None)
        lyap, bar = rep["lyapunov"], rep["barrier"]
        print(f"  {plant:<9} {samples} samples: barrier violated in {bar['violations']}, min margin {bar['min_margin']:+.4f} m; "
              f"V_dot > tol in {lyap['positive_fraction']:.1%} of the time, max {lyap['max_vdot']:+.3g}; "
              f"{len(rep['counterexamples'])} counterexamples")
        reports.append(out / "verify" / plant / "report.html")
    print(f"reports: {out / 'reproduce' / 'index.html'}, " + ", ".join(str(r) for r in reports))
    return 0


def _closed_loop_names() -> list[str]:
    from toolkit.controllers import OPEN_LOOP, controller_names

    return [n for n in controller_names() if n not in OPEN_LOOP]


def cmd_reproduce(args) -> int:
    from toolkit.controllers import controller_names
    from toolkit.report import reproduce

    names = args.controllers.split(",") if args.controllers else _closed_loop_names()
    valid = controller_names()
    for n in names:
        if n not in valid:
            raise QuadloadError(f"unknown controller '{n}'; valid: {', '.join(valid)}")
    out = Path(args.out)
    print(f"quadload reproduce: cases 1-3 x {', '.join(names)} on the multibody plant -> {out}")
    tables = reproduce(out, names, args.overrides, gains=args.gains, tuned=Path(args.tuned) if args.tuned else None)
    held = sum(c["holds"] for c in tables["claims"])
    print(f"the paper's claims: {held} of {len(tables['claims'])} hold in this run (see {out / 'tables.md'})")
    print(f"wrote {out / 'index.html'}, tables.md, tables.json, figures/ ({tables['wall_time_s']:.1f} s)")
    return 0


def _int_arg(name: str, text: str) -> int:
    try:
        return int(text)
    except (TypeError, ValueError):
        raise QuadloadError(f"--{name} = {text!r} must be an integer") from None


def cmd_verify(args) -> int:
    from verification.campaign import CampaignSpec
    from verification.verify import replay, run_verification

    samples = _int_arg("samples", args.samples)
    seed = _int_arg("seed", args.seed)
    if samples <= 0:
        raise QuadloadError(f"--samples = {samples} is out of range: must be > 0")
    spec = CampaignSpec(case=args.case, controller=args.controller, plant=args.plant, seed=seed, samples=samples,
                        overrides=tuple(args.overrides), timeout_s=args.timeout, gains=tuple(str(Path(g).resolve()) for g in args.gains),
                        engine=args.engine)
    spec.validate()
    if args.replay or args.replay_index is not None:
        res = replay(spec, index=None if args.replay else _int_arg("replay-index", args.replay_index), scenario_file=args.replay)
        print(f"replay ({spec.plant} plant, {spec.controller}): {res['status']} - {res['reason']}")
        print(f"  max V_dot {res['max_vdot']:+.6g} at t = {res['max_vdot_t_s']:.3f} s; time samples with V_dot > tol: {res['positive_count']}")
        print(f"  min barrier margin {res['barrier_min_margin']:+.4f} m")
        return 0
    if not args.out:
        raise QuadloadError("--out is required for a campaign")
    rep = run_verification(spec, Path(args.out), scheduler=args.scheduler, falsify_budget=args.falsify_budget)
    lyap, bar = rep["lyapunov"], rep["barrier"]
    print(f"{spec.controller} on the {spec.plant} plant, {spec.case}, {samples} samples (seed {seed}): "
          f"{rep['rollouts_per_minute']:.0f} rollouts/min")
    print(f"  barrier: {bar['violations']} violating samples, min margin {bar['min_margin']:+.4f} m")
    print(f"  V_dot: max {lyap['max_vdot']:+.4g}, > tol ({lyap['tol']:g}) in {lyap['positive_fraction']:.2%} of the time "
          f"and in {lyap['samples_with_positive_vdot']} of {samples} samples; two computations agree to "
          f"{lyap['vdot_agreement']['max_relative_to_scale']:.2e} of max |V_dot|")
    cert = rep.get("certificate")
    if cert and "nonlinear_check" in cert:
        nc = cert["nonlinear_check"]
        per = ", ".join(f"level {lv['level']:g}: {lv['decays_as_certified_fraction']:.0%}" for lv in nc["per_level"] if lv["samples"])
        print(f"  certificate (linearisation, decay {cert['gamma']:.3g}/s): nonlinear {spec.plant} rollouts from inside that decay as "
              f"certified, by level of the ellipsoid: {per}")
    print(f"  counterexamples saved: {len(rep['counterexamples'])}")
    return 0


def cmd_view(args) -> int:
    """Simulate (or load) and play in the live meshcat viewer; see ``quadload view --help``."""
    from toolkit.viz.live import check_options, view

    check_options(args.port, args.loop, args.once, args.speed, args.fps, args.wait_s)
    if (args.case is None) == (not args.trajectory):
        raise QuadloadError("view needs either --case (with --controller or --compare) or --trajectory FILE, not both")
    if args.case is not None:
        runs, k_c, title = _view_simulate(args)
    else:
        runs, k_c, title = _view_load(args)
    return view(runs, k_c, title, port=args.port, loop=args.loop, once=args.once, speed=args.speed,
                fps=args.fps, wait_s=args.wait_s)


def _view_simulate(args):
    from toolkit.controllers import controller_names
    from toolkit.run import run_scenario, system_for
    from toolkit.scenario import load_scenario

    if (args.controller is None) == (args.compare is None):
        raise QuadloadError("view --case needs one of --controller NAME or --compare NAME,NAME,...")
    if args.k_c is not None:
        raise QuadloadError("--k-c is for --trajectory files; with --case the scenario's task.k_c is used (--set task.k_c=...)")
    names = [args.controller] if args.controller else [n.strip() for n in args.compare.split(",") if n.strip()]
    valid = controller_names()
    for name in names:
        if name not in valid:
            raise QuadloadError(f"unknown controller '{name}'; valid: {', '.join(valid)}")
    if len(set(names)) != len(names) or not names:
        raise QuadloadError(f"--compare '{args.compare}' must list distinct controller names, e.g. pid,proposed")
    scenario = load_scenario(args.case, args.overrides, gains=args.gains)
    system = system_for(scenario)
    runs = []
    for name in names:
        traj = run_scenario(scenario, name, system)
        print(f"simulated {scenario.name} / {name}: {traj.status.value}, {traj.reason}")
        runs.append((name, traj))
    return runs, scenario.task.k_c, f"{scenario.name}: {' vs '.join(names)}"


def _view_load(args):
    from toolkit.scenario import parse_value
    from toolkit.simulate import load_trajectory
    from toolkit.viz.animation import run_label

    if args.controller or args.compare or args.overrides:
        raise QuadloadError("--controller, --compare and --set go with --case, not with --trajectory")
    runs, k_cs = [], []
    for path in args.trajectory:
        traj = load_trajectory(path)
        label = run_label(traj, default=Path(path).stem)
        base, n = label, 2
        while label in [r[0] for r in runs]:
            label, n = f"{base}-{n}", n + 1
        runs.append((label, traj))
        k_cs.append(traj.meta.get("k_c"))
    if args.k_c is not None:
        value = parse_value(args.k_c)
        k_c = value if isinstance(value, list) else [value]
    elif all(k is not None for k in k_cs):
        k_c = k_cs[0]
        if any(list(k) != list(k_c) for k in k_cs):
            raise QuadloadError(f"the trajectory files have different barrier boxes k_c {k_cs}; pass --k-c X,Y,Z")
    else:
        missing = args.trajectory[[k is None for k in k_cs].index(True)]
        raise QuadloadError(f"trajectory file {missing} does not record k_c; pass --k-c X,Y,Z [m]")
    scenario = runs[0][1].meta.get("scenario", "trajectory")
    return runs, k_c, f"{scenario}: {' vs '.join(r[0] for r in runs)}"


def cmd_design(args) -> int:
    from toolkit.design.tune import tune, write_outputs

    out = Path(args.out)
    if not args.pareto and args.controller is None:
        raise QuadloadError("design needs --controller NAME (or --pareto)")
    budget = [] if args.budget is None else [f"design.max_iter={args.budget}", f"design.generations={max(1, args.budget // 3)}"]
    if args.pareto:
        names = [n.strip() for n in (args.controllers or "proposed,energy,pid,lqr").split(",") if n.strip()]
        try:
            weights = [float(w) for w in args.weights.split(",")]
        except ValueError:
            raise QuadloadError(f"--weights '{args.weights}' must be comma-separated numbers") from None
        design_sweep(args.case, names, weights, out, list(args.overrides) + budget, args.gains, args.method)
        return 0
    rec = tune(args.case, args.controller, list(args.overrides) + budget, args.gains, args.method)
    overlay, record = write_outputs(rec, out)
    print(f"{args.controller}: objective {rec['start']['J']:.5g} -> {rec['tuned']['J']:.5g} "
          f"(pin.aba re-check {rec['reference_recheck']['J']:.5g}); every constraint holds; {rec['wall_s']:.0f} s")
    print(f"wrote {overlay} (use: --gains {overlay}) and {record}")
    return 0


def design_sweep(case: str, names, weights, out: Path, overrides, gains=(), method=None, log=print) -> dict:
    """Tune every controller for each swing weight; the table's own weight's result is also the
    controller's tuned overlay (``out/<controller>.toml``); fronts.png / fronts.json from all."""
    from toolkit.design.pareto import measure, write_fronts
    from toolkit.design.tune import tune, write_outputs
    from toolkit.scenario import load_scenario

    if any(w < 0 for w in weights):
        raise QuadloadError(f"--weights {weights}: every swing weight must be >= 0")
    base = load_scenario(case, overrides)
    default_w = float(base.tables["design"]["w_swing"])
    cases = list(base.tables["design"]["scenarios"])
    points, tuned = {}, {}
    for name in names:
        pts = [{"label": "paper gains", **measure(cases, name, None, overrides)}]
        for w in weights:
            rec = tune(case, name, list(overrides) + [f"design.w_swing={w}"], gains, method, log=lambda s: log("  " + s))
            try:
                overlay, _ = write_outputs(rec, out / "pareto" / f"{name}-w{w:g}")
                if w == default_w:
                    tuned[name], _ = write_outputs(rec, out)
            except QuadloadError as exc:
                log(f"  {name}, w_swing = {w:g}: {exc}")
                continue
            pts.append({"label": f"w_swing={w:g}", "w_swing": w, "overlay": str(overlay), **measure(cases, name, overlay, overrides)})
        points[name] = pts
    fig = write_fronts(points, out)
    log(f"wrote {fig} and {out / 'fronts.json'}; tuned overlays: {', '.join(str(p) for p in tuned.values()) or 'none'}")
    return {"points": points, "tuned": tuned}


def cmd_bench(args) -> int:
    if args.what == "nmpc":
        from toolkit.bench_nmpc import main as bench_nmpc_main

        return bench_nmpc_main(args)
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

    p = sub.add_parser("reproduce", help="the paper's Cases 1-3 with every controller: tables, figures, index.html")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--controllers", default=None, help="comma-separated subset (default: all closed-loop controllers)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a value in every case, e.g. --set controller.k_f=0.05,0.05,0.1")
    p.add_argument("--gains", action="append", default=[], metavar="FILE", help="gains overlay applied to every case (repeatable)")
    p.add_argument("--tuned", default=None, metavar="DIR", help="a 'quadload design' output directory: adds a tuned run per controller found there, and its fronts")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("verify", help="sampling campaign: barrier invariance and V_dot, falsification, certificate, report")
    _add_scenario_args(p)
    p.add_argument("--controller", required=True, help="proposed, energy or lqr")
    p.add_argument("--plant", default="design", choices=["design", "multibody"])
    p.add_argument("--samples", default="256", help="number of Sobol samples (> 0)")
    p.add_argument("--seed", default="0", help="integer seed of the scrambled Sobol sequence")
    p.add_argument("--out", default=None, help="output directory (report.json, report.html, counterexamples/)")
    p.add_argument("--scheduler", default="local", help="'serial', 'local' (a Dask LocalCluster, default) or tcp://HOST:PORT")
    p.add_argument("--timeout", type=float, default=120.0, help="per-sample wall-time limit [s]")
    p.add_argument("--engine", default="compiled", choices=["compiled", "reference"],
                   help="multibody plant: the compiled loop (V_dot at each control step, default) or the pin.aba loop (every plant step)")
    p.add_argument("--falsify-budget", type=int, default=None, help="rollouts per falsification search (0: none)")
    p.add_argument("--replay", default=None, help="re-run a counterexample scenario file instead of a campaign")
    p.add_argument("--replay-index", default=None, help="re-run sample INDEX of the campaign (seed, index)")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("view", help="play a run (or several) in the live meshcat viewer on 127.0.0.1",
                       description="Simulate a scenario (--case with --controller, or --compare for several "
                       "controllers, each quad in its own colour) or load --trajectory files, serve the meshcat "
                       "viewer on 127.0.0.1, print its URL and play in real time. Nothing opens a browser.")
    p.add_argument("--case", default=None, help="scenario name or .toml path (simulates)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario value (repeatable; with --case)")
    p.add_argument("--gains", action="append", default=[], metavar="FILE", help="gains overlay (with --case; repeatable)")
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
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("design", help="tune a controller's gains on the [design] objective (or sweep Pareto fronts)")
    _add_scenario_args(p, case_default="case1")
    p.add_argument("--controller", default=None, help="the controller to tune: proposed, energy, pid or lqr")
    p.add_argument("--out", required=True, help="output directory (<controller>.toml overlay, design_<controller>.json)")
    p.add_argument("--method", default=None, choices=["ipopt", "de"], help="default: ipopt where gradients exist, else de")
    p.add_argument("--budget", type=int, default=None, help="IPOPT iterations (differential evolution gets a third as generations)")
    p.add_argument("--pareto", action="store_true", help="sweep the swing weight and write fronts.png / fronts.json")
    p.add_argument("--controllers", default=None, help="with --pareto: comma-separated controllers (default: all four)")
    p.add_argument("--weights", default="0.1,1,10", help="with --pareto: swing weights to sweep (w_position = 1)")
    p.set_defaults(func=cmd_design)

    p = sub.add_parser("demo", help="the main job (what 'make demo' runs)")
    p.add_argument("--out", default="out/demo")
    p.add_argument("--controllers", default=None, help="comma-separated subset (default: all)")
    p.add_argument("--design-budget", type=int, default=12, help="IPOPT iterations per tuning (differential evolution: a quarter, as generations)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("controllers", help="list the controllers")
    p.set_defaults(func=lambda a: print("\n".join(__import__("toolkit.controllers", fromlist=["x"]).controller_names())) or 0)

    p = sub.add_parser("cases", help="list the scenarios")
    p.set_defaults(func=lambda a: print("\n".join(__import__("toolkit.scenario", fromlist=["x"]).available_cases())) or 0)

    p = sub.add_parser("bench", help="benchmarks (plant, verify, nmpc, compiled)")
    p.add_argument("what", nargs="?", default="plant", choices=["plant", "verify", "nmpc", "compiled", "design"])
    p.add_argument("--json", dest="json_path", default=None, help="write the figures to this JSON file (merged into it if it exists)")
    p.add_argument("--seconds", type=float, default=30.0, help="simulated time per measurement [s] (nmpc: the Case 1 run)")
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
