"""One sample's summary, and the campaign's numbers aggregated from them as they arrive.

:func:`summarise` turns a verification rollout (:class:`verification.rollout.RolloutData`) into
a small JSON-ready record: the constraint margins (every law), V and V_dot statistics (laws that
declare a Lyapunov candidate), and the performance a user compares controllers on (settling,
peak swing, effort, rotor saturation, solver fallbacks). :class:`Aggregator` folds records into
the campaign's numbers in bounded memory (a 100,000-sample campaign keeps counts, extremes,
per-sample scalars and a seeded reservoir of states, not every record).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import Counter

import numpy as np

from toolkit.model.layouts import DESIGN
from toolkit.simulation.metrics import POSITION_BAND_FLOOR_M, POSITION_BAND_FRACTION, settle_time
from verification import constraints
from verification.stats import clopper_pearson

VDOT_BINS = np.concatenate([-np.logspace(1, -6, 29), [0.0], np.logspace(-6, 1, 29)])
RESOLVED = 1e-3  # V_dot agreement is judged where the gap's own discretisation error is below this x |V_dot| scale
AGREEMENT_TOL = 1e-2  # ... and there the two V_dot computations must agree to this x |V_dot| scale (else a warning)
REGION_POINTS = 40  # states kept per sample where V_dot > tol (for "where it happens")
REGION_RESERVOIR = 200_000  # states kept over a campaign for the region quantiles (all of them below this)
DESIGN_NAMES = DESIGN.labels()
BOX = constraints.BOX


def sample_performance(t, R_b, alpha, beta, F, set_point, start, hover_force: float, saturated=None, fallbacks: int = 0) -> dict:
    """What a user compares controllers on, for one rollout (SI units; angles in degrees where
    the key says so). Settling: the first time after which every axis stays within
    max(2 % of its step, 2 cm) of the set point (None: never); effort: integral of
    |F - (M+m) g e3|^2 dt [N^2 s]."""
    step = np.asarray(set_point) - np.asarray(start)
    band = np.maximum(POSITION_BAND_FRACTION * np.abs(step), POSITION_BAND_FLOOR_M)
    settle = [settle_time(t, R_b[:, i] - set_point[i], band[i]) for i in range(3)] if len(t) else [None]
    F = np.asarray(F)
    # |F - (M+m) g e3|^2 summed x, y, then z (in that order: the integrand's value to the bit), column by column
    effort = float(np.trapezoid((F[:, 0] ** 2 + F[:, 1] ** 2) + (F[:, 2] - hover_force) ** 2, t)) if len(t) > 1 else 0.0
    return {
        "settling_time_s": None if None in settle else float(max(settle)),
        "peak_swing_deg": float(np.degrees(max(np.abs(alpha).max(), np.abs(beta).max()))) if len(t) else None,
        "control_effort_N2s": effort,
        "rotor_saturation_fraction": float(np.mean(np.asarray(saturated) > 0)) if saturated is not None and len(t) else None,
        "solver_fallbacks": int(fallbacks),
    }


def summarise(data, tol: float, pushed: np.ndarray) -> dict:
    """Per-sample summary: margins of every constraint, V_dot statistics outside pushes (when the
    law declares V: ``data.V`` is not None), the two V_dot computations' agreement, performance."""
    mt = data.t if data.margin_t is None else data.margin_t
    ms = data.states if data.margin_states is None else data.margin_states
    worst = constraints.worst(data.margins, data.margin_names, mt, ms, constraints.DESIGN_LABELS)
    n_margin = data.margins.shape[0]
    out = {
        "status": data.status,
        "reason": data.reason,
        "margins": worst,
        "barrier_min_margin": float(data.margins[:, :len(BOX)].min()) if n_margin else None,
        "final_state": data.states[-1].tolist() if len(data.states) else None,
        "performance": data.performance,
        "has_lyapunov": data.V is not None,
    }
    if data.V is None:
        out.update(n_time=int(data.t.size), max_vdot=None, max_vdot_t_s=None, max_vdot_state=None, positive_count=0,
                   pushed_count=int(pushed[:data.t.size].sum()), V0=None, V_end=None, V_min=None, vdot_scale=0.0,
                   vdot_agreement=vdot_agreement(data.t, None, None, None, None, np.inf), vdot_hist=[0] * (len(VDOT_BINS) - 1),
                   positive_states=[], positive_vdot=[], reference_states=_reference_states(data.states))
        return out
    n = data.t.size
    vd = data.vdot
    free = ~pushed[:n]
    positive = (vd > tol) & free
    scale = float(np.abs(vd).max()) if n else 0.0
    agreement = vdot_agreement(data.t, vd, data.vdot_gap, data.vdot_gap_error, free, _box_exit_time(data, mt))
    k = int(np.argmax(np.where(free, vd, -np.inf))) if n else 0
    pos_idx = np.nonzero(positive)[0]
    if pos_idx.size > REGION_POINTS:
        pos_idx = pos_idx[np.linspace(0, pos_idx.size - 1, REGION_POINTS).astype(int)]
    out.update({
        "n_time": int(n),
        "max_vdot": float(vd[k]) if n else None,
        "max_vdot_t_s": float(data.t[k]) if n else None,
        "max_vdot_state": data.states[k].tolist() if n else None,
        "positive_count": int(positive.sum()),
        "pushed_count": int((~free).sum()),
        "V0": float(data.V[0]) if n else None,
        "V_end": float(data.V[-1]) if n else None,
        "V_min": float(data.V.min()) if n else None,
        "vdot_scale": scale,
        "vdot_agreement": agreement,
        "vdot_hist": np.histogram(np.clip(vd[free], VDOT_BINS[0], VDOT_BINS[-1]), bins=VDOT_BINS)[0].tolist(),
        "positive_states": data.states[pos_idx].tolist(),
        "positive_vdot": vd[pos_idx].tolist(),
        "reference_states": _reference_states(data.states),
    })
    return out


