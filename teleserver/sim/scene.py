"""The MuJoCo scene of the paper's task: the robot on a table, a seeded block, a basket, two cameras.

World frame: origin at the robot base on the table top, +x forward (away from the robot), +y left, +z up, metres.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import mujoco
import numpy as np

from teleserver.robot.mjcf import SCENE_CONAFFINITY, SCENE_CONTYPE, PositionGains, add_robot
from teleserver.robot.robot import HAND_JOINT_NAMES, JOINT_NAMES, ROBOT

CAMERAS = ("front", "wrist")

# Arm gains after a well-known MuJoCo xArm7 model (kp 1500 / 1000 / 800); kv gives near-critical damping.
ARM_GAINS = (
    PositionGains(1500, 120),
    PositionGains(1500, 120),
    PositionGains(1000, 60),
    PositionGains(1000, 60),
    PositionGains(1000, 40),
    PositionGains(800, 25),
    PositionGains(800, 15),
)
HAND_GAINS = PositionGains(1.0, 0.02)


@dataclass(frozen=True)
class BlockSampling:
    """Ranges the block's initial pose and size are drawn from (uniform), world frame."""

    x: tuple[float, float] = (0.38, 0.52)  # m
    y: tuple[float, float] = (-0.16, 0.04)  # m
    yaw: tuple[float, float] = (-math.pi / 4, math.pi / 4)  # rad
    half_size: tuple[float, float] = (0.018, 0.024)  # m, cube half edge

    def __post_init__(self) -> None:
        for name in ("x", "y", "yaw", "half_size"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"BlockSampling.{name}: lower {lo} > upper {hi}")
        if self.half_size[0] <= 0:
            raise ValueError("BlockSampling.half_size must be positive")


@dataclass(frozen=True)
class BlockSpec:
    x: float
    y: float
    yaw: float
    half_size: float

    @classmethod
    def sample(cls, seed: int, ranges: BlockSampling) -> "BlockSpec":
        rng = np.random.default_rng(seed)
        return cls(*(float(rng.uniform(*getattr(ranges, n))) for n in ("x", "y", "yaw", "half_size")))


@dataclass(frozen=True)
class BlockPhysics:
    """The block's mass, friction and colour, when a task variant sets them (teleserver.sim.task: fragile, heavy).
    `priority` 1 makes the block's friction the one of its every contact (MuJoCo otherwise takes the larger of the
    two geoms', and the fingertips' 1.2 would win over a slippery block)."""

    mass_kg: float
    friction: float  # sliding friction coefficient
    rgba: tuple[float, float, float, float]
    priority: int = 1
    contact_timeconst_s: float = 0.02  # MuJoCo's solref time constant: larger is a softer block (default 0.02)

    def __post_init__(self) -> None:
        if not 0 < self.mass_kg <= 5 or not 0 < self.friction <= 3:
            raise ValueError(f"block mass {self.mass_kg} kg / friction {self.friction} out of (0, 5] / (0, 3]")


@dataclass(frozen=True)
class SceneConfig:
    timestep: float = 0.002  # s (500 Hz physics)
    camera_height: int = 480  # px
    camera_width: int = 640  # px
    block: BlockSampling = field(default_factory=BlockSampling)
    block_mass: float = 0.05  # kg
    basket_center: tuple[float, float] = (0.42, 0.26)  # m, world xy
    basket_inner_half: float = 0.08  # m
    basket_wall_height: float = 0.07  # m

    def __post_init__(self) -> None:
        if not 0 < self.timestep <= 0.005:
            raise ValueError(f"timestep must be in (0, 0.005] s for stable contacts, got {self.timestep}")
        if self.camera_height < 16 or self.camera_width < 16:
            raise ValueError(f"camera size {self.camera_height}x{self.camera_width} too small (min 16x16)")


