"""URDF -> Pinocchio model, the CasADi twin and the observation map."""

import numpy as np
import pinocchio as pin
import pytest

from robot import URDF_PATH
from toolkit.errors import QuadloadError
from toolkit.model.aba import build_twin
from toolkit.model.kinematics import DESIGN_FROM_OBS, design_from_obs
from toolkit.model.layouts import OBS
from toolkit.model.robot import load_model
from toolkit.plant.multibody import MultibodyPlant


def random_state(rng, lay, n_rotor=True):
    y = np.zeros(lay.state.size)
    y[: lay.nq] = rng.uniform(-1.0, 1.0, lay.nq)
    y[lay.alpha], y[lay.beta] = rng.uniform(-1.2, 1.2, 2)
    y[lay.cable] = rng.uniform(0.3, 1.5)
    y[lay.pitch] = rng.uniform(-1.2, 1.2)
    y[lay.nq: lay.nq + lay.nv] = rng.normal(0.0, 1.0, lay.nv)
    y[lay.state.rotor] = rng.uniform(0.0, 4.5, 4)
    return y


def test_layout_is_the_papers_coordinates(system):
    lay = system.model.layout
    pm = system.model.pin_model
    assert pm.nq == pm.nv == 9
    assert {pm.names[j] for j in range(1, pm.njoints)} == {"root_joint", "swing_alpha", "swing_beta", "cable", "yaw", "pitch", "roll"}
    assert sorted([lay.pos.start, lay.pos.start + 1, lay.pos.start + 2, lay.alpha, lay.beta, lay.cable, lay.roll, lay.pitch, lay.yaw]) == list(range(9))


def test_urdf_masses_match_params(system, params):
    pm = system.model.pin_model
    assert pm.inertias[system.model.quad_joint].mass == pytest.approx(params.quad_mass, rel=1e-12)
    assert pm.inertias[system.model.payload_joint].mass == pytest.approx(params.payload_mass, rel=1e-12)
    total = sum(pm.inertias[j].mass for j in range(pm.njoints))
    assert total == pytest.approx(params.total_mass, rel=1e-12)


def test_overrides_reach_the_model(params):
    p = params.with_overrides({"payload.mass": 0.12, "quad.inertia_zz": 0.02})
    m = load_model(p)
    assert m.pin_model.inertias[m.payload_joint].mass == pytest.approx(0.12)
    assert m.pin_model.inertias[m.quad_joint].inertia[2, 2] == pytest.approx(0.02)


def test_urdf_edited_without_params_is_an_error(tmp_path):
    text = URDF_PATH.read_text().replace('<mass value="0.08"/>', '<mass value="0.09"/>')
    bad = tmp_path / "bad.urdf"
    bad.write_text(text)
    with pytest.raises(QuadloadError, match="payload.mass = 0.09 but params.toml says 0.08"):
        load_model(urdf_path=bad)


def test_missing_and_malformed_urdf(tmp_path):
    with pytest.raises(QuadloadError, match="not found"):
        load_model(urdf_path=tmp_path / "nope.urdf")
    bad = tmp_path / "broken.urdf"
    bad.write_text("<robot name='x'><link name='a'>")
    with pytest.raises(QuadloadError, match="could not be parsed"):
        load_model(urdf_path=bad)
    wrong = tmp_path / "wrong.urdf"
    wrong.write_text(URDF_PATH.read_text().replace('name="cable" type="prismatic"', 'name="cable" type="revolute"'))
    with pytest.raises(QuadloadError, match="joint 'cable'"):
        load_model(urdf_path=wrong)


def random_dynamics_inputs(rng, pm, cable_index: int):
    """Seeded (q, v, tau, fext as a 6 x (njoints-1) matrix, and as Pinocchio forces) for ABA checks."""
    q = rng.uniform(-1.2, 1.2, pm.nq)
    q[cable_index] = rng.uniform(0.2, 1.5)
    v, tau = rng.normal(size=pm.nv), rng.normal(size=pm.nv)
    F = rng.normal(size=(6, pm.njoints - 1))
    fext = pin.StdVec_Force()
    fext.append(pin.Force.Zero())
    for j in range(1, pm.njoints):
        fext.append(pin.Force(F[:, j - 1]))
    return q, v, tau, F, fext


def test_twin_matches_pinocchio_aba(vehicle, rng):
    """qdd = f(q, v, tau, fext) of the generated twin vs pin.aba at 60 seeded states: <= 1e-9."""
    pm = vehicle.model.pin_model
    data = pm.createData()
    twin = build_twin(pm)
    worst = 0.0
    for _ in range(60):
        q, v, tau, F, fext = random_dynamics_inputs(rng, pm, vehicle.model.layout.cable)
        ref = pin.aba(pm, data, q, v, tau, fext)
        got = np.asarray(twin.qdd(q, v, tau, F)).ravel()
        worst = max(worst, np.abs(ref - got).max())
    assert worst <= 1e-9