def _box_exit_time(data, mt: np.ndarray) -> float:
    """The first time a barrier margin is <= 0 (inf: the box is never left)."""
    b = data.margins[:, :len(BOX)].min(axis=1) if data.margins.size else np.zeros(0)
    hit = np.nonzero(b <= 0)[0]
    return float(mt[hit[0]]) if hit.size else math.inf


def vdot_agreement(t, vdot, gap, gap_error, free, exit_t: float) -> dict:
    """How well V_dot = grad V . s_dot agrees with the finite difference of V, on the intervals
    where the two are comparable.

    Interval k = [t_k, t_k+1] is compared when: both ends are free of pushes (a push starting
    inside it moves V_dot between the nodes); it ends before the box is first left (past the
    barrier V is undefined); and the grid resolves V there (the gap's own discretisation error,
    :func:`verification.rollout.trapezoid_error`, is below :data:`RESOLVED` of the sample's
    |V_dot| scale). ``max_relative`` = max gap / max |V_dot| over the compared intervals, the
    figure judged against :data:`AGREEMENT_TOL`; the excluded counts say what was left out."""
    none = {"max_abs": 0.0, "p99_abs": 0.0, "scale": 0.0, "max_relative": 0.0, "max_relative_t_s": None,
            "compared": 0, "excluded": {"pushes": 0, "outside_box": 0, "unresolved": 0}}
    if vdot is None or gap is None or vdot.size < 2:
        return none
    n = vdot.size
    push_free = free[:n] & np.concatenate([free[1:n], [False]])
    push_free[-1] = False  # the padded last interval is not an interval
    inside = np.concatenate([t[1:n] < exit_t, [False]])
    finite = np.isfinite(gap) & np.isfinite(vdot)
    base = push_free & inside & finite
    if not base.any():
        return none | {"excluded": {"pushes": int((~push_free[:-1]).sum()), "outside_box": int((push_free & ~inside)[:-1].sum()),
                                    "unresolved": 0}}
    scale = float(np.abs(vdot[base]).max())
    err = np.zeros(n) if gap_error is None else gap_error
    resolved = err <= RESOLVED * scale
    use = base & resolved
    g = gap[use]
    k = int(np.argmax(np.where(use, gap, -np.inf))) if use.any() else 0
    return {
        "max_abs": float(g.max()) if g.size else 0.0,
        "p99_abs": float(np.percentile(g, 99)) if g.size else 0.0,
        "scale": scale,
        "max_relative": float(g.max() / scale) if g.size and scale > 0 else 0.0,
        "max_relative_t_s": float(t[k]) if g.size else None,
        "compared": int(use.sum()),
        "excluded": {"pushes": int((~push_free[:-1]).sum()), "outside_box": int((push_free & ~inside)[:-1].sum()),
                     "unresolved": int((base & ~resolved).sum())},
    }


