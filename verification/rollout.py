"""Rollouts for verification, with V, V_dot and the constraint margins along each one.

Two plants:

* ``design``: the continuous-time closed loop x_dot = f(x, F(x, z)), z_dot = law (the proof's
  setting: rigid cable, the law evaluated at every instant), RK4 at ``design_dt_s``, built once as
  a CasADi ``mapaccum`` over the horizon with V and V_dot = grad V . s_dot evaluated inside.
* ``multibody``: the reference closed loop (``pin.aba`` plant, inner loop, rotor limits, elastic
  cable, 200 Hz zero-order hold), then V along the samples and V_dot = grad V . s_dot with s_dot
  from the plant: obs_dot = (d obs / d y) y_dot, y_dot from the plant's ODE at the logged rotor
  commands, and the controller state interpolated linearly between updates (its forward-Euler
  update is exactly that).

Both also give V_dot by finite differences of V; the two must agree (the report says how well).
The controller only knows the nominal plant; V uses the true masses and the true cable length.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from toolkit.controllers.energy_blf import ENERGY_P
from toolkit.design_model import DesignModel
from toolkit.state import DESIGN, OBS
from verification import constraints
from verification.lyapunov import design_closed_loop, lyapunov_for, obs_from_design


def lyapunov_params(controller, true_params) -> tuple[object, np.ndarray]:
    """(Lyapunov, p) with the plant's true masses in p (the controller may hold nominal ones)."""
    lyap, p = lyapunov_for(controller)
    p = np.asarray(p, dtype=float).copy()
    if controller.name in ("proposed", "energy"):
        p[ENERGY_P.M], p[ENERGY_P.m] = true_params.quad_mass, true_params.payload_mass
        p[ENERGY_P.g] = true_params.gravity
    return lyap, p


@dataclass(frozen=True)
class RolloutData:
    """What a verification rollout returns (arrays over time)."""

    t: np.ndarray
    V: np.ndarray
    vdot: np.ndarray  # grad V . s_dot at the samples (design plant: raised to any positive mean between nodes)
    vdot_gap: np.ndarray  # |forward difference of V - mean of grad V . s_dot| over each interval
    margins: np.ndarray  # (N, len(names))
    margin_names: tuple[str, ...]
    states: np.ndarray  # design state rows (x), for "where"
    z: np.ndarray
    status: str
    reason: str
    trajectory: object = None  # the multibody Trajectory (None for the design plant)
    margin_t: np.ndarray | None = None  # time base of margins if it differs from t (None: t)
    margin_states: np.ndarray | None = None  # states on margin_t (None: states)


def step_gap(t: np.ndarray, V: np.ndarray, vdot: np.ndarray) -> np.ndarray:
    """|(V_k+1 - V_k) / h - (V_dot_k + V_dot_k+1) / 2| per step (the last sample repeats): the
    finite-difference V_dot against the gradient one, both over the same step (O(h^2) when smooth)."""
    if V.size < 2:
        return np.zeros_like(V)
    gap = np.abs(np.diff(V) / np.diff(t) - 0.5 * (vdot[1:] + vdot[:-1]))
    return np.concatenate([gap, gap[-1:]])


