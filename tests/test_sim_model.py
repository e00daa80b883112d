"""The MuJoCo scene: agreement with the URDF, holding and tracking, contact forces, the seeded block."""

import mujoco
import numpy as np
import placo
import pytest

from teleserver.haptics.calibration import load_profile
from teleserver.robot import inspire_hand
from teleserver.robot.robot import FINGERTIP_SITES, HOME, ROBOT, full_joint_positions, joint_limits
from teleserver.robot.urdf import packaged_urdf_path
from teleserver.sim.physics import MujocoSim, motor_values_from_sim
from teleserver.sim.scene import BlockSampling, BlockSpec, SceneConfig, build_model


@pytest.fixture(scope="module")
def placo_robot():
    return placo.RobotWrapper(str(packaged_urdf_path()), placo.Flags.ignore_collisions)


def test_mujoco_and_urdf_agree_on_flange_and_fingertips(placo_robot, rng):
    model, _ = build_model(SceneConfig(), seed=0)
    data = mujoco.MjData(model)
    lim = joint_limits()
    for _ in range(30):
        q = rng.uniform(np.maximum(lim.lower, -np.pi), np.minimum(lim.upper, np.pi))
        full = full_joint_positions(q)
        for name, v in full.items():
            data.qpos[model.jnt_qposadr[model.joint(name).id]] = v
            placo_robot.set_joint(name, v)
        mujoco.mj_kinematics(model, data)
        placo_robot.update_kinematics()
        T = np.asarray(placo_robot.get_T_world_frame("link_eef"))
        b = model.body("link_eef").id
        assert np.linalg.norm(data.xpos[b] - T[:3, 3]) < 1e-3
        np.testing.assert_allclose(data.xmat[b].reshape(3, 3), T[:3, :3], atol=1e-3)
        for site in FINGERTIP_SITES:
            p = np.asarray(placo_robot.get_T_world_frame(site))[:3, 3]
            assert np.linalg.norm(data.site_xpos[model.site(site).id] - p) < 1e-3, site


def test_mujoco_masses_are_the_description_masses():
    model, _ = build_model(SceneConfig(), seed=0)
    for link in ROBOT.links:
        assert model.body_mass[model.body(link.name).id] == pytest.approx(link.mass, abs=1e-9), link.name


def test_arm_holds_home_under_gravity():
    sim = MujocoSim(SceneConfig(), seed=0)
    start = sim.body_transform("link_eef")[:3, 3]
    tips = np.array([sim.site_position(s) for s in FINGERTIP_SITES])
    sim.step(int(2.0 / sim.timestep))
    assert np.linalg.norm(sim.body_transform("link_eef")[:3, 3] - start) < 1e-3
    assert np.abs(np.array([sim.site_position(s) for s in FINGERTIP_SITES]) - tips).max() < 1e-3


@pytest.mark.parametrize("joint", range(7))
def test_arm_tracks_a_joint_step(joint):
    sim = MujocoSim(SceneConfig(), seed=0)
    target = HOME.copy()
    target[joint] += 0.2
    sim.set_target(target)
    peak = 0.0
    for _ in range(100):  # 1 s
        sim.step(5)
        peak = max(peak, sim.joint_positions()[joint] - HOME[joint])
    q = sim.joint_positions()
    assert abs(q[joint] - target[joint]) < 0.004  # 2 % of the step
    assert peak < 0.2 * 1.15  # overshoot below 15 %
    others = np.delete(np.arange(7), joint)
    assert np.abs(q[others] - HOME[others]).max() < 0.01


def test_hand_follows_targets_with_its_couplings():
    sim = MujocoSim(SceneConfig(), seed=0)
    target = HOME.copy()
    target[7:] = [1.0, 0.4, 1.2, 0.8, 0.4, 1.4]
    sim.set_target(target)
    sim.step(int(1.5 / sim.timestep))
    q = sim.joint_positions()
    np.testing.assert_allclose(q[7:], target[7:], atol=0.02)
    d, m = sim.data, sim.model
    for f in ("index", "middle", "ring", "pinky"):
        prox = d.qpos[m.jnt_qposadr[m.joint(f"{f}_proximal_joint").id]]
        inter = d.qpos[m.jnt_qposadr[m.joint(f"{f}_intermediate_joint").id]]
        assert inter == pytest.approx(1.06399 * prox - 0.04545, abs=0.01)


def test_hand_servos_slew_at_their_rated_speed():
    sim = MujocoSim(SceneConfig(), seed=0)
    target = HOME.copy()
    target[9] = 1.47  # index fully closed from open: the stroke takes ~0.8 s
    sim.set_target(target)
    sim.step(int(0.4 / sim.timestep))
    assert 0.3 * 1.47 < sim.joint_positions()[9] < 0.6 * 1.47
    sim.step(int(0.8 / sim.timestep))
    assert sim.joint_positions()[9] == pytest.approx(1.47, abs=0.03)