def _reference_states(states: np.ndarray) -> list:
    n = len(states)
    idx = np.linspace(0, n - 1, min(n, REGION_POINTS)).astype(int) if n else np.zeros(0, int)
    return states[idx].tolist()


def sample_key(sample: dict) -> str:
    """A short fingerprint of what a sample is (initial state, plant, push): equal samples, equal keys."""
    return hashlib.sha256(json.dumps(sample, sort_keys=True, default=float).encode()).hexdigest()[:16]


def first_barrier_violation(r: dict):
    """The first time a sample left the barrier box (None: never)."""
    times = [m["first_violation_t_s"] for name, m in r.get("margins", {}).items() if name in BOX and m.get("violated")]
    return min(times) if times else None


class _Reservoir:
    """A seeded uniform sample of at most ``capacity`` rows from a stream (all rows below it)."""

    def __init__(self, capacity: int, width: int, seed: int = 0):
        self.capacity, self.rows, self.seen = capacity, [], 0
        self.width = width
        self.rng = np.random.default_rng(seed)

    def add(self, rows) -> None:
        for row in rows:
            self.seen += 1
            if len(self.rows) < self.capacity:
                self.rows.append(row)
            else:
                j = int(self.rng.integers(0, self.seen))
                if j < self.capacity:
                    self.rows[j] = row

    def array(self) -> np.ndarray:
        return np.array(self.rows) if self.rows else np.zeros((0, self.width))