class DesignRollout:
    """The design-model closed loop of one controller, built once; call with (x0, z0, p_design).

    The continuous-time closed loop (x, z) is integrated by CVODES (adaptive BDF, abs/rel
    tolerance ``tol``): near the barrier the loop is stiff and a fixed step would step across
    it. Output nodes are ``dt`` apart. Two quadratures ride along: Q1 = integral of V_dot and
    Q2 = integral of max(V_dot, 0), V_dot = grad V . s_dot. At each node V_dot is the gradient
    value; between nodes Q2 catches any positive V_dot the nodes miss; and the forward difference
    (V_k+1 - V_k) / h is checked against the interval's mean gradient V_dot (Q1_k+1 - Q1_k) / h:
    that gap is the two computations' disagreement, independent of the node spacing.
    """

    CHUNK = 200  # nodes per integrator call: a failure keeps everything before its chunk

    def __init__(self, controller, design: DesignModel, true_params, dt: float, duration_s: float,
                 k_c, thrust_max: float, tol: float = 1e-10):
        self.controller, self.dt = controller, float(dt)
        self.n = int(round(duration_s / dt))
        self.k_c, self.thrust_max = np.asarray(k_c, float), thrust_max
        self.nz = nz = controller.z0.size
        lyap, p_v = lyapunov_params(controller, true_params)
        cl = design_closed_loop(controller, design)
        self.L_bounds = (float(controller.z_lower[0]), float(controller.z_upper[0])) if controller.name == "proposed" else None
        w, pd = ca.SX.sym("xz", DESIGN.size + nz), ca.SX.sym("p_design", 4)
        x, z = w[:DESIGN.size], w[DESIGN.size:]
        xd, zd = cl(x, z, pd)
        s = ca.vertcat(x, pd[2], z)
        p_v = ca.DM(p_v)
        V = lyap.V(s, p_v)
        # V_dot = grad V . s_dot  (L is constant on the design model)
        vdot = lyap.grad(s, p_v) @ ca.vertcat(xd, 0, zd)
        F, _ = controller.law(obs_from_design(x, pd[2]), z, ca.DM(controller.p))
        T = design.tension(x, F, pd)
        dae = {"x": w, "p": pd, "ode": ca.vertcat(xd, zd), "quad": ca.vertcat(vdot, ca.fmax(vdot, 0))}
        # the closed loop is autonomous: one integrator over a chunk serves every chunk
        chunk = min(self.CHUNK, self.n)
        grid = np.arange(1, chunk + 1) * self.dt
        opts = {"abstol": tol, "reltol": tol, "max_num_steps": 20000}
        self._integrator = ca.integrator("design_verify", "cvodes", dae, 0.0, grid, opts)
        # after a failed chunk, node by node up to the failure
        self._one = ca.integrator("design_verify_node", "cvodes", dae, 0.0, grid[:1], opts)
        self._monitor = ca.Function("design_verify_monitor", [w, pd], [ca.vertcat(V, vdot, F, T)]).map(self.n + 1)

    def __call__(self, x0: np.ndarray, z0: np.ndarray, p_design: np.ndarray) -> RolloutData:
        w0 = np.concatenate([x0, z0])
        Ws, Qs = [w0[None, :]], [np.zeros((1, 2))]
        status, reason = "finished", "ran the full horizon"
        done, chunk, k_c = 0, min(self.CHUNK, self.n), self.k_c
        node_by_node = False
        while done < self.n:
            start = Ws[-1][-1]
            try:
                res = (self._one if node_by_node else self._integrator)(x0=start, p=p_design)
            except RuntimeError as exc:
                if not node_by_node:
                    node_by_node = True  # redo this chunk one node at a time, up to the failure
                    continue
                # CVODES gave up (too many steps: the loop grew infinitely stiff, or a non-finite
                # right-hand side): report it; the nodes before it stand
                last = [ln for ln in str(exc).strip().splitlines() if ln.strip()]
                status = "solver failed"
                reason = f"t = {done * self.dt:.3f} s: CVODES failed on the next {self.dt:g} s step ({last[-1][:120] if last else 'no message'})"
                break
            W = np.asarray(res["xf"]).T[: self.n - done]
            Q = Qs[-1][-1] + np.asarray(res["qf"]).T[: self.n - done]
            Ws.append(W)
            Qs.append(Q)
            done += W.shape[0]
            R_b = W[:, DESIGN.R_b]
            if not np.isfinite(W).all() or np.any(np.abs(R_b) >= k_c) or np.any(np.abs(W[:, [DESIGN.alpha, DESIGN.beta]]) >= np.pi / 2):
                break
        W, Q = np.vstack(Ws), np.vstack(Qs)
        t = np.arange(W.shape[0]) * self.dt
        M = np.asarray(self._monitor(np.hstack([W.T, np.tile(w0[:, None], (1, self.n + 1 - W.shape[0]))]), p_design)).T[: W.shape[0]]
        V, vdot, F, T = M[:, 0], M[:, 1], M[:, 2:5], M[:, 5]
        h = np.diff(t)
        gap = np.zeros_like(V)
        if V.size > 1:
            mean_vdot = np.diff(Q[:, 0]) / h
            gap[:-1] = np.abs(np.diff(V) / h - mean_vdot)
            gap[-1] = gap[-2]
            # positive V_dot between nodes (Q2 grows): report the interval's mean positive part
            pos_mean = np.diff(Q[:, 1]) / h
            vdot = vdot.copy()
            vdot[:-1] = np.maximum(vdot[:-1], np.where(pos_mean > 0, pos_mean, -np.inf))
        states, z = W[:, :DESIGN.size], W[:, DESIGN.size:]
        finite = np.isfinite(M).all(axis=1) & np.isfinite(W).all(axis=1)
        if not finite.all():
            k = int(np.argmin(finite))
            status, reason = "non-finite state", f"t = {t[k]:.3f} s: the design-model state is not finite"
            t, V, vdot, gap, F, T, states, z = t[:k], V[:k], vdot[:k], gap[:k], F[:k], T[:k], states[:k], z[:k]
        margins = constraints.design_margins(states, z, F, T, self.k_c, self.thrust_max, self.L_bounds)
        barrier = margins[:, :5].min(axis=1) if margins.size else np.zeros(0)
        if barrier.size and barrier.min() <= 0:
            k = int(np.argmax(barrier <= 0))
            status, reason = "constraint violated", f"t = {t[k]:.3f} s: the barrier box or the swing limit was left"
            t, V, vdot, gap, states, z, margins = t[:k + 1], V[:k + 1], vdot[:k + 1], gap[:k + 1], states[:k + 1], z[:k + 1], margins[:k + 1]
        return RolloutData(t=t, V=V, vdot=vdot, vdot_gap=gap, margins=margins, margin_names=constraints.DESIGN_CONSTRAINTS,
                           states=states, z=z, status=status, reason=reason)


