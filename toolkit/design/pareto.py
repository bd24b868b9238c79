"""Pareto fronts: every controller tuned for a sweep of the swing weight, then measured on the
nominal cases (settling time, peak swing, effort); one figure with every controller's front."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from toolkit import metrics  # noqa: E402
from toolkit.figures import COLOURS  # noqa: E402
from toolkit.simulate import atomic_write  # noqa: E402


def measure(case_names, controller: str, gains_file: Path | None, overrides=()) -> dict:
    """Settling time (the largest over the cases), peak swing and effort on the nominal cases."""
    from toolkit.run import run_scenario
    from toolkit.scenario import load_scenario

    settle, swing, effort = [], [], 0.0
    for name in case_names:
        sc = load_scenario(name, overrides, gains=[gains_file] if gains_file else [])
        traj = run_scenario(sc, controller)
        m = metrics.compute(traj, sc.task.k_c, sc.plant.total_mass * sc.plant.gravity)
        settle.append(m["settling_time_s"]["all"])
        swing.append(max(m["peak_swing_deg"].values()) if name != "case2" else max(m["swing_overshoot_deg"].values()))
        effort += m["control_effort_N2s"]
    return {"settling_time_s": None if None in settle else max(settle), "peak_swing_deg": max(swing), "effort_N2s": effort}


def front(points: list[dict], x: str, y: str) -> list[dict]:
    """The non-dominated points (smaller is better in both), sorted by x."""
    ok = [p for p in points if p[x] is not None and p[y] is not None]
    keep = [p for p in ok if not any(q[x] <= p[x] and q[y] <= p[y] and (q[x] < p[x] or q[y] < p[y]) for q in ok)]
    return sorted(keep, key=lambda p: p[x])


def write_fronts(points: dict[str, list[dict]], out: Path) -> Path:
    """fronts.json and fronts.png (settling time against peak swing and against effort)."""
    out.mkdir(parents=True, exist_ok=True)
    data = {ctl: {"points": pts, "front_swing": front(pts, "settling_time_s", "peak_swing_deg"),
                  "front_effort": front(pts, "settling_time_s", "effort_N2s")} for ctl, pts in points.items()}
    atomic_write(out / "fronts.json", lambda tmp: tmp.write_text(json.dumps(data, indent=2) + "\n"))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ctl, d in data.items():
        colour = COLOURS.get(ctl)
        for ax, key, fr in ((axes[0], "peak_swing_deg", d["front_swing"]), (axes[1], "effort_N2s", d["front_effort"])):
            pts = [p for p in d["points"] if p["settling_time_s"] is not None]
            ax.scatter([p["settling_time_s"] for p in pts], [p[key] for p in pts], color=colour, s=14, alpha=0.5)
            ax.plot([p["settling_time_s"] for p in fr], [p[key] for p in fr], "-o", color=colour, ms=4, label=ctl)
            start = [p for p in d["points"] if p.get("label") == "paper gains"]
            if start and start[0]["settling_time_s"] is not None:
                ax.scatter([start[0]["settling_time_s"]], [start[0][key]], marker="x", color=colour, s=50)
    axes[0].set_ylabel("peak swing [deg]")
    axes[1].set_ylabel("control effort [N^2 s]")
    axes[1].set_yscale("log")
    for ax in axes:
        ax.set_xlabel("settling time, worst case [s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_title("fronts: settling time vs peak swing (x: starting gains)")
    axes[1].set_title("fronts: settling time vs effort")
    fig.tight_layout()
    atomic_write(out / "fronts.png", lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return out / "fronts.png"
