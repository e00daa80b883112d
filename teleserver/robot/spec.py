"""The robot description's data model: links with primitive geometry, joints, sites.

This is the single source of truth from which both the URDF (placo, viser, ROS) and the MuJoCo model are
emitted (`urdf.py`, `mjcf.py`). Units: metres, radians, kilograms. Frames follow the URDF convention: a joint's
origin (xyz, rpy) places the child link frame in the parent link frame; the joint axis is in the child frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from teleserver.robot.transforms import rpy_to_matrix, z_to_direction_rpy

Vec3 = tuple[float, float, float]
RGBA = tuple[float, float, float, float]


@dataclass(frozen=True)
class Box:
    half_extents: Vec3
    pos: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)

    def volume(self) -> float:
        return 8.0 * float(np.prod(self.half_extents))

    def inertia_at_center(self, mass: float) -> np.ndarray:
        a, b, c = (2 * h for h in self.half_extents)
        return mass / 12.0 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])


@dataclass(frozen=True)
class Cylinder:
    """Solid cylinder along its local +z, centred at `pos`."""

    radius: float
    length: float
    pos: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)

    def volume(self) -> float:
        return np.pi * self.radius**2 * self.length

    def inertia_at_center(self, mass: float) -> np.ndarray:
        r, h = self.radius, self.length
        ixx = mass * (3 * r * r + h * h) / 12.0
        return np.diag([ixx, ixx, mass * r * r / 2.0])


@dataclass(frozen=True)
class Sphere:
    radius: float
    pos: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)

    def volume(self) -> float:
        return 4.0 / 3.0 * np.pi * self.radius**3

    def inertia_at_center(self, mass: float) -> np.ndarray:
        return np.eye(3) * 0.4 * mass * self.radius**2


@dataclass(frozen=True)
class Capsule:
    """Capsule between two points (link frame). URDF has no capsule: it is emitted as a cylinder plus two
    spheres there, and as a native capsule in MuJoCo."""

    start: Vec3
    end: Vec3
    radius: float

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.subtract(self.end, self.start)))

    @property
    def pos(self) -> Vec3:
        return tuple(float(v) for v in (np.add(self.start, self.end) / 2.0))  # type: ignore[return-value]

    @property
    def rpy(self) -> Vec3:
        if self.length < 1e-9:
            return (0.0, 0.0, 0.0)
        return tuple(float(v) for v in z_to_direction_rpy(np.subtract(self.end, self.start)))  # type: ignore

    def volume(self) -> float:
        return np.pi * self.radius**2 * (self.length + 4.0 / 3.0 * self.radius)

    def inertia_at_center(self, mass: float) -> np.ndarray:
        # A cylinder of the same volume: close enough for a primitive model.
        return Cylinder(self.radius, self.length + 4.0 / 3.0 * self.radius).inertia_at_center(mass)


Shape = Box | Cylinder | Sphere | Capsule


@dataclass(frozen=True)
class Inertial:
    mass: float
    com: np.ndarray  # (3,) in the link frame
    inertia: np.ndarray  # (3, 3) about the COM, link-frame axes


@dataclass(frozen=True)
class Link:
    name: str
    shapes: tuple[Shape, ...] = ()
    mass: float = 0.0  # kg, spread over the shapes by volume; 0 = massless frame
    rgba: RGBA = (0.85, 0.85, 0.85, 1.0)
    collide: bool = True

    def inertial(self) -> Inertial | None:
        """Mass spread uniformly over the shapes' volume; full inertia tensor about the COM."""
        if self.mass <= 0 or not self.shapes:
            return None
        vols = np.array([s.volume() for s in self.shapes])
        masses = self.mass * vols / vols.sum()
        centers = np.array([s.pos for s in self.shapes], dtype=float)
        com = (masses[:, None] * centers).sum(axis=0) / self.mass
        inertia = np.zeros((3, 3))
        for s, m, c in zip(self.shapes, masses, centers):
            R = rpy_to_matrix(s.rpy)
            d = c - com
            inertia += R @ s.inertia_at_center(m) @ R.T + m * (np.dot(d, d) * np.eye(3) - np.outer(d, d))
        return Inertial(self.mass, com, inertia)


@dataclass(frozen=True)
class Mimic:
    """Coupled joint: q = multiplier * q[joint] + offset."""

    joint: str
    multiplier: float
    offset: float = 0.0


@dataclass(frozen=True)
class Joint:
    name: str
    parent: str
    child: str
    xyz: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)
    type: Literal["revolute", "fixed"] = "revolute"
    axis: Vec3 = (0.0, 0.0, 1.0)
    lower: float = 0.0  # rad
    upper: float = 0.0  # rad
    effort: float = 0.0  # N m
    velocity: float = 0.0  # rad/s
    mimic: Mimic | None = None
    # Simulation parameters (also written to URDF <dynamics>):
    damping: float = 0.0  # N m s / rad
    frictionloss: float = 0.0  # N m
    armature: float = 0.0  # kg m^2 (MuJoCo only; URDF has no field for it)


@dataclass(frozen=True)
class Site:
    """A named point frame on a link (fingertips, tool points). URDF: a massless link on a fixed joint."""

    name: str
    link: str
    pos: Vec3
    rpy: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class RobotDescription:
    name: str
    root: str
    links: tuple[Link, ...]
    joints: tuple[Joint, ...]
    sites: tuple[Site, ...] = field(default=())

    def __post_init__(self) -> None:
        names = [lk.name for lk in self.links]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate link names in {self.name}")
        known = set(names)
        if self.root not in known:
            raise ValueError(f"root link {self.root!r} not among links {sorted(known)}")
        for j in self.joints:
            for ln in (j.parent, j.child):
                if ln not in known:
                    raise ValueError(f"joint {j.name!r} refers to unknown link {ln!r}; links: {sorted(known)}")
            if j.type == "revolute" and not j.lower < j.upper:
                raise ValueError(f"joint {j.name!r}: lower {j.lower} must be < upper {j.upper}")
        jn = {j.name for j in self.joints}
        for j in self.joints:
            if j.mimic and j.mimic.joint not in jn:
                raise ValueError(f"joint {j.name!r} mimics unknown joint {j.mimic.joint!r}")
        for s in self.sites:
            if s.link not in known:
                raise ValueError(f"site {s.name!r} on unknown link {s.link!r}")

    def link(self, name: str) -> Link:
        for lk in self.links:
            if lk.name == name:
                return lk
        raise KeyError(f"no link {name!r}; links: {[lk.name for lk in self.links]}")

    def joint(self, name: str) -> Joint:
        for j in self.joints:
            if j.name == name:
                return j
        raise KeyError(f"no joint {name!r}; joints: {[j.name for j in self.joints]}")

    def child_joints(self, link: str) -> list[Joint]:
        return [j for j in self.joints if j.parent == link]

    def sites_on(self, link: str) -> list[Site]:
        return [s for s in self.sites if s.link == link]

    @property
    def movable_joints(self) -> list[Joint]:
        return [j for j in self.joints if j.type != "fixed"]
