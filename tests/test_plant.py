"""Physics of the multibody plant, each against an independent computation."""

import math

import numpy as np
import pinocchio as pin
import pytest

from toolkit.model.design import DesignModel
from toolkit.model.layouts import DESIGN
from toolkit.model.robot import load_model
from toolkit.plant.forces import cable_tension
from toolkit.plant.multibody import MultibodyPlant


def test_hover_is_an_equilibrium(system, params):
    """Rotors summing to (M+m) g, cable at its static stretch: zero acceleration (<= 1e-9)."""
    y = system.plant.hover_state(position=(1.0, -2.0, 3.0), yaw=0.7)
    lay = system.model.layout
    ydot = system.plant.derivative(system.plant.create_data(), y, y[lay.state.rotor])
    assert np.abs(ydot).max() <= 1e-9
    assert system.plant.tension(y) == pytest.approx(params.payload_mass * params.gravity, rel=1e-12)


def test_rk4_step_converges_to_the_reference_integrator(vehicle, rng):
    """The buffered RK4 step (CasADi glue + pin.aba) vs DOP853 on plain pin.aba: 0.5 s of a
    swinging, stretching, disturbed motion agree to 1e-7 at 1 kHz; halving h cuts the error ~16x."""
    system = vehicle
    lay = system.model.layout
    y0 = system.plant.hover_state()
    y0[lay.alpha], y0[lay.beta] = 0.4, -0.2
    y0[lay.nq + lay.cable] = 0.05  # stays taut: RK4 order needs a smooth force
    y0[lay.nq + lay.roll] = 0.5
    cmd = np.array([1.0, 0.99, 0.98, 0.985]) * system.params.total_mass * system.params.gravity / 4  # near hover: the cable stays taut
    dq, dp = np.array([0.2, -0.1, 0.0]), np.array([0.0, 0.3, 0.1])
    ref = system.plant.integrate_reference(y0, cmd, 0.5, dq, dp).y[:, -1]
    errs = []
    for h in (1e-3, 5e-4):
        plant = MultibodyPlant(system.model, h)
        plant_data = plant.create_data()
        y = y0.copy()
        for _ in range(int(round(0.5 / h))):
            y = plant.step(plant_data, y, cmd, dq, dp)
        errs.append(np.abs(y - ref).max())
    assert errs[0] <= 1e-7
    assert errs[0] / errs[1] > 8.0


def _reduced_rigid(system, length):
    """The URDF model with the cable joint locked at ``length``: the rigid-cable multibody."""
    pm = system.model.pin_model
    qref = pin.neutral(pm)
    qref[system.model.layout.cable] = length
    red = pin.buildReducedModel(pm, [system.model.cable_joint], qref)
    return red


def test_design_model_matches_rigid_multibody(vehicle, rng):
    """Design model (paper eqs. 9-11) vs the multibody with the cable locked (rigid variant), a
    force at the quad's centre with zero torque: R_b'', alpha'', beta'' agree to 1e-6, and the
    tension formula (eq. 10) agrees with the payload's equation of motion."""
    system, params = vehicle, vehicle.params  # every vehicle of examples/robots and the bundled one
    L = params.static_cable_length
    red = _reduced_rigid(system, L)
    data = red.createData()
    iq = {name: red.idx_qs[red.getJointId(name)] for name in ("root_joint", "swing_alpha", "swing_beta", "roll", "pitch", "yaw")}
    dm = system.design
    p = DesignModel.params_vector(params, L)
    quad_j, payload_frame = red.getJointId("roll"), red.getFrameId("payload")
    worst_acc = worst_T = worst_perp = 0.0
    for _ in range(60):
        q = np.zeros(red.nq)
        v = rng.normal(0.0, 1.0, red.nv)
        q[iq["root_joint"]:iq["root_joint"] + 3] = rng.normal(size=3)
        a, b = rng.uniform(-1.2, 1.2, 2)
        q[iq["swing_alpha"]], q[iq["swing_beta"]] = a, b
        for name in ("roll", "pitch", "yaw"):
            q[iq[name]] = rng.uniform(-0.8, 0.8)
        F = rng.normal(0.0, 5.0, 3) + np.array([0, 0, 7.0])
        pin.forwardKinematics(red, data, q)
        fext = pin.StdVec_Force()
        for _ in range(red.njoints):
            fext.append(pin.Force.Zero())
        fext[quad_j] = pin.Force(np.concatenate([data.oMi[quad_j].rotation.T @ F, np.zeros(3)]))
        acc = pin.aba(red, data, q, v, np.zeros(red.nv), fext)
        x = np.zeros(DESIGN.size)
        r = iq["root_joint"]
        x[DESIGN.R_b], x[DESIGN.R_b_dot] = q[r:r + 3], v[r:r + 3]
        x[DESIGN.alpha], x[DESIGN.beta] = a, b
        x[DESIGN.alpha_dot], x[DESIGN.beta_dot] = v[iq["swing_alpha"]], v[iq["swing_beta"]]
        xdot = np.asarray(dm.f(x, F, p)).ravel()
        got = np.concatenate([acc[r:r + 3], [acc[iq["swing_alpha"]], acc[iq["swing_beta"]]]])
        want = np.concatenate([xdot[DESIGN.R_b_dot], [xdot[DESIGN.alpha_dot], xdot[DESIGN.beta_dot]]])
        worst_acc = max(worst_acc, np.abs(got - want).max())
        # payload equation of motion: m R_h'' = -T eta - m g e3
        pin.forwardKinematics(red, data, q, v, acc)
        pin.updateFramePlacements(red, data)
        acc_h = pin.getFrameClassicalAcceleration(red, data, payload_frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED).linear
        eta = np.array([math.sin(a) * math.cos(b), math.sin(b), -math.cos(a) * math.cos(b)])
        residual = params.payload_mass * (acc_h + np.array([0, 0, params.gravity]))
        T_eom = -eta @ residual
        worst_T = max(worst_T, abs(T_eom - float(dm.tension(x, F, p))))
        worst_perp = max(worst_perp, np.abs(residual + T_eom * eta).max())
    assert worst_acc <= 1e-6
    assert worst_T <= 1e-6
    assert worst_perp <= 1e-6