def test_twin_plant_step_matches_pin_plant(vehicle, rng):
    lay = vehicle.model.layout
    worst = 0.0
    for _ in range(50):
        y = random_state(rng, lay)
        cmd = rng.uniform(0.0, vehicle.params.thrust_max, 4)
        dq, dp = rng.normal(size=3), rng.normal(size=3)
        a = vehicle.plant.step(vehicle.plant.create_data(), y, cmd, dq, dp)
        b = np.asarray(vehicle.twin.step(y, cmd, dq, dp)).ravel()
        c = vehicle.plant.derivative(vehicle.plant.create_data(), y, cmd, dq, dp)
        d = np.asarray(vehicle.twin.ode(y, cmd, dq, dp)).ravel()
        worst = max(worst, np.abs(a - b).max(), np.abs(c - d).max())
    assert worst <= 1e-9


def test_observation_from_geometry(vehicle, rng):
    """The observation map works from world-frame positions; on this tree it must equal the joints,
    and the payload position must equal Pinocchio's forward kinematics."""
    lay = vehicle.model.layout
    for _ in range(30):
        y = random_state(rng, lay)
        y[lay.alpha], y[lay.beta] = rng.uniform(-1.4, 1.4, 2)
        obs = np.asarray(vehicle.twin.observe(y)).ravel()
        v = y[lay.nq:]
        np.testing.assert_allclose(obs[OBS.R_b], y[lay.pos], atol=1e-12)
        np.testing.assert_allclose(obs[OBS.R_b_dot], v[lay.pos], atol=1e-12)
        np.testing.assert_allclose(obs[OBS.euler], y[lay.euler], atol=1e-10)
        np.testing.assert_allclose(obs[OBS.euler_dot], v[lay.euler], atol=1e-9)
        for name in ("alpha", "beta"):
            assert obs[getattr(OBS, name)] == pytest.approx(y[getattr(lay, name)], abs=1e-10)
            assert obs[getattr(OBS, name + "_dot")] == pytest.approx(v[getattr(lay, name)], abs=1e-9)
        assert obs[OBS.L] == pytest.approx(y[lay.cable], abs=1e-12)
        assert obs[OBS.L_dot] == pytest.approx(v[lay.cable], abs=1e-10)
        ph, vh = vehicle.plant.payload_kinematics(vehicle.plant.create_data(), y)
        p2, v2 = vehicle.twin.payload(y)
        np.testing.assert_allclose(np.asarray(p2).ravel(), ph, atol=1e-12)
        np.testing.assert_allclose(np.asarray(v2).ravel(), vh, atol=1e-12)
        d = ph - y[lay.pos]
        a, b = y[lay.alpha], y[lay.beta]
        eta = np.array([np.sin(a) * np.cos(b), np.sin(b), -np.cos(a) * np.cos(b)])
        np.testing.assert_allclose(d, y[lay.cable] * eta, atol=1e-12)  # the paper's eta (eq. 7)


def test_payload_point_mass_regularisation_is_small(params):
    """The regularising payload inertia (1e-12 kg m^2) changes accelerations by < 1e-8 relative."""
    plants = [MultibodyPlant(load_model(p)) for p in (params, params.with_overrides({"payload.inertia": 1e-16}))]
    lay = plants[0].layout
    rng = np.random.default_rng(3)
    for _ in range(10):
        y = random_state(rng, lay)
        a0, a1 = (pl.derivative(pl.create_data(), y, np.zeros(4))[lay.nq:lay.nq + lay.nv] for pl in plants)
        np.testing.assert_allclose(a0, a1, rtol=1e-8, atol=1e-10)


def _random_inertia(rng) -> pin.Inertia:
    """A physically consistent body: mass, centre of mass off the origin, rotated principal axes."""
    R = pin.exp3(rng.normal(size=3))
    principal = rng.uniform(0.5, 1.5, 3) * 1e-2
    return pin.Inertia(rng.uniform(0.05, 2.0), rng.normal(0.0, 0.05, 3), R @ np.diag(principal) @ R.T)


def test_twin_with_inertia_inputs_matches_pinocchio(system, rng):
    """qdd(q, v, tau, fext, pi) with the quad's and the payload's inertias as inputs (Pinocchio's
    dynamic parameters) vs pin.aba on a model carrying those inertias, 40 seeded states and bodies:
    <= 1e-9; one generated Function serves every body."""
    pm0 = system.model.pin_model
    bodies = (system.model.quad_joint, system.model.payload_joint)
    twin = build_twin(pm0, inertia_inputs=bodies)
    worst = 0.0
    for _ in range(40):
        pm = pin.Model(pm0)
        inertias = [_random_inertia(rng) for _ in bodies]
        for j, inertia in zip(bodies, inertias):
            pm.inertias[j] = inertia
        pi = np.column_stack([inertia.toDynamicParameters() for inertia in inertias])
        q, v, tau, F, fext = random_dynamics_inputs(rng, pm, system.model.layout.cable)
        ref = pin.aba(pm, pm.createData(), q, v, tau, fext)
        got = np.asarray(twin.qdd(q, v, tau, F, pi)).ravel()
        worst = max(worst, np.abs(ref - got).max())
    assert worst <= 1e-9
    with pytest.raises(QuadloadError, match="inertia_inputs"):
        build_twin(pm0, inertia_inputs=(0,))


def test_design_from_obs_index_is_design_from_obs(rng):
    """The NMPC's per-step copy (one index array) gives what design_from_obs gives, for one
    observation vector."""
    for _ in range(5):
        obs = rng.normal(size=OBS.size)
        assert np.array_equal(np.take(obs, DESIGN_FROM_OBS), design_from_obs(obs))