class MultibodyVdot:
    """V and V_dot = grad V . s_dot along a multibody trajectory (built once per controller and plant)."""

    def __init__(self, controller, system, true_params):
        lyap, p_v = lyapunov_params(controller, true_params)
        self.nz = controller.z0.size
        self.z0 = controller.z0.copy()
        tw = system.twin
        ny = system.model.layout.state.size
        y, cmd = ca.SX.sym("y", ny), ca.SX.sym("rotor_cmd", 4)
        dq, dp = ca.SX.sym("d_quad", 3), ca.SX.sym("d_payload", 3)
        z, zdot = ca.SX.sym("z", self.nz), ca.SX.sym("z_dot", self.nz)
        obs = tw.observe(y)
        obs_dot = ca.jacobian(obs, y) @ tw.ode(y, cmd, dq, dp)

        def design_of(o):
            return ca.vertcat(o[OBS.R_b], o[OBS.alpha], o[OBS.beta], o[OBS.R_b_dot], o[OBS.alpha_dot], o[OBS.beta_dot])

        s = ca.vertcat(design_of(obs), obs[OBS.L], z)
        s_dot = ca.vertcat(design_of(obs_dot), obs_dot[OBS.L], zdot)
        V = lyap.V(s, ca.DM(p_v))
        # V_dot = grad V . s_dot, s_dot from the plant
        vdot = lyap.grad(s, ca.DM(p_v)) @ s_dot
        self._f = ca.Function("multibody_vdot", [y, cmd, dq, dp, z, zdot], [V, vdot])
        self._maps: dict[int, ca.Function] = {}

    def __call__(self, traj, disturbances, position_period_steps: int, z_signal: str | None) -> tuple[np.ndarray, np.ndarray]:
        n = traj.t.size
        if n not in self._maps:
            self._maps[n] = self._f.map(n)
        dt = traj.t[1] - traj.t[0] if n > 1 else 1.0
        dq, dp = np.zeros((n, 3)), np.zeros((n, 3))
        for d in disturbances:
            k0, k1 = int(round(d.start_s / dt)), int(round((d.start_s + d.duration_s) / dt))
            (dq if d.body == "quad" else dp)[k0:min(k1, n)] += np.asarray(d.force)
        if self.nz and z_signal in traj.signals:
            z, zdot = interpolated_controller_state(traj.signals[z_signal], traj.t, position_period_steps, float(self.z0[0]))
        else:  # no internal state, or one that never changes (energy: L_hat fixed)
            z, zdot = np.tile(self.z0, (n, 1)), np.zeros((n, self.nz))
        V, vdot = self._maps[n](traj.state.T, traj.rotor_command.T, dq.T, dp.T, z.T.reshape(self.nz, n), zdot.T.reshape(self.nz, n))
        return np.asarray(V).ravel(), np.asarray(vdot).ravel()