def test_energy_is_conserved_rotors_off_taut_whirl(params):
    """Rotors off, no cable damping, the payload whirling about the quad (taut by centripetal
    force) in free fall: 10 s of RK4 at 1 kHz keep total energy (kinetic + gravity + spring)
    within 1e-6 of the internal motion's energy (a stricter scale than the total)."""
    p = params.with_overrides({"cable.damping": 0.0})
    plant = MultibodyPlant(load_model(p), 1e-3)
    plant_data = plant.create_data()
    lay = plant.layout
    omega = 2 * math.pi  # 1 rev/s in the x-z plane
    mu = p.quad_mass * p.payload_mass / p.total_mass
    # steady stretch: k (l - L0) = mu l omega^2
    l = p.cable_stiffness * p.cable_rest_length / (p.cable_stiffness - mu * omega**2)
    y = np.zeros(lay.state.size)
    y[lay.cable] = l
    y[lay.nq + lay.alpha] = omega
    # quad velocity so that the centre of mass does not move sideways: v_b = -m/(M+m) l omega eta_alpha
    y[lay.nq + lay.pos.start] = -p.payload_mass / p.total_mass * l * omega
    internal = 0.5 * mu * (l * omega) ** 2 + 0.5 * p.cable_stiffness * (l - p.cable_rest_length) ** 2
    e0 = plant.energy(plant_data, y)
    worst = 0.0
    for _ in range(10_000):
        y = plant.step(plant_data, y, np.zeros(4))
        worst = max(worst, abs(plant.energy(plant_data, y) - e0))
        assert plant.tension(y) > 0.0
    assert worst / internal <= 1e-6
    assert worst / abs(e0) <= 1e-6


def test_slack_cable_is_ballistic_then_catches(params):
    """Payload thrown upward (and sideways) relative to a quad held by M g of thrust: while the
    cable is slack it follows p0 + v0 t - g t^2/2 e3 to 1e-6; then the cable catches it."""
    plant = MultibodyPlant(load_model(params), 1e-3)
    plant_data = plant.create_data()
    lay = plant.layout
    y = np.zeros(lay.state.size)
    y[lay.cable] = params.cable_rest_length  # exactly unstretched: no tension
    y[lay.nq + lay.cable] = -1.5  # shortening at 1.5 m/s: the payload moves up
    y[lay.nq + lay.alpha] = 0.8  # and sideways
    hold = np.full(4, params.quad_mass * params.gravity / 4)
    y[lay.state.rotor] = hold
    p0, v0 = plant.payload_kinematics(plant_data, y)
    worst, slack_steps, caught = 0.0, 0, False
    t = 0.0
    for _ in range(1500):
        y = plant.step(plant_data, y, hold)
        t += plant.dt
        ph, _ = plant.payload_kinematics(plant_data, y)
        if y[lay.cable] < params.cable_rest_length and not caught:
            slack_steps += 1
            want = p0 + v0 * t - 0.5 * params.gravity * t**2 * np.array([0, 0, 1.0])
            worst = max(worst, np.abs(ph - want).max())
            np.testing.assert_allclose(y[lay.pos], 0.0, atol=1e-9)
        elif slack_steps:
            caught = caught or plant.tension(y) > 0.0
    assert slack_steps > 200
    assert worst <= 1e-6
    assert caught


