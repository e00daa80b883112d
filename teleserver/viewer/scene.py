"""The 3D scene: the set-point twin as a transparent ghost, the measured robot solid, the table, block and basket.

World frame = the robot base frame (origin on the table top, +x forward, +y left, +z up, metres), as on the wire.
Everything here runs on the viewer's render thread (`set_*` inside `server.atomic()`), except construction.

Posing a robot: `ViserUrdf.update_cfg` re-poses all 26 joint frames (~3-4 ms per robot here). `UrdfModel.set_q`
does the same from precomputed joint origins, re-sending only the revolute joints whose angle changed (a robot at
rest sends nothing). It reads two private ViserUrdf fields (its joint frames and their joints), checked at start:
if they are missing (another viser version), it falls back to `update_cfg`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np
import viser
from viser.extras import ViserUrdf

from teleserver.robot.robot import HOME, JOINT_NAMES, N_JOINTS
from teleserver.robot.urdf import packaged_urdf_path
from teleserver.sim.scene import SceneConfig
from teleserver.viewer.config import ViewerConfig

# The simulated scene's static geometry (teleserver/sim/scene.py: table box, basket walls).
TABLE_CENTER = (0.35, 0.0, -0.025)  # m
TABLE_SIZE = (1.3, 1.2, 0.05)  # m (MJCF half sizes 0.65, 0.6, 0.025)
BASKET_WALL = 0.006  # m, wall thickness
BLOCK_EDGE = 0.04  # m: the block's size is not on the wire; the simulator draws 3.6-4.8 cm cubes
OTHER_EDGE = 0.03  # m, any other reported object
TABLE_RGB = (158, 140, 115)
BLOCK_RGB = (217, 38, 31)
BASKET_RGB = (140, 97, 51)
OTHER_RGB = (120, 120, 120)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products of (n, 4) wxyz quaternions."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=1)


def _quat_from_matrix(R: np.ndarray) -> np.ndarray:
    return np.asarray(viser.transforms.SO3.from_matrix(R).wxyz, dtype=float)


class _FastPose:
    """Revolute joint frames of one ViserUrdf: wxyz = q_origin * q_axis(angle); positions stay at the origins."""

    def __init__(self, frames: list, origins_wxyz: np.ndarray, axes: np.ndarray, source: np.ndarray,
                 mult: np.ndarray, offset: np.ndarray) -> None:
        self.frames, self.q0, self.axes = frames, origins_wxyz, axes  # (n,), (n, 4), (n, 3)
        self.source, self.mult, self.offset = source, mult, offset  # angle_i = mult_i * cfg[source_i] + offset_i
        self.last = np.full(len(frames), np.nan)

    @classmethod
    def build(cls, vu: ViserUrdf) -> "_FastPose | None":
        urdf, frames, joints = (getattr(vu, n, None) for n in ("_urdf", "_joint_frames", "_joint_map_values"))
        if urdf is None or frames is None or joints is None or len(frames) != len(joints):
            return None
        actuated = list(urdf.actuated_joint_names)
        sel, q0, axes, source, mult, offset = [], [], [], [], [], []
        for frame, j in zip(frames, joints):
            if j.type == "fixed":
                continue
            if j.type not in ("revolute", "continuous"):
                return None  # prismatic / floating: not handled here
            name, m, o = j.name, 1.0, 0.0
            if j.mimic is not None:
                name, m, o = j.mimic.joint, float(j.mimic.multiplier or 1.0), float(j.mimic.offset or 0.0)
            if name not in actuated:
                return None
            origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float)
            axis = np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=float)
            sel.append(frame)
            q0.append(_quat_from_matrix(origin[:3, :3]))
            axes.append(axis / np.linalg.norm(axis))
            source.append(actuated.index(name))
            mult.append(m)
            offset.append(o)
        return cls(sel, np.array(q0), np.array(axes), np.array(source, dtype=int), np.array(mult),
                   np.array(offset))

    def apply(self, cfg: np.ndarray) -> int:
        """Pose the frames for actuated values `cfg`; returns how many frames were re-sent."""
        angle = self.mult * cfg[self.source] + self.offset
        changed = np.flatnonzero(~(np.abs(angle - self.last) <= 1e-12))  # NaN (first time) counts as changed
        if changed.size == 0:
            return 0
        half = 0.5 * angle[changed]
        qa = np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * self.axes[changed]], axis=1)
        wxyz = _quat_mul(self.q0[changed], qa)
        for i, w in zip(changed, wxyz):
            self.frames[i].wxyz = w
        self.last[changed] = angle[changed]
        return int(changed.size)


class UrdfModel:
    """One robot from the packaged URDF under scene node `root`; `rgba` makes it a single-colour (ghost) mesh."""

    def __init__(self, server: viser.ViserServer, root: str, rgba: tuple[float, float, float, float] | None = None,
                 urdf_path: Path | None = None) -> None:
        self.root = server.scene.add_frame(root, show_axes=False)
        self.urdf = ViserUrdf(server, urdf_path or packaged_urdf_path(), root_node_name=root,
                              mesh_color_override=rgba)
        names = self.urdf.get_actuated_joint_names()
        if sorted(names) != sorted(JOINT_NAMES):
            raise ValueError(f"URDF actuated joints {names} are not the 13 of the protocol {JOINT_NAMES}")
        self.order = np.array([JOINT_NAMES.index(n) for n in names])  # cfg[i] = q13[order[i]]
        self.q = HOME.copy()  # (13,) JOINT_NAMES order: what is shown
        self.urdf.update_cfg(self.q[self.order])  # poses every frame once, fixed joints included
        self._fast = _FastPose.build(self.urdf)
        if self._fast is not None:
            self._fast.apply(self.q[self.order])
        self.sent = 0  # joint frame updates sent so far

    @property
    def cfg(self) -> np.ndarray:
        """The shown configuration in the URDF's actuated-joint order (what ViserUrdf.update_cfg takes)."""
        return self.q[self.order]

    def set_q(self, q: np.ndarray) -> None:
        q = np.asarray(q, dtype=float)
        if q.shape != (N_JOINTS,):
            raise ValueError(f"expected a ({N_JOINTS},) joint vector, got {q.shape}")
        if np.array_equal(q, self.q):
            return
        self.q = q.copy()
        if self._fast is not None:
            self.sent += self._fast.apply(self.cfg)
        else:
            self.urdf.update_cfg(self.cfg)
            self.sent += N_JOINTS

    @property
    def visible(self) -> bool:
        return bool(self.root.visible)

    @visible.setter
    def visible(self, value: bool) -> None:
        self.root.visible = value


