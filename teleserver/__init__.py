"""Haptic-ACT teleoperation server: digital twin, drivers, haptics, recording, viewer.

Offscreen rendering needs an OpenGL platform chosen before `mujoco` is imported. On Linux we default to EGL, which
works on a GPU and, through Mesa, on a CPU-only machine; set MUJOCO_GL yourself (glfw, osmesa) to override.
"""

import os
import sys

if sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