def test_linear_momentum_balance(system, params):
    """Along a closed-loop run: d/dt (M v_b + m v_h) = thrust R e3 - (M+m) g e3, to 1 % of weight."""
    from toolkit.simulation.run import run_scenario
    from toolkit.simulation.scenario import load_scenario

    sc = load_scenario("swing", ["duration_s=2.0", "initial.swing=0.4,-0.3"])
    traj = run_scenario(sc, "hover", system)
    mom = params.quad_mass * traj.quad_velocity + params.payload_mass * traj.payload_velocity
    dt = traj.t[1] - traj.t[0]
    dmom = (mom[2:] - mom[:-2]) / (2 * dt)
    f = traj.rotor_thrust.sum(axis=1)
    e = traj.quad_euler
    # body z axis of R = Rz(psi) Ry(theta) Rx(phi)
    z_axis = np.stack([
        np.cos(e[:, 2]) * np.sin(e[:, 1]) * np.cos(e[:, 0]) + np.sin(e[:, 2]) * np.sin(e[:, 0]),
        np.sin(e[:, 2]) * np.sin(e[:, 1]) * np.cos(e[:, 0]) - np.cos(e[:, 2]) * np.sin(e[:, 0]),
        np.cos(e[:, 1]) * np.cos(e[:, 0]),
    ], axis=1)
    net = f[:, None] * z_axis - np.array([0, 0, params.total_mass * params.gravity])
    weight = params.total_mass * params.gravity
    assert np.abs(dmom - net[1:-1]).max() <= 0.01 * weight
    assert np.abs(traj.alpha).max() > 0.3  # the payload really swung


def test_cable_tension_law(params):
    L0, k, c = params.cable_rest_length, params.cable_stiffness, params.cable_damping
    assert cable_tension(params, L0 - 0.01, 5.0) == 0.0  # slack
    assert cable_tension(params, L0 + 0.01, 0.0) == pytest.approx(k * 0.01)
    assert cable_tension(params, L0 + 0.001, -10.0) == 0.0  # a cable cannot push
    assert cable_tension(params, L0 + 0.01, 0.5) == pytest.approx(k * 0.01 + c * 0.5)


def test_runtime_parameter_twin_matches_the_pin_plant_of_those_parameters(system, params, rng):
    """The twin with runtime plant parameters (masses, cable rest length, stiffness, damping,
    rotor lag) evaluated at perturbed values vs the pin.aba plant built for those values: step,
    derivative and tension agree to 1e-9 at seeded states (one Function, many plants)."""
    from tests.test_model import random_state
    from toolkit.plant.forces import RUNTIME_PLANT, runtime_plant_vector
    from toolkit.plant.twin import build_twin_plant

    twin = build_twin_plant(system.model, system.plant.dt, runtime_params=True)
    assert [twin.step.name_in(i) for i in range(5)] == ["y", "rotor_cmd", "d_quad", "d_payload", "plant_p"]
    lay = system.model.layout
    worst = 0.0
    for _ in range(8):
        p = params.with_overrides({
            "quad.mass": rng.uniform(0.5, 1.0), "payload.mass": rng.uniform(0.03, 0.2),
            "cable.rest_length": rng.uniform(0.6, 1.1), "cable.stiffness": rng.uniform(200, 1500),
            "cable.damping": rng.uniform(0.0, 3.0), "rotor.time_constant": rng.uniform(0.01, 0.05)})
        plant = MultibodyPlant(load_model(p), system.plant.dt)
        plant_data = plant.create_data()
        pp = runtime_plant_vector(p)
        assert pp[RUNTIME_PLANT.payload_mass] == p.payload_mass
        for _ in range(5):
            y = random_state(rng, lay)
            y[lay.cable] = p.cable_rest_length + rng.uniform(-0.05, 0.1)  # slack and taut
            cmd, dq, dp = rng.uniform(0.0, 4.5, 4), rng.normal(size=3), rng.normal(size=3)
            worst = max(
                worst,
                np.abs(np.asarray(twin.step(y, cmd, dq, dp, pp)).ravel() - plant.step(plant_data, y, cmd, dq, dp)).max(),
                np.abs(np.asarray(twin.ode(y, cmd, dq, dp, pp)).ravel() - plant.derivative(plant_data, y, cmd, dq, dp)).max(),
                abs(float(twin.tension(y, pp)) - plant.tension(y)),
            )
    assert worst <= 1e-9


