"""The multibody plant: ``pin.aba`` forward dynamics plus rotors, the elastic cable and
disturbances, integrated with fixed-step RK4 (and a ``solve_ivp`` reference for checks).

State y = (q, v, f) with the layout of :class:`toolkit.model.PlantLayout`: q and v the joint
coordinates and rates (quad position [m], swing angles [rad], cable length [m], ZYX Euler angles
[rad]), f the four rotor thrusts [N].

Forces, all in SI units:

* rotors: thrust f_i >= 0 along body z at the rotor positions of a '+' frame (1: +x, 2: +y,
  3: -x, 4: -y, arm d), reaction torque k_m f_i with signs (+, -, +, -); each rotor follows its
  command with a first-order lag, df_i/dt = (f_cmd,i - f_i) / tau_m, commands clipped to
  [0, f_max] by the mixer (:mod:`toolkit.inner_loop`);
* cable: a unilateral spring-damper on the prismatic joint, tension
  T = max(0, k_s (l - L0) + c_s dl/dt) when l > L0 and 0 when slack (generalised force -T);
* disturbances: world-frame forces at the quad's and the payload's centres of mass.

Integration over one step h: the rotor lag is solved exactly (it is linear), so the rotor
wrench is known at the RK4 stage times t, t + h/2, t + h; the mechanics use classical RK4 with
the disturbance held over the step. The CasADi twin (:func:`build_twin_plant`) implements the
same scheme, so the two paths agree to rounding.

Runtime plant parameters: with ``runtime_params=True`` the twin's Functions (and
:class:`Rk4Glue`) take the masses, the cable's rest length, stiffness and damping and the rotor
time constant (:data:`RUNTIME_PLANT`) as a trailing input ``plant_p`` instead of compiling in
the numbers, so one generated (and compiled) Function serves every perturbation of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import casadi as ca
import numpy as np
import pinocchio as pin
from scipy.integrate import solve_ivp

from toolkit.buffers import bind as bind_buffers
from toolkit.model import N_ROTORS, QuadPayloadModel
from toolkit.params import PlantParams
from toolkit.state import OBS, Layout
from toolkit.twin import build_twin

# Plant parameters the runtime variant of the twin takes as an input vector (SI units), in
# PlantParams field names: M [kg], m [kg], L0 [m], k_s [N/m], c_s [N s/m], tau_m [s].
RUNTIME_PLANT = Layout(
    "runtime_plant_params",
    [("quad_mass", 1), ("payload_mass", 1), ("cable_rest_length", 1), ("cable_stiffness", 1),
     ("cable_damping", 1), ("rotor_time_constant", 1)],
)


def runtime_plant_vector(params: PlantParams) -> np.ndarray:
    """The :data:`RUNTIME_PLANT` vector of ``params``."""
    return RUNTIME_PLANT.pack(**{name: getattr(params, name) for name in RUNTIME_PLANT.fields})


class RuntimeParams:
    """``params`` with the :data:`RUNTIME_PLANT` fields replaced by entries of the CasADi symbol
    ``sym``; the other fields keep their numbers. Derived values (``total_mass``, ...) are not
    offered: they would silently mix the two."""

    def __init__(self, params: PlantParams, sym: ca.SX):
        self._params, self.sym = params, sym
        self._fields = {f.name for f in fields(params)}

    def __getattr__(self, name: str):
        if name.startswith("_"):
            raise AttributeError(name)
        if name in RUNTIME_PLANT.fields:
            return self.sym[RUNTIME_PLANT[name]]
        if name in self._fields:
            return getattr(self._params, name)
        raise AttributeError(f"RuntimeParams offers the PlantParams fields only, not {name!r}")


def mixer_matrix(params: PlantParams) -> np.ndarray:
    """4 x 4 map from rotor thrusts [N] to (total thrust [N], body torques tau_x, tau_y, tau_z [N m])."""
    d, km = params.arm_length, params.yaw_moment_coefficient
    return np.array(
        [
            [1.0, 1.0, 1.0, 1.0],
            [0.0, d, 0.0, -d],
            [-d, 0.0, d, 0.0],
            [km, -km, km, -km],
        ]
    )


def cable_tension(params: PlantParams, length: float, rate: float) -> float:
    """Tension [N] of the unilateral elastic cable at length ``length`` [m], rate ``rate`` [m/s]."""
    if length <= params.cable_rest_length:
        return 0.0
    return max(0.0, params.cable_stiffness * (length - params.cable_rest_length) + params.cable_damping * rate)


class Rk4Glue:
    """The arithmetic of one plant step around four forward-dynamics evaluations, as CasADi Functions.

    Both plants share it: :class:`MultibodyPlant` puts ``pin.aba`` between the stages, the twin
    puts its generated ABA. Stage formulas (Nystrom form of classical RK4 for q'' = a, exact):

        q1 = q,                       v1 = v
        q2 = q + h/2 v,               v2 = v + h/2 a1
        q3 = q + h/2 v + h^2/4 a1,    v3 = v + h/2 a2
        q4 = q + h v + h^2/2 a2,      v4 = v + h a3
        q+ = q + h v + h^2/6 (a1 + a2 + a3),   v+ = v + h/6 (a1 + 2 a2 + 2 a3 + a4)

    with the rotor thrusts solved exactly, f(t) = f_cmd + (f0 - f_cmd) exp(-t / tau_m), so the rotor
    wrench (body frame, Pinocchio order: force, torque) is exact at t, t + h/2, t + h. Stage k
    returns (q_k, v_k, tau_k, w_k): tau_k holds the cable force -T(l_k, l_dot_k) on the cable joint.

    With ``runtime_params=True`` every Function takes a trailing input ``plant_p``
    (:data:`RUNTIME_PLANT`) for the cable and rotor parameters.
    """

    def __init__(self, params: PlantParams, layout, dt: float, runtime_params: bool = False):
        nq, nv = layout.nq, layout.nv
        self.nq, self.nv, self.runtime_params = nq, nv, runtime_params
        y = ca.SX.sym("y", layout.state.size)
        cmd = ca.SX.sym("rotor_cmd", N_ROTORS)
        a = [ca.SX.sym(f"a{i}", nv) for i in range(1, 5)]
        q, v, f0 = y[:nq], y[nq:nq + nv], y[layout.state.rotor]
        extra, extra_names = [], []
        mix = ca.DM(mixer_matrix(params))
        if runtime_params:
            pp = ca.SX.sym("plant_p", RUNTIME_PLANT.size)
            params = RuntimeParams(params, pp)
            extra, extra_names, exp = [pp], ["plant_p"], ca.exp
        else:
            exp = math.exp
        h, tm = dt, params.rotor_time_constant

        def tau_of(qs, vs):
            tau = ca.SX.zeros(nv)
            tau[layout.cable] = -cable_tension_expr(params, qs[layout.cable], vs[layout.cable])
            return tau

        def wrench(thrusts):
            u = mix @ thrusts
            return ca.vertcat(0, 0, u[0], u[1:])

        f_half = cmd + (f0 - cmd) * exp(-0.5 * h / tm)
        f_end = cmd + (f0 - cmd) * exp(-h / tm)
        stages = [
            (q, v, f0),
            (q + (0.5 * h) * v, v + (0.5 * h) * a[0], f_half),
            (q + (0.5 * h) * v + (h * h / 4) * a[0], v + (0.5 * h) * a[1], f_half),
            (q + h * v + (h * h / 2) * a[1], v + h * a[2], f_end),
        ]
        self.stages = [
            ca.Function(f"rk4_stage{k + 1}", [y, cmd] + a[:k] + extra, [qs, vs, tau_of(qs, vs), wrench(fs)],
                        ["y", "rotor_cmd"] + [f"a{i}" for i in range(1, k + 1)] + extra_names, ["q", "v", "tau", "wrench"])
            for k, (qs, vs, fs) in enumerate(stages)
        ]
        y_next = ca.vertcat(
            q + h * v + (h * h / 6) * (a[0] + a[1] + a[2]),
            v + (h / 6) * (a[0] + 2 * a[1] + 2 * a[2] + a[3]),
            f_end,
        )
        self.final = ca.Function("rk4_final", [y, cmd] + a + extra, [y_next],
                                 ["y", "rotor_cmd", "a1", "a2", "a3", "a4"] + extra_names, ["y_next"])


def cable_tension_expr(params: PlantParams, length, rate):
    """CasADi twin of :func:`cable_tension`."""
    spring = params.cable_stiffness * (length - params.cable_rest_length) + params.cable_damping * rate
    return ca.if_else(length > params.cable_rest_length, ca.fmax(0.0, spring), 0.0)


class MultibodyPlant:
    """The reference plant: Pinocchio's ABA on the URDF model, RK4 at step ``dt`` [s].

    The per-step arithmetic runs in :class:`Rk4Glue`'s CasADi Functions through preallocated
    buffers (a CasADi call then costs about 0.3 us, against about 1 us per small NumPy operation);
    the dynamics are ``pin.aba``. Not re-entrant: use one plant per thread.
    """

    def __init__(self, model: QuadPayloadModel, dt: float = 1e-3):
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError("dt must be positive")
        self.model, self.params, self.layout, self.dt = model, model.params, model.layout, dt
        self._pm = model.pin_model
        self._data = model.create_data()
        self.mixer = mixer_matrix(self.params)
        self._fext = pin.StdVec_Force()
        for _ in range(self._pm.njoints):
            self._fext.append(pin.Force.Zero())
        self._f_quad = self._fext[model.quad_joint]  # references into the vector, updated in place
        self._f_payload = self._fext[model.payload_joint]
        nq, nv = self.layout.nq, self.layout.nv
        self._iq, self._iv, self._ir = slice(0, nq), slice(nq, nq + nv), self.layout.state.rotor
        self._cable = self.layout.cable
        self.glue = Rk4Glue(self.params, self.layout, dt)
        self._bind_buffers()

    def _bind_buffers(self) -> None:
        nq, nv, ny = self.layout.nq, self.layout.nv, self.layout.state.size
        self._y_in, self._cmd, self._y_next = np.zeros(ny), np.zeros(N_ROTORS), np.zeros(ny)
        self._q, self._v, self._tau = np.zeros(nq), np.zeros(nv), np.zeros(nv)
        # one Data per RK4 stage: pin.aba leaves each stage's acceleration in its Data's ddq, a
        # live view the glue reads directly (no copy of the returned array)
        self._stage_data = [self.model.create_data() for _ in range(4)]
        self._a = [d.ddq for d in self._stage_data]
        # the stage wrench is written straight into the external-force vector pin.aba reads
        self._wrench_view = self._f_quad.vector
        self._keep = []

        def bind(fn, args, results):
            return bind_buffers(fn, args, results, self._keep)

        g = self.glue
        first_q, first_v = self._y_in[:nq], self._y_in[nq:nq + nv]
        self._sink_q, self._sink_v = np.zeros(nq), np.zeros(nv)  # stage 1's (q, v) are y's own
        self._stage = [
            bind(g.stages[0], [self._y_in, self._cmd], [self._sink_q, self._sink_v, self._tau, self._wrench_view])
        ] + [
            bind(g.stages[k], [self._y_in, self._cmd] + self._a[:k], [self._q, self._v, self._tau, self._wrench_view])
            for k in range(1, 4)
        ]
        self._first_q, self._first_v = first_q, first_v
        self._final = bind(g.final, [self._y_in, self._cmd] + self._a, [self._y_next])

    # -- forces -------------------------------------------------------------------------------
    def tension(self, y: np.ndarray) -> float:
        """Cable tension [N] in state ``y``."""
        return cable_tension(self.params, y[self._cable], y[self.layout.nq + self._cable])

    def rotor_wrench(self, thrusts: np.ndarray) -> np.ndarray:
        """Body-frame wrench (force, torque) of the rotor thrusts ``thrusts`` [N], Pinocchio order."""
        u = self.mixer @ thrusts
        return np.array([0.0, 0.0, u[0], u[1], u[2], u[3]])

    def _add_disturbance(self, q, d_quad, d_payload) -> None:
        # world-frame forces at the centres of mass, rotated into the joints' local frames
        pin.forwardKinematics(self._pm, self._data, q)
        if d_quad is not None:
            self._wrench_view[:3] += self._data.oMi[self.model.quad_joint].rotation.T @ d_quad
        if d_payload is not None:
            self._f_payload.linear = self._data.oMi[self.model.payload_joint].rotation.T @ d_payload

    # -- integration ----------------------------------------------------------------------------
    def step(self, y: np.ndarray, rotor_cmd: np.ndarray, d_quad: np.ndarray | None = None,
             d_payload: np.ndarray | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """One step of length ``dt`` (exact rotor lag, RK4 mechanics); returns y(t + dt).

        ``rotor_cmd`` [N] is held over the step; disturbances are world-frame forces [N] at the
        quad's and the payload's centres of mass, held over the step. ``out`` receives the result.
        """
        aba, pm, fext = pin.aba, self._pm, self._fext
        d1, d2, d3, d4 = self._stage_data
        q, v, tau = self._q, self._v, self._tau
        stage1, stage2, stage3, stage4 = self._stage
        disturbed = d_quad is not None or d_payload is not None
        self._y_in[:] = y
        self._cmd[:] = rotor_cmd
        stage1()
        if disturbed:
            self._add_disturbance(self._first_q, d_quad, d_payload)
        aba(pm, d1, self._first_q, self._first_v, tau, fext)
        stage2()
        if disturbed:
            self._add_disturbance(q, d_quad, d_payload)
        aba(pm, d2, q, v, tau, fext)
        stage3()
        if disturbed:
            self._add_disturbance(q, d_quad, d_payload)
        aba(pm, d3, q, v, tau, fext)
        stage4()
        if disturbed:
            self._add_disturbance(q, d_quad, d_payload)
        aba(pm, d4, q, v, tau, fext)
        self._final()
        if disturbed:
            self._f_payload.linear = np.zeros(3)
        if out is None:
            return self._y_next.copy()
        out[:] = self._y_next
        return out

    def derivative(self, y: np.ndarray, rotor_cmd: np.ndarray, d_quad=None, d_payload=None) -> np.ndarray:
        """dy/dt with the rotor lag as an ODE, in plain NumPy + ``pin.aba`` (independent of the
        CasADi glue: the high-accuracy reference integrator checks the RK4 step with it)."""
        q, v, f = y[self._iq], y[self._iv], y[self._ir]
        tau = np.zeros(self._pm.nv)
        tau[self._cable] = -self.tension(y)
        fext = pin.StdVec_Force()
        for _ in range(self._pm.njoints):
            fext.append(pin.Force.Zero())
        pin.forwardKinematics(self._pm, self._data, q)
        w = self.rotor_wrench(f)
        if d_quad is not None:
            w[:3] += self._data.oMi[self.model.quad_joint].rotation.T @ d_quad
        fext[self.model.quad_joint] = pin.Force(w)
        if d_payload is not None:
            fp = self._data.oMi[self.model.payload_joint].rotation.T @ d_payload
            fext[self.model.payload_joint] = pin.Force(np.concatenate([fp, np.zeros(3)]))
        a = pin.aba(self._pm, self._data, q, v, tau, fext)
        return np.concatenate([v, a, (np.asarray(rotor_cmd) - f) / self.params.rotor_time_constant])

    def integrate_reference(self, y0: np.ndarray, rotor_cmd: np.ndarray, duration: float,
                            d_quad=None, d_payload=None, rtol: float = 1e-11, atol: float = 1e-12,
                            t_eval: np.ndarray | None = None):
        """High-accuracy reference (``solve_ivp``, DOP853) with constant inputs; returns the solution."""
        rotor_cmd = np.asarray(rotor_cmd, dtype=float)
        return solve_ivp(
            lambda t, y: self.derivative(y, rotor_cmd, d_quad, d_payload), (0.0, duration), y0,
            method="DOP853", rtol=rtol, atol=atol, t_eval=t_eval,
        )

    # -- bookkeeping ----------------------------------------------------------------------------
    def energy(self, y: np.ndarray) -> float:
        """Total mechanical energy [J]: kinetic + gravity + cable spring (rotor state excluded)."""
        q, v = y[self._iq], y[self._iv]
        kinetic = pin.computeKineticEnergy(self._pm, self._data, q, v)
        gravity = pin.computePotentialEnergy(self._pm, self._data, q)
        stretch = max(0.0, q[self._cable] - self.params.cable_rest_length)
        return kinetic + gravity + 0.5 * self.params.cable_stiffness * stretch**2

    def payload_kinematics(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Payload position [m] and velocity [m/s] in the world frame, from Pinocchio's kinematics."""
        q, v = y[self._iq], y[self._iv]
        pin.forwardKinematics(self._pm, self._data, q, v)
        j = self.model.payload_joint
        vel = pin.getVelocity(self._pm, self._data, j, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        return self._data.oMi[j].translation.copy(), np.asarray(vel.linear).copy()

    def hover_state(self, position=(0.0, 0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
        """Equilibrium: payload hanging at the static stretch, rotors at (M+m) g / 4 each."""
        p = self.params
        y = np.zeros(self.layout.state.size)
        y[self.layout.pos] = position
        y[self.layout.yaw] = yaw
        y[self._cable] = p.static_cable_length
        y[self._ir] = p.total_mass * p.gravity / N_ROTORS
        return y


# ----------------------------------------------------------------------------------------------
# The CasADi twin of the whole plant: same forces, same step, as Functions (built once).

@dataclass(frozen=True)
class TwinPlant:
    """CasADi Functions of the plant, generated from the Pinocchio model (built once).

    With ``runtime_params`` (see :func:`build_twin_plant`), ``qdd`` takes a trailing ``pi``
    (10 x 2: quad and payload dynamic parameters) and ``ode``, ``step``, ``tension`` a trailing
    ``plant_p`` (:data:`RUNTIME_PLANT`); ``observe`` and ``payload`` are pure geometry either way.
    """

    qdd: ca.Function  # (q, v, tau, fext) -> qdd, the articulated-body algorithm
    ode: ca.Function  # (y, rotor_cmd, d_quad, d_payload) -> dy/dt (rotor lag as an ODE)
    step: ca.Function  # (y, rotor_cmd, d_quad, d_payload) -> y after one step dt (as MultibodyPlant.step)
    observe: ca.Function  # y -> observation (toolkit.state.OBS), from world-frame geometry
    tension: ca.Function  # y -> cable tension [N]
    payload: ca.Function  # y -> (payload position, payload velocity), world frame
    dt: float
    runtime_params: bool = False
    # (y[, plant_p]) -> (obs, payload position, payload velocity, tension) from one expression graph
    kinematics: ca.Function | None = None


def build_twin_plant(model: QuadPayloadModel, dt: float = 1e-3, runtime_params: bool = False) -> TwinPlant:
    """Generate the plant's CasADi Functions from ``model`` and ``robot/params.toml`` values.

    ``runtime_params=True``: the :data:`RUNTIME_PLANT` parameters (masses, cable rest length,
    stiffness, damping, rotor time constant) are a trailing input ``plant_p`` of ``ode``, ``step``
    and ``tension``, not numbers; the quad's and the payload's inertias enter the generated ABA
    as inputs built from it (their rotational inertias stay the model's).
    """
    p, lay, pm = model.params, model.layout, model.pin_model
    nq, nv, nj = lay.nq, lay.nv, pm.njoints
    y = ca.SX.sym("y", lay.state.size)
    cmd, dq, dp = ca.SX.sym("rotor_cmd", N_ROTORS), ca.SX.sym("d_quad", 3), ca.SX.sym("d_payload", 3)
    mix = ca.DM(mixer_matrix(p))
    if runtime_params:
        pp = ca.SX.sym("plant_p", RUNTIME_PLANT.size)
        bodies = (model.quad_joint, model.payload_joint)
        twin = build_twin(pm, inertia_inputs=bodies)
        pi_cols = []
        for joint, mass in zip(bodies, (pp[RUNTIME_PLANT.quad_mass], pp[RUNTIME_PLANT.payload_mass])):
            if np.any(np.asarray(pm.inertias[joint].lever) != 0):
                raise ValueError("runtime masses need the bodies' centres of mass at their joint origins")
            col = ca.SX(ca.DM(np.asarray(pm.inertias[joint].toDynamicParameters(), dtype=float)))
            col[0] = mass  # h = m c = 0: only the mass entry moves
            pi_cols.append(col)
        pi = ca.horzcat(*pi_cols)
        sp = RuntimeParams(p, pp)
        extra, extra_names = [pp], ["plant_p"]
    else:
        twin = build_twin(pm)
        sp, extra, extra_names = p, [], []

    def tension_of(qv, vv):
        return cable_tension_expr(sp, qv[lay.cable], vv[lay.cable])

    def accel(qv, vv, tau, wrench):
        # rotor wrench (body frame) on the quad's joint; disturbances rotated into local frames
        R, _ = twin.placements(qv)
        Rq = R[:, 3 * (model.quad_joint - 1):3 * model.quad_joint]
        Rp = R[:, 3 * (model.payload_joint - 1):3 * model.payload_joint]
        fext = ca.SX.zeros(6, nj - 1)
        fext[:, model.quad_joint - 1] = wrench + ca.vertcat(Rq.T @ dq, ca.DM.zeros(3))
        fext[:3, model.payload_joint - 1] = fext[:3, model.payload_joint - 1] + Rp.T @ dp
        return twin.qdd(qv, vv, tau, fext, pi) if runtime_params else twin.qdd(qv, vv, tau, fext)

    q, v, f = y[:nq], y[nq:nq + nv], y[lay.state.rotor]
    tau_now = ca.SX.zeros(nv)
    tau_now[lay.cable] = -tension_of(q, v)
    u = mix @ f
    io = ["y", "rotor_cmd", "d_quad", "d_payload"] + extra_names
    ode = ca.Function(
        "plant_ode", [y, cmd, dq, dp] + extra,
        [ca.vertcat(v, accel(q, v, tau_now, ca.vertcat(0, 0, u[0], u[1:])), (cmd - f) / sp.rotor_time_constant)],
        io, ["ydot"],
    )

    glue = Rk4Glue(p, lay, dt, runtime_params=runtime_params)
    acc = []
    for k, stage in enumerate(glue.stages):
        qs, vs, tau_s, w_s = stage(y, cmd, *acc[:k], *extra)
        acc.append(accel(qs, vs, tau_s, w_s))
    y_next = glue.final(y, cmd, *acc, *extra)
    step = ca.Function("plant_step", [y, cmd, dq, dp] + extra, [y_next], io, ["y_next"])

    # observation from world-frame geometry: positions from the placements, velocities by the
    # chain rule through them (d/dt p(q) = dp/dq v); alpha, beta, L from d = R_h - R_b
    R, pos = twin.placements(q)
    r_b = pos[:, model.quad_joint - 1]
    r_h = pos[:, model.payload_joint - 1]
    v_b = ca.jacobian(r_b, q) @ v
    v_h = ca.jacobian(r_h, q) @ v
    Rq = R[:, 3 * (model.quad_joint - 1):3 * model.quad_joint]
    obs = observation_from_geometry(r_b, v_b, Rq, ca.jtimes(ca.vec(Rq), q, v), r_h, v_h)
    observe = ca.Function("observe", [y], [obs], ["y"], ["obs"])
    tension = ca.Function("cable_tension", [y] + extra, [tension_of(q, v)], ["y"] + extra_names, ["T"])
    payload = ca.Function("payload_kinematics", [y], [r_h, v_h], ["y"], ["position", "velocity"])
    kinematics = ca.Function("kinematics", [y] + extra, [obs, r_h, v_h, tension_of(q, v)], ["y"] + extra_names,
                             ["obs", "position", "velocity", "T"])
    return TwinPlant(qdd=twin.qdd, ode=ode, step=step, observe=observe, tension=tension, payload=payload, dt=dt,
                     runtime_params=runtime_params, kinematics=kinematics)


def observation_from_geometry(r_b, v_b, R, R_dot_vec, r_h, v_h):
    """The observation (OBS layout) from world-frame quantities (CasADi expressions).

    Quad: position ``r_b``, velocity ``v_b``, rotation ``R`` (body -> world) and its time
    derivative (column-major vec). ZYX Euler angles from R; their rates from the body angular
    velocity omega^ = R^T R_dot through the inverse Euler kinematics. Payload: d = r_h - r_b,
    L = |d|, beta = asin(d_y / L), alpha = atan2(d_x, -d_z); rates from
    d_dot = L_dot eta + L alpha_dot eta_alpha + L beta_dot eta_beta (eta_alpha, eta_beta orthogonal,
    |eta_alpha| = cos beta, |eta_beta| = 1).
    """
    R_dot = ca.reshape(R_dot_vec, 3, 3)
    theta = -ca.asin(R[2, 0])
    phi = ca.atan2(R[2, 1], R[2, 2])
    psi = ca.atan2(R[1, 0], R[0, 0])
    W = R.T @ R_dot  # omega^ in the body frame
    omega = ca.vertcat(W[2, 1], W[0, 2], W[1, 0])
    euler_dot = euler_rates_from_body_rates(phi, theta, omega)
    d = r_h - r_b
    d_dot = v_h - v_b
    L = ca.norm_2(d)
    beta = ca.asin(d[1] / L)
    alpha = ca.atan2(d[0], -d[2])
    eta = d / L
    eta_a = ca.vertcat(ca.cos(alpha) * ca.cos(beta), 0, ca.sin(alpha) * ca.cos(beta))
    eta_b = ca.vertcat(-ca.sin(alpha) * ca.sin(beta), ca.cos(beta), ca.cos(alpha) * ca.sin(beta))
    L_dot = ca.dot(eta, d_dot)
    alpha_dot = ca.dot(eta_a, d_dot) / (L * ca.cos(beta) ** 2)
    beta_dot = ca.dot(eta_b, d_dot) / L
    out = ca.SX.zeros(OBS.size) if isinstance(r_b, ca.SX) else ca.MX.zeros(OBS.size)
    out[OBS.R_b] = r_b
    out[OBS.R_b_dot] = v_b
    out[OBS.euler] = ca.vertcat(phi, theta, psi)
    out[OBS.euler_dot] = euler_dot
    out[OBS.alpha] = alpha
    out[OBS.beta] = beta
    out[OBS.alpha_dot] = alpha_dot
    out[OBS.beta_dot] = beta_dot
    out[OBS.L] = L
    out[OBS.L_dot] = L_dot
    return out


def euler_rates_from_body_rates(phi, theta, omega):
    """ZYX Euler-angle rates (phi_dot, theta_dot, psi_dot) from body rates (p, q, r) [rad/s]."""
    sp, cp, ct, tt = ca.sin(phi), ca.cos(phi), ca.cos(theta), ca.tan(theta)
    p_, q_, r_ = omega[0], omega[1], omega[2]
    return ca.vertcat(
        p_ + sp * tt * q_ + cp * tt * r_,
        cp * q_ - sp * r_,
        (sp * q_ + cp * r_) / ct,
    )
