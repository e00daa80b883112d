"""Offscreen camera rendering of the scene (EGL or OSMesa on Mesa when there is no GPU).

A `CameraRig` owns an OpenGL context: create it, use it and close it on one thread. Policy cameras do not need
shadows, multisampling or reflections; the scene turns them off (see scene.py), ~10x faster in software.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np


class RenderingUnavailable(RuntimeError):
    pass


class CameraRig:
    def __init__(self, model: mujoco.MjModel, height: int, width: int, cameras: tuple[str, ...]) -> None:
        missing = [c for c in cameras if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) < 0]
        if missing:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"unknown cameras {missing}; the scene has {names}")
        self.cameras = cameras
        self.height, self.width = height, width
        try:
            self._renderer = mujoco.Renderer(model, height, width)
        except Exception as e:  # no GL platform: say what to install / set
            raise RenderingUnavailable(
                f"offscreen rendering failed ({e}); MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}. Without a GPU use "
                "MUJOCO_GL=egl (Debian: libegl1 libgl1-mesa-dri) or MUJOCO_GL=osmesa (libosmesa6)."
            ) from e

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """(H, W, 3) uint8 RGB of `camera` for `data` (its kinematics must be current)."""
        self._renderer.update_scene(data, camera=camera)
        return self._renderer.render()

    def render_all(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        return {c: self.render(data, c) for c in self.cameras}

    def close(self) -> None:
        self._renderer.close()