class SceneObjects:
    """Table (static), block and basket at their `RobotStateMsg.objects` poses; hidden when none are reported."""

    def __init__(self, server: viser.ViserServer, sim: SceneConfig | None = None) -> None:
        sim = sim or SceneConfig()
        self._server = server
        server.scene.add_box("/table", color=TABLE_RGB, dimensions=TABLE_SIZE, position=TABLE_CENTER)
        server.scene.add_grid("/table_grid", width=TABLE_SIZE[0], height=TABLE_SIZE[1], cell_size=0.1,
                              section_size=0.5, position=(TABLE_CENTER[0], TABLE_CENTER[1], 0.0005),
                              cell_color=(120, 105, 85), section_color=(90, 78, 62), shadow_opacity=0.0)
        self.block = server.scene.add_box("/objects/block", color=BLOCK_RGB, dimensions=(BLOCK_EDGE,) * 3,
                                          visible=False)
        self.basket = server.scene.add_frame("/objects/basket", show_axes=False, visible=False)
        h, t, wh = sim.basket_inner_half, BASKET_WALL, sim.basket_wall_height
        server.scene.add_box("/objects/basket/floor", color=BASKET_RGB, dimensions=(2 * (h + t), 2 * (h + t), t),
                             position=(0, 0, t / 2))
        for i, (px, py, sx, sy) in enumerate(((h + t / 2, 0, t, 2 * (h + t)), (-h - t / 2, 0, t, 2 * (h + t)),
                                              (0, h + t / 2, 2 * h, t), (0, -h - t / 2, 2 * h, t))):
            server.scene.add_box(f"/objects/basket/wall{i}", color=BASKET_RGB, dimensions=(sx, sy, wh),
                                 position=(px, py, wh / 2))
        self._nodes: dict[str, object] = {"block": self.block, "basket": self.basket}
        self.poses: dict[str, np.ndarray] = {}  # name -> (7,) last pose shown

    def set(self, objects: Mapping[str, np.ndarray] | None) -> None:
        objects = objects or {}
        for name, pose in objects.items():
            node = self._nodes.get(name)
            if node is None:  # an object this viewer does not know: a small grey cube
                node = self._nodes[name] = self._server.scene.add_box(
                    f"/objects/{name}", color=OTHER_RGB, dimensions=(OTHER_EDGE,) * 3)
            pose = np.asarray(pose, dtype=float)
            prev = self.poses.get(name)
            if prev is None or not np.array_equal(prev, pose):
                node.position, node.wxyz = pose[:3], pose[3:]  # type: ignore[attr-defined]
                self.poses[name] = pose.copy()
            node.visible = True  # type: ignore[attr-defined]
        for name, node in self._nodes.items():
            if name not in objects:
                node.visible = False  # type: ignore[attr-defined]
                self.poses.pop(name, None)


class RobotScene:
    """Ghost (set-point) and solid (measured) robots, the set-point's flange frame, the objects, the camera view."""

    def __init__(self, server: viser.ViserServer, config: ViewerConfig) -> None:
        server.scene.set_up_direction("+z")
        server.initial_camera.position = (1.2, -0.85, 0.75)
        server.initial_camera.look_at = (0.3, 0.05, 0.22)
        self.objects = SceneObjects(server)
        self.measured = UrdfModel(server, "/measured")
        self.ghost = UrdfModel(server, "/setpoint", rgba=config.ghost_rgba)
        self.flange = server.scene.add_frame("/setpoint_flange", axes_length=0.06, axes_radius=0.003,
                                             visible=False)

    def set_setpoint(self, q: np.ndarray, flange_position: np.ndarray, flange_wxyz: np.ndarray) -> None:
        self.ghost.set_q(q)
        self.flange.position, self.flange.wxyz = flange_position, flange_wxyz
        self.flange.visible = True

    def set_measured(self, q: np.ndarray, objects: Mapping[str, np.ndarray] | None) -> None:
        self.measured.set_q(q)
        self.objects.set(objects)