def _look_at(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF camera `xyaxes` for a camera at `pos` looking at `target` (cameras look along their -z)."""
    f = np.subtract(target, pos).astype(float)
    f /= np.linalg.norm(f)
    x = np.cross(f, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return " ".join(f"{v:.6g}" for v in (*x, *y))


def _v(*xs: float) -> str:
    return " ".join(f"{x:.9g}" for x in xs)


def scene_xml(config: SceneConfig, block: BlockSpec, physics: BlockPhysics | None = None) -> str:
    """The scene's MJCF; `physics` None: the pick-and-place task's block (config.block_mass, red)."""
    root = ET.Element("mujoco", model="haptic_act_pick_place")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    ET.SubElement(
        root, "option", timestep=f"{config.timestep:g}", integrator="implicitfast", cone="elliptic", impratio="10"
    )
    visual = ET.SubElement(root, "visual")
    ET.SubElement(visual, "global", offwidth=str(config.camera_width), offheight=str(config.camera_height))
    # A policy camera needs none of these; they cost ~10x in software rendering.
    ET.SubElement(visual, "quality", shadowsize="0", offsamples="0")
    ET.SubElement(visual, "headlight", ambient="0.35 0.35 0.35", diffuse="0.5 0.5 0.5", specular="0 0 0")
    asset = ET.SubElement(root, "asset")
    ET.SubElement(asset, "texture", name="grid", type="2d", builtin="checker", rgb1="0.62 0.55 0.45",
                  rgb2="0.58 0.51 0.42", width="256", height="256")
    ET.SubElement(asset, "material", name="table", texture="grid", texrepeat="8 8", reflectance="0")
    ET.SubElement(asset, "material", name="floor", rgba="0.3 0.32 0.35 1", reflectance="0")
    world = ET.SubElement(root, "worldbody")
    ET.SubElement(world, "light", name="sun", directional="true", pos="0.5 0 2", dir="0 0.2 -1",
                  castshadow="false", diffuse="0.6 0.6 0.6")
    scene_contact = {"contype": str(SCENE_CONTYPE), "conaffinity": str(SCENE_CONAFFINITY)}
    ET.SubElement(world, "geom", name="floor", type="plane", pos="0 0 -0.75", size="3 3 0.1", material="floor",
                  **scene_contact)
    ET.SubElement(world, "geom", name="table", type="box", pos="0.35 0 -0.025", size="0.65 0.6 0.025",
                  material="table", friction="0.8 0.005 0.0001", **scene_contact)
    # Basket: floor plus four walls, open at the top.
    bx, by = config.basket_center
    h, t, wh = config.basket_inner_half, 0.006, config.basket_wall_height
    basket = ET.SubElement(world, "body", name="basket", pos=_v(bx, by, 0))
    wall = {"type": "box", "rgba": "0.55 0.38 0.2 1", **scene_contact}
    ET.SubElement(basket, "geom", name="basket_floor", pos=_v(0, 0, t / 2), size=_v(h + t, h + t, t / 2), **wall)
    for i, (px, py, sx, sy) in enumerate(
        ((h + t / 2, 0, t / 2, h + t), (-h - t / 2, 0, t / 2, h + t), (0, h + t / 2, h, t / 2), (0, -h - t / 2, h, t / 2))
    ):
        ET.SubElement(basket, "geom", name=f"basket_wall{i}", pos=_v(px, py, wh / 2), size=_v(sx, sy, wh / 2), **wall)
    # Block, initial pose from the seed (freejoint qpos0 is the body pose).
    s = block.half_size
    body = ET.SubElement(world, "body", name="block", pos=_v(block.x, block.y, s),
                         quat=_v(math.cos(block.yaw / 2), 0, 0, math.sin(block.yaw / 2)))
    ET.SubElement(body, "freejoint", name="block_free")
    looks = ({"mass": f"{config.block_mass:g}", "rgba": "0.85 0.15 0.12 1", "friction": "1.0 0.01 0.0005"}
             if physics is None else
             {"mass": f"{physics.mass_kg:.6g}", "rgba": _v(*physics.rgba), "friction": f"{physics.friction:.6g} 0.01 0.0005",
              "priority": str(physics.priority), "solref": f"{physics.contact_timeconst_s:.6g} 1"})
    ET.SubElement(body, "geom", name="block", type="box", size=_v(s, s, s), **looks, condim="4", **scene_contact)
    ET.SubElement(world, "camera", name="front", pos="1.3 0 0.8", xyaxes=_look_at((1.3, 0, 0.8), (0.3, 0.05, 0.18)),
                  fovy="55")
    # Robot (with its actuators and couplings), then the wrist camera on the hand.
    add_robot(root, ROBOT, dict(zip(JOINT_NAMES, ARM_GAINS + (HAND_GAINS,) * len(HAND_JOINT_NAMES))))
    hand = root.find(".//body[@name='hand_base']")
    assert hand is not None
    # Wrist camera on the palm side, looking past the fingers at what the hand will grasp.
    ET.SubElement(hand, "camera", name="wrist", pos="0 0.03 0.03",
                  xyaxes=_look_at((0, 0.03, 0.03), (0, 0.12, 0.22), up=(0, -1, 0)), fovy="80")
    # Fingers grip: more friction and torsional friction on the robot's fingertips.
    for finger in ("thumb_distal_link", *(f"{f}_intermediate_link" for f in ("index", "middle", "ring", "pinky"))):
        for g in root.findall(f".//body[@name='{finger}']/geom"):
            g.set("friction", "1.2 0.02 0.0005")
            g.set("condim", "4")
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")


def build_model(config: SceneConfig, seed: int, physics: BlockPhysics | None = None
                ) -> tuple[mujoco.MjModel, BlockSpec]:
    block = BlockSpec.sample(seed, config.block)
    model = mujoco.MjModel.from_xml_string(scene_xml(config, block, physics))
    model.mat_reflectance[:] = 0.0
    return model, block


__all__ = ["CAMERAS", "BlockPhysics", "BlockSampling", "BlockSpec", "SceneConfig", "build_model", "scene_xml"]