def _pinch_block(seed: int = 0, model: mujoco.MjModel | None = None) -> MujocoSim:
    """A 30 mm block floating (no gravity) between the thumb and the index/middle fingers; then close the hand."""
    sim = MujocoSim(SceneConfig(block=BlockSampling(half_size=(0.015, 0.015))), seed, model=model)
    sim.model.opt.gravity[:] = 0
    target = HOME.copy()
    target[7] = inspire_hand.THUMB_YAW_RANGE[1]  # oppose the thumb first
    sim.set_target(target)
    sim.step(int(1.2 / sim.timestep))
    center = (sim.body_transform("hand_base") @ np.array([-0.019, 0.075, 0.137, 1.0]))[:3]
    adr = sim.model.jnt_qposadr[sim.model.joint("block_free").id]
    sim.data.qpos[adr:adr + 7] = [*center, 1, 0, 0, 0]
    sim.data.qvel[sim.model.jnt_dofadr[sim.model.joint("block_free").id]:][:6] = 0
    mujoco.mj_forward(sim.model, sim.data)
    assert np.all(sim.contact_forces() == 0)
    target[8:] = [0.6, 1.2, 1.2, 1.2, 1.2]
    sim.set_target(target)
    sim.step(int(1.5 / sim.timestep))
    return sim


def test_closing_on_the_block_loads_only_the_touching_fingertips():
    sim = _pinch_block()
    f = dict(zip(inspire_hand.FINGERS, sim.contact_forces()))
    for touching in ("thumb", "index", "middle"):
        assert f[touching] > 0.3, f
    for free in ("ring", "pinky"):
        assert f[free] < 0.01, f
    # The squeezed block stays put: the grasp balances.
    assert np.linalg.norm(sim.data.qvel[:3]) < 0.01


def test_simulated_motor_values_reproduce_contact_forces_through_the_calibration():
    profile = load_profile("sim_inspire")
    sim = _pinch_block()
    motor = motor_values_from_sim(sim, profile)
    assert np.all((motor >= 0) & (motor <= 1000)) and np.all(motor == np.round(motor))
    forces = profile.to_newtons(motor[list(inspire_hand.FORCE_DOF)])
    resolution = profile.coefficients[:, 2]  # N per count of this linear profile
    assert np.all(np.abs(forces - sim.contact_forces()) <= resolution + 1e-9)


def test_block_pose_and_size_come_from_the_seed():
    ranges = BlockSampling()
    specs = [BlockSpec.sample(s, ranges) for s in range(20)]
    assert BlockSpec.sample(7, ranges) == specs[7]
    assert len({(b.x, b.y) for b in specs}) == 20
    for b in specs:
        assert ranges.x[0] <= b.x <= ranges.x[1] and ranges.y[0] <= b.y <= ranges.y[1]
        assert ranges.half_size[0] <= b.half_size <= ranges.half_size[1]
    sim = MujocoSim(SceneConfig(), seed=7)
    g = sim.model.geom("block").id
    np.testing.assert_allclose(sim.model.geom_size[g], [specs[7].half_size] * 3)
    sim.step(250)  # the block settles on the table where the seed put it
    p = sim.object_poses()["block"].position
    np.testing.assert_allclose(p, [specs[7].x, specs[7].y, specs[7].half_size], atol=2e-3)


def test_scene_config_rejects_nonsense():
    with pytest.raises(ValueError, match="timestep"):
        SceneConfig(timestep=0.05)
    with pytest.raises(ValueError, match="half_size"):
        BlockSampling(half_size=(0.03, 0.02))
    with pytest.raises(ValueError, match="hand_speed"):
        MujocoSim(SceneConfig(), 0, hand_speed=0)


def test_physics_refuses_non_finite_targets():
    sim = MujocoSim(SceneConfig(), seed=0)
    bad = HOME.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        sim.set_target(bad)
    with pytest.raises(ValueError, match="finite"):
        sim.set_target(HOME[:12])
    sim.step(250)
    np.testing.assert_allclose(sim.joint_positions(), HOME, atol=1e-3)


def test_contact_forces_agree_with_mujocos_touch_sensors():
    """An independent MuJoCo mechanism: touch sensors (normal force of the contacts inside a site volume) on
    capsules a little larger than each distal phalanx must read what contact_forces() attributes to it."""
    import xml.etree.ElementTree as ET

    from teleserver.sim.physics import FINGERTIP_BODIES
    from teleserver.sim.scene import scene_xml

    config = SceneConfig(block=BlockSampling(half_size=(0.015, 0.015)))
    root = ET.fromstring(scene_xml(config, BlockSpec.sample(0, config.block)))
    sensor = ET.SubElement(root, "sensor")
    for body in FINGERTIP_BODIES:
        el = root.find(f".//body[@name='{body}']")
        geom = el.find("geom")
        r = float(geom.get("size")) + 0.002  # contact points lie within ~penetration of the surface
        ET.SubElement(el, "site", name=f"{body}_touch", type="capsule", fromto=geom.get("fromto"), size=str(r))
        ET.SubElement(sensor, "touch", name=f"{body}_touch", site=f"{body}_touch")
    model = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    sim = _pinch_block(model=model)
    mujoco.mj_forward(sim.model, sim.data)
    touch = np.array([sim.data.sensor(f"{b}_touch").data[0] for b in FINGERTIP_BODIES])
    forces = sim.contact_forces()
    assert forces[:3].min() > 0.3
    np.testing.assert_allclose(forces, touch, rtol=0.02, atol=0.02)
