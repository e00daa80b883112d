"""Imitation learning on recorded demonstrations: the task, scripted demonstrations, ACT / Haptic-ACT, evaluation."""

import teleserver  # noqa: F401  (sets MUJOCO_GL before anything imports mujoco)
