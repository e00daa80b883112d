"""The robot description: published kinematics, the emitted URDF (through placo), and the packaged file."""

import xml.etree.ElementTree as ET

import numpy as np
import placo
import pytest

from teleserver.robot import inspire_hand
from teleserver.robot.kinematics import link_poses, site_positions, xarm7_dh_flange
from teleserver.robot.robot import (ARM_JOINT_NAMES, FINGERTIP_SITES, HOME, JOINT_NAMES, ROBOT,
                                    full_joint_positions, joint_limits)
from teleserver.robot.spec import Joint, Link, RobotDescription
from teleserver.robot.transforms import matrix_to_rpy
from teleserver.robot.urdf import format_number, packaged_urdf_path, to_urdf


@pytest.fixture(scope="module")
def placo_robot() -> placo.RobotWrapper:
    return placo.RobotWrapper(str(packaged_urdf_path()), placo.Flags.ignore_collisions)


def placo_frame(robot: placo.RobotWrapper, q13: np.ndarray, frame: str) -> np.ndarray:
    for name, v in full_joint_positions(q13).items():
        robot.set_joint(name, v)
    robot.update_kinematics()
    return np.asarray(robot.get_T_world_frame(frame))


TAU = 2 * np.pi
# shared/reference/hardware.md, xArm7 table: (xyz, rpy, lower, upper, effort, velocity), current joint-4 type.
PUBLISHED_XARM7 = (
    ((0, 0, 0.267), (0, 0, 0), -TAU, TAU, 50, 3.14),
    ((0, 0, 0), (-1.5708, 0, 0), -2.059, 2.0944, 50, 3.14),
    ((0, -0.293, 0), (1.5708, 0, 0), -TAU, TAU, 30, 3.14),
    ((0.0525, 0, 0), (1.5708, 0, 0), -0.19198, 3.927, 30, 3.14),
    ((0.0775, -0.3425, 0), (1.5708, 0, 0), -TAU, TAU, 30, 3.14),
    ((0, 0, 0), (1.5708, 0, 0), -1.69297, np.pi, 20, 3.14),
    ((0.076, 0.097, 0), (-1.5708, 0, 0), -TAU, TAU, 20, 3.14),
)
PUBLISHED_MASSES = (0.886, 2.382, 1.869, 1.638, 1.727, 1.320, 1.325, 0.170)  # base, link1..7 [kg]


def random_q(rng: np.random.Generator) -> np.ndarray:
    lim = joint_limits()
    lo, hi = np.maximum(lim.lower, -np.pi), np.minimum(lim.upper, np.pi)
    return rng.uniform(lo, hi)