class Aggregator:
    """The campaign's numbers, folded in one sample at a time (any order; the report sorts by
    index): what :func:`aggregate` returns for a list, in bounded memory."""

    def __init__(self, tol: float):
        self.tol = tol
        self.statuses: Counter = Counter()
        self.n = 0
        self.rows: dict[int, dict] = {}  # index -> the per-sample scalars the report lists
        self.n_time = self.positive = self.pushed = 0
        self.worst_v = self.worst_b = None
        self.per_constraint: dict[str, dict] = {}
        self.agreement: list[tuple[float, float]] = []
        self.scale = 0.0
        self.worst_agreement: dict | None = None  # the sample whose V_dot computations differ most
        self.compared = 0
        self.excluded: dict[str, int] = {}
        self.hist = np.zeros(len(VDOT_BINS) - 1, dtype=np.int64)  # V_dot over every sample and time, pushes excluded
        self.V_min = None
        self.samples_positive = 0
        self.has_lyapunov = False
        self.pos_states = _Reservoir(REGION_RESERVOIR, DESIGN.size, seed=1)
        self.ref_states = _Reservoir(REGION_RESERVOIR, DESIGN.size, seed=2)
        self.performance: dict[str, list] = {}
        self.top_vdot: list[tuple] = []  # (-max_vdot, index, u) of the WORST_KEPT highest
        self.top_barrier: list[tuple] = []  # (margin, index, u) of the WORST_KEPT lowest

    WORST_KEPT = 3

    def _keep(self, heap: list, key: float, r: dict) -> None:
        heap.append((key, r["index"], tuple(r["sample"]["u"])))
        heap.sort()
        del heap[self.WORST_KEPT:]

    def worst_samples(self, by: str, count: int) -> list[tuple[int, tuple]]:
        """(index, u) of the ``count`` worst samples by 'max_vdot' (highest) or 'barrier' (lowest margin)."""
        heap = self.top_vdot if by == "max_vdot" else self.top_barrier
        return [(i, u) for _, i, u in heap[:count]]

    def add(self, r: dict) -> None:
        self.n += 1
        self.statuses[r["status"]] += 1
        sample = r.get("sample") or {}
        self.rows[r["index"]] = {**{k: r.get(k) for k in ("index", "status", "max_vdot", "positive_count", "barrier_min_margin", "wall_s")},
                                 "first_barrier_violation_t_s": first_barrier_violation(r),
                                 "violated": sorted(n for n, m in (r.get("margins") or {}).items() if m["violated"]),
                                 "initial_distance_m": float(np.linalg.norm(sample.get("quad_position", (0, 0, 0)))),
                                 "initial_swing_rad": float(np.hypot(*sample.get("swing", (0, 0)))),
                                 "sample_key": sample_key(sample)}
        if r["status"] == "timeout":
            return
        self.has_lyapunov |= bool(r.get("has_lyapunov", True))
        self.n_time += r["n_time"] - r["pushed_count"]
        self.positive += r["positive_count"]
        self.pushed += r["pushed_count"]
        self.samples_positive += r["positive_count"] > 0
        if r["max_vdot"] is not None:
            self._keep(self.top_vdot, -r["max_vdot"], r)
        if r["barrier_min_margin"] is not None:
            self._keep(self.top_barrier, r["barrier_min_margin"], r)
        if r["max_vdot"] is not None and (self.worst_v is None or r["max_vdot"] > self.worst_v["max_vdot"]
                                         or (r["max_vdot"] == self.worst_v["max_vdot"] and r["index"] < self.worst_v["index"])):
            self.worst_v = _light(r)
        b = r["barrier_min_margin"]
        if b is not None and (self.worst_b is None or b < self.worst_b["barrier_min_margin"]
                              or (b == self.worst_b["barrier_min_margin"] and r["index"] < self.worst_b["index"])):
            self.worst_b = _light(r)
        for name, m in r["margins"].items():
            pc = self.per_constraint.setdefault(name, {"violations": 0, "min_margin": math.inf, "samples": 0,
                                                       "worst_sample": None, "worst": None})
            pc["samples"] += 1
            pc["violations"] += int(m["violated"])
            if m["min_margin"] < pc["min_margin"] or (m["min_margin"] == pc["min_margin"] and r["index"] < pc["worst_sample"]):
                pc["min_margin"], pc["worst_sample"], pc["worst"] = float(m["min_margin"]), r["index"], m
        ag = r["vdot_agreement"]
        self.agreement.append((ag["max_abs"], ag["p99_abs"]))
        if ag["compared"] and (self.worst_agreement is None or ag["max_relative"] > self.worst_agreement["max_relative"]):
            self.worst_agreement = {"max_relative": ag["max_relative"], "sample": r["index"], "t_s": ag["max_relative_t_s"]}
        self.compared += ag["compared"]
        for key, count in ag["excluded"].items():
            self.excluded[key] = self.excluded.get(key, 0) + count
        self.scale = max(self.scale, r["vdot_scale"])
        self.hist += np.asarray(r["vdot_hist"], dtype=np.int64)
        if r["V_min"] is not None:
            self.V_min = r["V_min"] if self.V_min is None else min(self.V_min, r["V_min"])
        self.pos_states.add(r["positive_states"])
        self.ref_states.add(r["reference_states"])
        for key, value in (r.get("performance") or {}).items():
            self.performance.setdefault(key, []).append(value)

    def result(self) -> dict:
        """The campaign's numbers (``report.json``'s aggregate keys)."""
        done = self.n - self.statuses.get("timeout", 0)
        barrier = self.per_constraint_rates(BOX)
        violated = sorted(i for i, row in self.rows.items() if row["first_barrier_violation_t_s"] is not None)
        max_abs = max((a for a, _ in self.agreement), default=0.0)
        return {
            "samples": self.n,
            "statuses": dict(self.statuses),
            "timeouts": self.statuses.get("timeout", 0),
            "barrier": {
                "violations": len(violated),
                "violating_samples": violated[:50],
                "violation_rate": clopper_pearson(len(violated), done).as_dict(),
                "min_margin": self.worst_b["barrier_min_margin"] if self.worst_b else None,
                "worst_sample": self.worst_b["index"] if self.worst_b else None,
                "worst": _worst_barrier_entry(self.worst_b),
                "per_axis": barrier,
            },
            "lyapunov": None if not self.has_lyapunov else {
                "tol": self.tol,
                "max_vdot": self.worst_v["max_vdot"] if self.worst_v else None,
                "max_vdot_sample": self.worst_v["index"] if self.worst_v else None,
                "max_vdot_t_s": self.worst_v["max_vdot_t_s"] if self.worst_v else None,
                "max_vdot_state": dict(zip(DESIGN_NAMES, self.worst_v["max_vdot_state"])) if self.worst_v else None,
                "positive_fraction": self.positive / self.n_time if self.n_time else 0.0,
                "samples_with_positive_vdot": self.samples_positive,
                "samples_with_positive_vdot_fraction": self.samples_positive / done if done else 0.0,
                "samples_with_positive_vdot_rate": clopper_pearson(self.samples_positive, done).as_dict(),
                "time_excluded_for_pushes": self.pushed,
                "V_min": self.V_min,
                "vdot_agreement": {
                    "max_abs": max_abs,
                    "p99_abs": float(np.percentile([p for _, p in self.agreement], 99)) if self.agreement else 0.0,
                    "vdot_scale": self.scale,
                    # the worst sample's gap over its own |V_dot| scale, on the comparable intervals
                    "max_relative_to_scale": self.worst_agreement["max_relative"] if self.worst_agreement else 0.0,
                    "worst": self.worst_agreement,
                    "intervals_compared": self.compared,
                    "intervals_excluded": dict(self.excluded),
                    "tolerance_relative_to_scale": AGREEMENT_TOL,
                    "resolution_relative_to_scale": RESOLVED,
                    "agree": (self.worst_agreement["max_relative"] if self.worst_agreement else 0.0) <= AGREEMENT_TOL,
                },
                "region": region(self.pos_states.array(), self.ref_states.array()),
            },
            "constraints": {name: {"violations": pc["violations"], "min_margin": pc["min_margin"],
                                   "violation_rate": clopper_pearson(pc["violations"], pc["samples"]).as_dict(),
                                   "worst_sample": pc["worst_sample"]}
                            for name, pc in self.per_constraint.items()},
            "performance": self.performance_summary(),
            "vdot_histogram": self.hist.tolist(),
        }

    def per_constraint_rates(self, names) -> dict:
        return {name: clopper_pearson(self.per_constraint[name]["violations"], self.per_constraint[name]["samples"]).as_dict()
                for name in names if name in self.per_constraint}

    def performance_summary(self) -> dict:
        out = {}
        for key, values in self.performance.items():
            vals = [v for v in values if v is not None]
            out[key] = {"median": float(np.median(vals)) if vals else None, "max": float(np.max(vals)) if vals else None,
                        "samples": len(values), "missing": len(values) - len(vals)}
        return out

    def per_sample(self) -> list[dict]:
        return [self.rows[i] for i in sorted(self.rows)]


def _light(r: dict) -> dict:
    keep = ("index", "max_vdot", "max_vdot_t_s", "max_vdot_state", "barrier_min_margin", "margins")
    return {k: r[k] for k in keep}


def _worst_barrier_entry(r):
    if r is None:
        return None
    rows = [(name, r["margins"][name]) for name in BOX if name in r["margins"]]
    name, m = min(rows, key=lambda kv: kv[1]["min_margin"])
    return {"constraint": name, **m}


def region(pos: np.ndarray, ref: np.ndarray) -> dict:
    """Where V_dot > tol happens: quantiles of |state| there, against the same over all samples."""
    def q(a):
        return {name: [float(v) for v in np.percentile(np.abs(a[:, i]), [5, 50, 95])] for i, name in enumerate(DESIGN_NAMES)}

    return {"quantiles": "5 %, 50 %, 95 % of |component|",
            "where_vdot_positive": q(pos) if len(pos) else None,
            "all_sampled_states": q(ref) if len(ref) else None}


def aggregate(results: list[dict], tol: float) -> dict:
    """The campaign's numbers from a list of per-sample summaries."""
    agg = Aggregator(tol)
    for r in results:
        agg.add(r)
    return agg.result()
