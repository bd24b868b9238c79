"""Reading a compiled run's outputs as the reference loop would have recorded it: the first stop
(the reference loop's order: at each row the observation checks, then, on a control row, the law's
domain and a finite force, then a finite next state), and the :class:`Rollout` record."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from toolkit.compiled.loop import CompiledLoop
from toolkit.laws.base import CasadiLawController
from toolkit.laws.contract import ExitStatus
from toolkit.model.params import PlantParams
from toolkit.model.reference import REFERENCE
from toolkit.plant.inner_loop import INNER_OUT
from toolkit.simulation.scenario import Scenario
from toolkit.simulation.loop import reference_rows, reference_signals
from toolkit.simulation.stops import StopRules
from toolkit.simulation.trajectory import Trajectory


@dataclass(frozen=True)
class _Sample:
    y0: np.ndarray
    params: PlantParams
    controller: CasadiLawController
    c: np.ndarray


@dataclass(frozen=True)
class _Stop:
    last: int  # last row kept
    status: ExitStatus
    reason: str
    kind: str  # "finished", "observation", "domain", "force", "plant"


def first_stop(O, Y, F, dom, controller, scenario: Scenario, min_len: float, n: int, P: int, dt: float,
               row0: int = 0) -> _Stop:
    """The reference loop's first stop, found by scanning (same order: at each row the
    observation checks, then, on a control row, the law's domain and a finite force, then a
    finite next state): the observation rows by :meth:`StopRules.first`, the domain rows by the
    law's margins, confirmed by the controller's own ``domain`` check (which gives the reason).
    ``row0``: the plant step the rows start at (a multiple of P; a chunk's scan during an early
    stop), so a moving reference and its corridor are read at the rows' own times; the returned
    rows are counted from ``row0``."""
    O, Y = O[:n], Y[:n]
    inf = n + 1
    R_d = (scenario.reference.sample((row0 + np.arange(n)) * dt)[:, REFERENCE.R_d]
           if scenario.reference.moving else None)
    first_obs = StopRules(scenario.task.set_point, scenario.limits, min_len).first(O, R_d)
    i_obs, obs_problem = first_obs if first_obs is not None else (inf, None)
    # control rows the law ran on: r = k P < n - 1
    n_ctl = (n - 2) // P + 1 if n >= 2 else 0
    i_dom, dom_reason = inf, None
    if dom.shape[1] and n_ctl:
        with np.errstate(invalid="ignore"):
            cand_k = ~np.all(dom[:n_ctl] > 1e-12, axis=1)
        moving = scenario.reference.moving
        for k in np.flatnonzero(cand_k):
            if moving:  # the law's domain at that period's reference (its corridor box)
                tk = (row0 + k * P) * dt
                controller.track(tk, scenario.reference.sample(tk)[0])
            reason = controller.domain(O[k * P])
            if reason is not None:
                i_dom, dom_reason = int(k * P), reason
                break
        if moving:
            controller.reset()
    i_F = inf
    if n_ctl:
        with np.errstate(invalid="ignore", over="ignore"):
            bad = np.flatnonzero(~np.isfinite(F[:n_ctl].sum(axis=1)))
        if bad.size:
            i_F = int(bad[0] * P)
    i_Y = inf
    if n >= 2:
        with np.errstate(invalid="ignore", over="ignore"):
            bad = np.flatnonzero(~np.isfinite(Y[1:n].sum(axis=1)))
        if bad.size:
            i_Y = int(bad[0])
    # earliest row; on a tie the order within a row of the reference loop
    first = min(i_obs, i_dom, i_F, i_Y, n - 1)
    t = (row0 + first) * dt
    if i_obs == first:
        return _Stop(first, obs_problem[0], f"t = {t:.3f} s: {obs_problem[1]}", "observation")
    if first == n - 1:
        return _Stop(first, ExitStatus.FINISHED, f"ran the full {scenario.duration_s:g} s", "finished")
    if i_dom == first:
        return _Stop(first, ExitStatus.CONSTRAINT_VIOLATED, f"t = {t:.3f} s: {dom_reason}", "domain")
    if i_F == first:
        Fk = F[first // P]
        return _Stop(first, ExitStatus.NON_FINITE,
                     f"t = {t:.3f} s: controller {controller.name} returned a non-finite force command {Fk.tolist()}", "force")
    return _Stop(first, ExitStatus.NON_FINITE, f"t = {t + dt:.3f} s: the plant state is not finite", "plant")


class StopScan:
    """The first stop of a run whose rows arrive chunk by chunk (the campaign's early stop): the
    same :class:`_Stop` as :func:`first_stop` over every row, with each row tested about once.

    ``clean`` (a multiple of P) is a row before which nothing stops the run. After each chunk a
    cheap superset test runs over the rows from ``clean`` on (:meth:`StopRules.candidates`, a
    domain margin <= 1e-12, a non-finite force command, a non-finite next state: the candidates
    :func:`first_stop` itself starts from); without a candidate ``clean`` moves up to the chunk's
    last rows; a candidate is settled by :func:`first_stop` from its control period on (``row0``):
    since nothing before that row stops the run, the first stop found there is the run's.
    :meth:`final` is :func:`first_stop` from ``clean`` to the record's end, in absolute rows.

    ``in_loop``: the compiled chunk's ``quiet`` flags (:meth:`toolkit.compiled.loop.CompiledLoop._chunk_c`)
    were computed with :attr:`bounds` (``loop.constants(..., stop_bounds=scan.bounds)``); then
    the pre-test reads one flag per period instead of passing over the rows (a flag of 1 implies
    every test of the row pass below; a 0 only sends the rows to the candidate search, as before)."""

    def __init__(self, controller, scenario: Scenario, min_len: float, P: int, dt: float):
        self.controller, self.scenario, self.min_len, self.P, self.dt = controller, scenario, min_len, P, dt
        self.rules = StopRules(scenario.task.set_point, scenario.limits, min_len)
        # a set point's limits as per-column bounds (StopRules.bounds): one pass over a chunk's
        # observations rules out every stop rule at once (a moving reference: the detailed test)
        self.bounds = None if scenario.reference.moving else self.rules.bounds()
        self.clean = 0
        self.in_loop = False

    def _quiet(self, out: dict, r0: int, r1: int) -> bool:
        """Whether no row in [r0, r1) can stop the run, in a few passes (False: look closer)."""
        if self.bounds is None:
            return False
        k0, k1 = r0 // self.P, -(-r1 // self.P)
        if self.in_loop:
            return bool(out["quiet"][k0:k1].all())
        lo, hi = self.bounds
        O = out["O"][r0:r1]
        if not ((O >= lo) & (O <= hi)).all():  # NaN fails both comparisons
            return False
        with np.errstate(invalid="ignore", over="ignore"):
            dom = out["dom"][k0:k1]
            # a row sum that is not finite makes the total not finite (inf, or inf - inf = NaN)
            return bool((dom > 1e-12).all() and np.isfinite(out["F"][k0:k1].sum()) and np.isfinite(out["Y"][r0 + 1:r1].sum()))

    def _first_candidate(self, out: dict, r0: int, r1: int) -> int | None:
        """The first row in [r0, r1) at which a stop rule may fire (None: none can)."""
        P, rows = self.P, []
        O = out["O"][r0:r1]
        R_d = (self.scenario.reference.sample((r0 + np.arange(r1 - r0)) * self.dt)[:, REFERENCE.R_d]
               if self.scenario.reference.moving else None)
        obs = np.flatnonzero(self.rules.candidates(O, R_d))
        if obs.size:
            rows.append(r0 + int(obs[0]))
        k0, k1 = r0 // P, -(-r1 // P)
        with np.errstate(invalid="ignore", over="ignore"):
            dom = out["dom"][k0:k1]
            if dom.shape[1]:
                bad = np.flatnonzero(~np.all(dom > 1e-12, axis=1))
                if bad.size:
                    rows.append((k0 + int(bad[0])) * P)
            bad = np.flatnonzero(~np.isfinite(out["F"][k0:k1].sum(axis=1)))
            if bad.size:
                rows.append((k0 + int(bad[0])) * P)
            bad = np.flatnonzero(~np.isfinite(out["Y"][r0 + 1:r1].sum(axis=1)))  # row r stops on a non-finite Y[r + 1]
            if bad.size:
                rows.append(r0 + int(bad[0]))
        return min(rows) if rows else None

    def _scan(self, out: dict, a: int, r1: int) -> _Stop:
        P = self.P
        return first_stop(out["O"][a:r1], out["Y"][a:r1], out["F"][a // P:], out["dom"][a // P:], self.controller,
                          self.scenario, self.min_len, r1 - a, P, self.dt, row0=a)

    def chunk(self, out: dict, r1: int) -> bool:
        """Whether the run has stopped strictly before row ``r1 - 1`` (rows below ``r1`` computed)."""
        c = None if self._quiet(out, self.clean, r1) else self._first_candidate(out, self.clean, r1)
        if c is not None:
            a = self.P * (c // self.P)
            stop = self._scan(out, a, r1)
            if stop.kind != "finished" and stop.last < r1 - a - 1:
                self.clean = a
                return True
        self.clean = max(self.clean, self.P * ((r1 - 1) // self.P))  # nothing stops before row r1 - 1
        return False

    def final(self, out: dict, n: int) -> _Stop:
        """The run's first stop over its ``n`` rows (:func:`first_stop` over all of them)."""
        stop = self._scan(out, self.clean, n)
        return dataclasses.replace(stop, last=stop.last + self.clean)


def valid_periods(stop: _Stop, P: int) -> int:
    """Number of control periods whose step the reference loop completed (law and inner loop):
    rows k P < last, and the last row too when the stop came after it (a non-finite next state)."""
    last = stop.last
    n = (last - 1) // P + 1 if last >= 1 else 0
    if stop.kind == "plant" and last % P == 0:
        n = last // P + 1
    return n


@dataclass(frozen=True)
class Rollout:
    """One run of the compiled (or VM, or reference) loop: the trajectory as
    :func:`toolkit.simulate.simulate` records it, and the monitors at each control step."""

    trajectory: Trajectory
    monitor_t: np.ndarray  # (k,) times [s] of the control steps the monitors were evaluated at
    monitors: Mapping[str, np.ndarray]  # label -> (k,) values
    engine: str  # "compiled", "casadi-vm" or "reference"
    wall_s: float  # wall time of the run (Functions built; compile excluded)


def record_rows(out: dict, stop: _Stop, P: int, controller) -> dict[str, np.ndarray]:
    """The rows the reference loop records up to the stop, from a compiled run's outputs: Y, O,
    U (rotor commands), S (inner-loop signals, :data:`INNER_OUT`), K (T, r_h, v_h) per plant step
    as computed, F (the force command in force at each row) and Z (the controller's logged
    states, ``controller.signal_names``, after the latest update); the stopping row keeps the
    commands in force (zero-order hold), as the reference loop does. U and S may be views of
    ``out`` (then written in place)."""
    k = stop.last + 1
    # views of the (private) outputs when most rows are kept, copies when a short record would
    # otherwise hold the whole horizon's arrays alive
    rows = (lambda a: a[:k]) if 2 * k > len(out["Y"]) else (lambda a: a[:k].copy())
    Y, O, Uc, S_in, Kin = rows(out["Y"]), rows(out["O"]), rows(out["U"]), rows(out["S"]), rows(out["K"])
    # row r holds period r // P's values: each period's row repeated P times (the logged columns
    # picked on the periods' rows first, a fifth of the rows)
    n_per = -(-k // P)
    Fc = np.repeat(out["F"][:n_per], P, axis=0)[:k]
    log_idx = [controller.z_names.index(s) for s in controller.signal_names]
    S_ctl = np.repeat(out["Z"][:n_per][:, log_idx], P, axis=0)[:k]
    last = stop.last
    if stop.kind != "plant":
        # the stopping row keeps the commands in force (zero-order hold), as the reference does
        if last == 0:
            Fc[0], Uc[0], S_in[0], S_ctl[0] = 0.0, 0.0, 0.0, 0.0
        else:
            Fc[last], Uc[last], S_in[last], S_ctl[last] = Fc[last - 1], Uc[last - 1], S_in[last - 1], S_ctl[last - 1]
        if stop.kind == "force":
            Fc[last] = out["F"][last // P]
    return {"Y": Y, "O": O, "U": Uc, "S": S_in, "K": Kin, "F": Fc, "Z": S_ctl}


def _record(loop: CompiledLoop, out: dict, sample: _Sample, scenario: Scenario, stop: _Stop,
            engine: str, wall_s: float) -> Rollout:
    P, dt, ctl = loop.P, loop.dt, sample.controller
    k = stop.last + 1
    r = record_rows(out, stop, P, ctl)
    Y, O, Uc, S_in, Kin, Fc, S_ctl = (r[key] for key in ("Y", "O", "U", "S", "K", "F", "Z"))
    T, ph, vh = Kin[:, 0], Kin[:, 1:4], Kin[:, 4:7]
    signals = {name: S_ctl[:, j].copy() for j, name in enumerate(ctl.signal_names)}
    for name in INNER_OUT.fields:  # the same inner-loop signals as the reference loop
        signals[name] = S_in[:, INNER_OUT[name]].copy()
    signals["controller_time_s"] = np.zeros(k)  # not measured per step inside the Function
    if scenario.reference.moving:
        signals.update(reference_signals(reference_rows(scenario.reference, k, dt)))
    meta = _meta(scenario, ctl.name, sample.params, engine)
    traj = Trajectory(
        t=np.arange(k) * dt, state=Y, obs=O, force_command=Fc, rotor_command=Uc, cable_tension=T,
        payload_position=ph, payload_velocity=vh, signals=signals, status=stop.status, reason=stop.reason,
        set_point=np.asarray(scenario.task.set_point, dtype=float).copy(), layout=loop.layout, meta=meta,
    )
    nv = valid_periods(stop, P)
    M = out["M"][:nv]
    monitors = {label: M[:, j].copy() for j, label in enumerate(loop.monitor_labels)}
    return Rollout(trajectory=traj, monitor_t=np.arange(nv) * P * dt, monitors=monitors, engine=engine, wall_s=wall_s)


def _meta(scenario: Scenario, controller_name: str, params: PlantParams, engine: str) -> dict:
    return {
        "scenario": scenario.name,
        "controller": controller_name,
        "plant": "multibody",  # the compiled loop is the multibody plant's (the same keys as toolkit.simulation.run's record)
        "scenario_as_run": scenario.raw,
        "plant_params": params.as_dotted(),
        "controller_plant_params": scenario.plant.as_dotted(),
        "k_c": list(scenario.task.k_c),
        "engine": engine,
    }