def test_runtime_params_refuse_derived_values(params):
    """The symbolic view offers the fields only: a derived value (M + m) would mix numbers and symbols."""
    import casadi as ca

    from toolkit.plant.forces import RUNTIME_PLANT, RuntimeParams

    view = RuntimeParams(params, ca.SX.sym("p", RUNTIME_PLANT.size))
    assert isinstance(view.cable_stiffness, ca.SX) and view.arm_length == params.arm_length
    with pytest.raises(AttributeError, match="fields only"):
        view.total_mass


def test_two_workspaces_on_one_plant_do_not_interfere(system):
    """Model/Data split: steps of two states interleaved on one plant, each with its own
    PlantData, equal each state stepped alone (the plant itself holds nothing mutable)."""
    plant, lay = system.plant, system.model.layout
    ya, yb = plant.hover_state(), plant.hover_state(position=(1.0, 2.0, 3.0))
    ya[lay.alpha], yb[lay.beta] = 0.3, -0.2
    cmd = ya[lay.state.rotor] * 1.05
    alone = []
    for y0 in (ya, yb):
        data, y = plant.create_data(), y0.copy()
        for _ in range(50):
            y = plant.step(data, y, cmd, np.array([0.1, 0.0, 0.0]), None)
        alone.append(y)
    da, db, a, b = plant.create_data(), plant.create_data(), ya.copy(), yb.copy()
    for _ in range(50):
        a = plant.step(da, a, cmd, np.array([0.1, 0.0, 0.0]), None)
        b = plant.step(db, b, cmd, np.array([0.1, 0.0, 0.0]), None)
    assert np.array_equal(a, alone[0]) and np.array_equal(b, alone[1])


def _victims(sizes, count: int = 16) -> list[np.ndarray]:
    """Arrays of the given sizes, allocated now: NumPy hands them any block of their size that
    was freed before (its small-allocation cache), so a step writing through a pointer into freed
    memory overwrites one of them."""
    return [np.full(n, -7.25) for n in sizes for _ in range(count)]


def test_a_step_writes_only_into_memory_its_workspace_owns(system):
    """The glue's CasADi calls write through raw pointers bound at construction: every array they
    point into must live as long as the workspace. (Found: stage 1's (q, v) sinks were locals of
    the constructor, freed at its end, and every step overwrote the next NumPy arrays of their size.)"""
    plant, lay = system.plant, system.model.layout
    data = plant.create_data()
    y = plant.hover_state()
    y[lay.alpha], y[lay.state.v][0] = 0.3, 0.5
    cmd = y[lay.state.rotor] * 1.05
    sizes = sorted({lay.nq, lay.nv, lay.state.size, 3, 4, 6})
    victims = _victims(sizes)
    for k in range(20):  # plain, pushed and in wind: each path's stage Functions
        y = plant.step(data, y, cmd, np.array([0.3, 0.0, 0.0]) if k % 3 == 1 else None, None,
                       wind=np.array([2.0, 0.0, 0.0]) if k % 3 == 2 else None)
    intact = [bool(np.all(v == -7.25)) for v in victims]
    assert all(intact), f"{intact.count(False)} arrays allocated after the workspace were overwritten by a step"


def test_bound_buffers_keep_their_arrays_alive():
    """toolkit.buffers.bind keeps every bound array with the buffer: arrays the caller drops are
    not freed under the call (the call's result still lands in the array it was bound to)."""
    import casadi as ca

    from toolkit.buffers import bind

    x = ca.SX.sym("x", 9)
    fn = ca.Function("f", [x], [2 * x, x + 1])
    keep: list = []
    call = bind(fn, [np.arange(9.0)], [np.zeros(9), np.zeros(9)], keep)  # the caller keeps no array
    victims = _victims([9], 64)
    call()
    assert all(np.all(v == -7.25) for v in victims)
    _, (arg,), (twice, plus_one) = keep[0]
    assert np.array_equal(twice, 2 * arg) and np.array_equal(plus_one, arg + 1)