def test_flange_at_zero_matches_published_pose(placo_robot):
    # xArm7 at q = 0: TCP at (206, 0, 120.5) mm, roll 180 deg, pitch 0, yaw 0 (vendor DH).
    T = placo_frame(placo_robot, np.zeros(13), "link_eef")
    np.testing.assert_allclose(T[:3, 3], [0.206, 0.0, 0.1205], atol=1e-3)
    np.testing.assert_allclose(T[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-3)
    np.testing.assert_allclose(T, xarm7_dh_flange(np.zeros(7)), atol=1e-3)


def test_flange_at_home_matches_dh(placo_robot):
    T = placo_frame(placo_robot, HOME, "link_eef")
    T_dh = xarm7_dh_flange(HOME[:7])
    assert np.linalg.norm(T[:3, 3] - T_dh[:3, 3]) < 1e-3
    np.testing.assert_allclose(T[:3, :3], T_dh[:3, :3], atol=1e-3)
    # Home puts the flange 0.4 m forward and 0.4 m up, pointing down.
    np.testing.assert_allclose(T[:3, 3], [0.4, 0.0, 0.4], atol=2e-3)
    assert T[2, 2] < -0.99


def test_urdf_matches_dh_and_description_at_random_configurations(placo_robot, rng):
    for _ in range(25):
        q = random_q(rng)
        T = placo_frame(placo_robot, q, "link_eef")
        assert np.linalg.norm(T[:3, 3] - xarm7_dh_flange(q[:7])[:3, 3]) < 1e-3
        sites = site_positions(ROBOT, full_joint_positions(q))
        for name in FINGERTIP_SITES:
            p = placo_frame(placo_robot, q, name)[:3, 3]
            assert np.linalg.norm(p - sites[name]) < 1e-6


def test_packaged_urdf_is_the_generated_one():
    assert packaged_urdf_path().read_text() == to_urdf(ROBOT), "regenerate with `teleserver urdf -o <packaged path>`"


def test_number_text_does_not_depend_on_the_last_bits():
    # What differs between CPUs (BLAS kernels, FMA): noise around an exact zero, last-ulp differences, the sign of 0.
    same = [
        (-2.76e-19, -3.22e-19, 2.38e-19, 1.66e-22, -0.0, 0.0, 0),
        (0.1 + 0.2, 0.3, np.nextafter(0.3, 1.0), np.nextafter(0.3, 0.0)),
        (1.0, 1.0 + 2.2e-16, 1.0 - 1.1e-16, np.float64(1.0), np.float32(1.0)),
        (0.020354033, 0.020354033 * (1 + 4e-16), 0.020354033 * (1 - 4e-16)),
        (3.93018519e-06, 3.93018519e-06 + 3e-21),
        (np.pi / 2, np.nextafter(np.pi / 2, 0.0)),
        # An exact tie at the 9th digit (the description's short decimals make these): must not round both ways.
        (0.002436240625, np.nextafter(0.002436240625, 1.0), np.nextafter(0.002436240625, 0.0), 0.0024362406250000004),
        (1.0000000005, np.nextafter(1.0000000005, 2.0), np.nextafter(1.0000000005, 0.0)),
    ]
    for group in same:
        texts = {format_number(v) for v in group}
        assert len(texts) == 1, (group, texts)
    assert format_number(-0.0) == format_number(-1e-19) == format_number(0.0) == "0"
    assert format_number(0.1 + 0.2) == "0.3" and format_number(np.pi / 2) == "1.57079633"
    assert format_number(0.002436240625) == "0.00243624062" and format_number(1.0000000005) == "1"  # half to even
    assert format_number(-1.67700179e-09) == "-1.677e-09"  # absolute resolution 1e-12
    assert format_number(1e-12) == "1e-12" and format_number(3.61e-07) == "3.61e-07"
    assert format_number(1234567891234.5) == "1.23456789e+12" and format_number(-50) == "-50"
    with pytest.raises(ValueError, match="non-finite"):
        format_number(float("nan"))


def test_every_number_in_the_packaged_urdf_is_already_rounded():
    # Each number is a fixed point of the formatter (reading the file back and writing it gives the same text).
    root = ET.parse(packaged_urdf_path()).getroot()
    numeric = {"xyz", "rpy", "value", "ixx", "ixy", "ixz", "iyy", "iyz", "izz", "size", "radius", "length", "rgba",
               "lower", "upper", "effort", "velocity", "damping", "friction", "multiplier", "offset"}
    checked = 0
    for el in root.iter():
        for key, text in el.attrib.items():
            if key in numeric:
                for t in text.split():
                    assert format_number(float(t)) == t and t != "-0", (el.tag, key, text)
                    checked += 1
    assert checked > 1000


def test_urdf_and_mjcf_text_survive_last_bit_noise_in_the_description(monkeypatch):
    """The same description computed on another CPU (inertias, COMs off in their last bits, +-1e-19 where the
    exact value is 0) gives the same URDF and MJCF text."""
    from teleserver.robot.mjcf import PositionGains, add_robot
    from teleserver.robot.spec import Inertial

    def mjcf_text() -> str:
        root = ET.Element("mujoco")
        add_robot(root, ROBOT, {n: PositionGains(100.0, 10.0) for n in ARM_JOINT_NAMES})
        return ET.tostring(root, encoding="unicode")

    urdf, mjcf = to_urdf(ROBOT), mjcf_text()
    exact = Link.inertial
    noise = np.random.default_rng(7)

    def noisy(self):
        i = exact(self)
        if i is None:
            return None
        scale = np.abs(i.inertia).max()
        d = noise.uniform(-4e-16, 4e-16, (3, 3)) * scale
        return Inertial(i.mass, np.asarray(i.com) * (1 + noise.uniform(-4e-16, 4e-16, 3)), i.inertia + (d + d.T) / 2)

    monkeypatch.setattr(Link, "inertial", noisy)
    assert to_urdf(ROBOT) == urdf
    assert mjcf_text() == mjcf


def test_urdf_names_limits_and_couplings():
    root = ET.fromstring(to_urdf(ROBOT))
    joints = {j.get("name"): j for j in root.findall("joint")}
    links = {lk.get("name") for lk in root.findall("link")}
    assert {"link_base", *(f"link{i}" for i in range(1, 8)), "link_eef", "hand_base"} <= links
    assert set(FINGERTIP_SITES) <= links
    for name, (xyz, rpy, lo, hi, eff, vel) in zip(ARM_JOINT_NAMES, PUBLISHED_XARM7):
        j = joints[name]
        lim = j.find("limit")
        assert float(lim.get("lower")) == pytest.approx(lo) and float(lim.get("upper")) == pytest.approx(hi)
        assert float(lim.get("effort")) == eff and float(lim.get("velocity")) == vel
        np.testing.assert_allclose([float(v) for v in j.find("origin").get("xyz").split()], xyz)
        np.testing.assert_allclose([float(v) for v in j.find("origin").get("rpy").split()], rpy)
        assert j.find("axis").get("xyz") == "0 0 1"
    mimics = {n: j.find("mimic") for n, j in joints.items() if j.find("mimic") is not None}
    assert len(mimics) == 6
    m = mimics["index_intermediate_joint"]
    assert m.get("joint") == "index_proximal_joint"
    assert float(m.get("multiplier")) == pytest.approx(1.06399) and float(m.get("offset")) == pytest.approx(-0.04545)
    assert float(mimics["thumb_intermediate_joint"].get("multiplier")) == pytest.approx(1.334)
    assert float(mimics["thumb_distal_joint"].get("multiplier")) == pytest.approx(0.667)
    # No meshes anywhere: primitive geometry only.
    assert root.find(".//mesh") is None


def test_masses_and_inertias_are_physical():
    for name, mass in zip(("link_base", *(f"link{i}" for i in range(1, 8))), PUBLISHED_MASSES):
        assert ROBOT.link(name).mass == mass
    hand = [lk for lk in ROBOT.links if lk.name not in {"link_base", "link_eef"} and not lk.name.startswith("link")]
    assert sum(lk.mass for lk in hand) == pytest.approx(0.5, abs=0.02)
    for lk in ROBOT.links:
        inertial = lk.inertial()
        if inertial is None:
            continue
        ev = np.linalg.eigvalsh(inertial.inertia)
        assert np.all(ev > 0), lk.name
        assert ev[2] <= ev[0] + ev[1] + 1e-12, lk.name  # triangle inequality of principal moments


def test_hand_dimensions_follow_the_reference():
    # Straight hand: each fingertip lies proximal + tip length beyond its root (tip sites at the tip sphere centre).
    P = link_poses(ROBOT, {})
    root = P["hand_base"]
    sites = site_positions(ROBOT, {})
    for f, tip in inspire_hand.TIP_LENGTH.items():
        local = np.linalg.inv(root) @ np.append(sites[f"{f}_tip"], 1.0)
        expected_z = inspire_hand.FINGER_ROOT_Z + inspire_hand.PROXIMAL_LENGTH + tip - inspire_hand.FINGER_RADIUS
        assert local[2] == pytest.approx(expected_z, abs=1e-9)


def test_full_joint_positions_applies_couplings():
    q = HOME.copy()
    q[7:] = [1.0, 0.5, 1.2, 0.3, 0.0, 1.47]
    full = full_joint_positions(q)
    assert full["index_intermediate_joint"] == pytest.approx(1.06399 * 1.2 - 0.04545)
    assert full["pinky_intermediate_joint"] == pytest.approx(1.06399 * 1.47 - 0.04545)
    assert full["thumb_distal_joint"] == pytest.approx(0.667 * 0.5)
    assert len(full) == 19 and all(n in full for n in JOINT_NAMES)
    with pytest.raises(ValueError, match="13"):
        full_joint_positions(np.zeros(12))


def test_description_validation_names_what_is_wrong():
    with pytest.raises(ValueError, match="unknown link 'nowhere'"):
        RobotDescription("r", "a", (Link("a"),), (Joint("j", "a", "nowhere"),))
    with pytest.raises(ValueError, match="lower"):
        RobotDescription("r", "a", (Link("a"), Link("b")), (Joint("j", "a", "b", lower=1.0, upper=0.0),))
    with pytest.raises(KeyError, match="links"):
        ROBOT.link("link99")


def test_rpy_roundtrip(rng):
    from teleserver.robot.transforms import rpy_to_matrix

    for _ in range(50):
        rpy = rng.uniform([-3, -1.5, -3], [3, 1.5, 3])
        np.testing.assert_allclose(matrix_to_rpy(rpy_to_matrix(rpy)), rpy, atol=1e-9)


def test_link_inertias_match_mujocos_own_computation():
    """MuJoCo computes inertia from the same box / cylinder / sphere shapes (capsules: our equal-volume cylinder
    approximation is replaced by the same cylinder here); the COM and full tensors must agree."""
    import mujoco

    from teleserver.robot.spec import Box, Capsule, Cylinder, Sphere
    from teleserver.robot.transforms import matrix_to_quat, rpy_to_matrix

    def mj_geom(s, mass):
        q = " ".join(map(str, matrix_to_quat(rpy_to_matrix(s.rpy))))
        pos = " ".join(map(str, s.pos))
        if isinstance(s, Box):
            return f'<geom type="box" size="{" ".join(map(str, s.half_extents))}" pos="{pos}" quat="{q}" mass="{mass}"/>'
        if isinstance(s, Capsule):
            s = Cylinder(s.radius, s.length + 4 / 3 * s.radius, s.pos, s.rpy)
        if isinstance(s, Cylinder):
            return f'<geom type="cylinder" size="{s.radius} {s.length / 2}" pos="{pos}" quat="{q}" mass="{mass}"/>'
        assert isinstance(s, Sphere)
        return f'<geom type="sphere" size="{s.radius}" pos="{pos}" mass="{mass}"/>'

    checked = 0
    for link in ROBOT.links:
        inertial = link.inertial()
        if inertial is None:
            continue
        vols = np.array([s.volume() for s in link.shapes])
        geoms = "".join(mj_geom(s, m) for s, m in zip(link.shapes, link.mass * vols / vols.sum()))
        xml = f'<mujoco><compiler inertiafromgeom="true"/><worldbody><body name="b"><freejoint/>{geoms}</body></worldbody></mujoco>'
        model = mujoco.MjModel.from_xml_string(xml)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        b = model.body("b").id
        np.testing.assert_allclose(model.body_ipos[b], inertial.com, atol=1e-9, err_msg=link.name)
        R = data.ximat[b].reshape(3, 3)  # principal axes in the body frame (body at identity)
        I_mj = R @ np.diag(model.body_inertia[b]) @ R.T
        np.testing.assert_allclose(I_mj, inertial.inertia, atol=1e-8, rtol=1e-6, err_msg=link.name)
        checked += 1
    assert checked >= 15


def test_register_order_maps_the_hands_registers():
    # ANGLE_SET[0..5] = pinky, ring, middle, index, thumb bend, thumb rotation (vendor).
    names = [inspire_hand.ACTUATED[i] for i in inspire_hand.REGISTER_ORDER]
    assert names == ["pinky_proximal_joint", "ring_proximal_joint", "middle_proximal_joint",
                     "index_proximal_joint", "thumb_pitch_joint", "thumb_yaw_joint"]
    assert [inspire_hand.ACTUATED[i] for i in inspire_hand.FORCE_DOF] == [
        "thumb_pitch_joint", "index_proximal_joint", "middle_proximal_joint", "ring_proximal_joint",
        "pinky_proximal_joint"]


def test_coupled_joint_ranges_cover_their_couplings():
    for j in ROBOT.movable_joints:
        if j.mimic is None:
            continue
        src = ROBOT.joint(j.mimic.joint)
        ends = [j.mimic.multiplier * v + j.mimic.offset for v in (src.lower, src.upper)]
        assert j.lower <= min(ends) and max(ends) <= j.upper, j.name


def test_joint4_variant_for_older_arms():
    from teleserver.robot.robot import build_robot

    legacy = build_robot(joint4="legacy").joint("joint4")
    assert (legacy.lower, legacy.upper) == (-3.927, 0.19198)
    assert (ROBOT.joint("joint4").lower, ROBOT.joint("joint4").upper) == (-0.19198, 3.927)
    with pytest.raises(ValueError, match="legacy"):
        build_robot(joint4="v2")