def vdot_monitor(controller, system) -> ca.Function:
    """A monitor for the compiled loop, ``(y, y_dot, z, p_ctl, plant_p) -> (V, V_dot)`` at each
    control step: s from the observation map, s_dot = (d obs / d y) y_dot with the law's z_dot,
    V with the plant's true masses (``plant_p``, :data:`toolkit.plant.RUNTIME_PLANT`)."""
    from toolkit.plant import RUNTIME_PLANT

    lyap, p_v = lyapunov_params(controller, system.params)
    tw = system.twin
    ny = system.model.layout.state.size
    nz = controller.z0.size
    y, y_dot = ca.SX.sym("y", ny), ca.SX.sym("y_dot", ny)
    z, p_ctl = ca.SX.sym("z", nz), ca.SX.sym("p_ctl", controller.p.size)
    plant_p = ca.SX.sym("plant_p", RUNTIME_PLANT.size)
    obs = tw.observe(y)
    obs_dot = ca.jacobian(obs, y) @ y_dot
    _, z_dot = controller.law(obs, z, p_ctl)

    def design_of(o):
        return ca.vertcat(o[OBS.R_b], o[OBS.alpha], o[OBS.beta], o[OBS.R_b_dot], o[OBS.alpha_dot], o[OBS.beta_dot])

    pv = ca.SX(ca.DM(p_v))
    if controller.name in ("proposed", "energy"):
        pv[ENERGY_P.M] = plant_p[RUNTIME_PLANT.quad_mass]
        pv[ENERGY_P.m] = plant_p[RUNTIME_PLANT.payload_mass]
    if controller.name == "energy":
        z_dot = ca.SX.zeros(nz)  # L_hat fixed
    s = ca.vertcat(design_of(obs), obs[OBS.L], z)
    s_dot = ca.vertcat(design_of(obs_dot), obs_dot[OBS.L], z_dot)
    # V_dot = grad V . s_dot, s_dot from the plant
    vdot = lyap.grad(s, pv) @ s_dot
    return ca.Function("lyapunov", [y, y_dot, z, p_ctl, plant_p], [ca.vertcat(lyap.V(s, pv), vdot)])


def interpolated_controller_state(logged: np.ndarray, t: np.ndarray, every: int, z0: float) -> tuple[np.ndarray, np.ndarray]:
    """The controller state as the continuous-time object V sees: linear between updates.

    ``logged`` holds, at each plant step, the value after the latest update (zero-order hold):
    the update at control step k (time t_k) moves z_k to z_{k+1} = z_k + h z_dot_k, and the wrapper's
    forward Euler is exactly z(t) = z_k + (t - t_k) z_dot_k over [t_k, t_k + h). z_0 is ``z0``.
    """
    n = logged.size
    idx = np.arange(0, n, every)
    after = logged[idx]
    before = np.concatenate([[z0], after[:-1]])
    h = every * (t[1] - t[0]) if n > 1 else 1.0
    slope = (after - before) / h
    k = np.minimum(np.arange(n) // every, idx.size - 1)
    return (before[k] + slope[k] * (t - t[idx[k]]))[:, None], slope[k][:, None]


def multibody_margins(traj, k_c, thrust_max, controller):
    L_bounds = (float(controller.z_lower[0]), float(controller.z_upper[0])) if controller.name == "proposed" else None
    return constraints.multibody_margins(traj, k_c, thrust_max, L_bounds)
