"""Haptic-ACT teleoperation server: digital twin, drivers, haptics, recording, viewer.

Offscreen rendering needs an OpenGL platform chosen before `mujoco` is imported. On Linux we default to EGL, which
works on a GPU and, through Mesa, on a CPU-only machine; set MUJOCO_GL yourself (glfw, osmesa) to override.
Mesa's LLVM, once loaded, would crash a later `import triton` (torch.compile, torchvision.ops): the guard installed
here keeps triton out of such a process instead (teleserver/sim/llvm_guard.py).
"""

import os
import sys

if sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")

    from teleserver.sim import llvm_guard

    llvm_guard.install()

__version__ = "0.1.0"
