"""Every process, thread and loop of a running server, with its rate: `teleserver serve`'s start-up lines (the same
table as docs/teleoperation.md's "Processes, threads and loops")."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from teleserver.drivers.composite import ArmHandDriver
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.drivers.sim_process import SimProcessDriver

if TYPE_CHECKING:
    from teleserver.server.app import TeleServer


def _sim_threads(cfg: SimDriverConfig) -> list[str]:
    lines = [f"  thread sim-physics: MuJoCo physics, {1 / cfg.scene.timestep:.0f} Hz steps paced by the wall clock"]
    if cfg.cameras:
        lines.append(f"  thread sim-cameras: renders {', '.join(cfg.cameras)} at {cfg.camera_rate_hz:g} Hz "
                     f"({cfg.scene.camera_height}x{cfg.scene.camera_width})")
    return lines


def describe(server: TeleServer) -> list[str]:
    """Lines naming each process, thread and loop of `server` (after it started) and its rate."""
    c, d = server.config, server.driver
    rt = server.realtime
    out = [f"process teleserver (pid {os.getpid()}): control",
           f"  thread teleserver-tick: the {c.rate_hz:g} Hz tick (backend check, control core, safety filter, "
           f"command, set-point) at {rt.tick_policy}",
           "  zenoh threads: subscriber / queryable callbacks (hands, heartbeats, policy chunks, requests) into the "
           "control core, as they arrive",
           f"  thread teleserver-state: robot state + glove haptics {c.state_rate_hz:g} Hz"
           + (f" at SCHED_FIFO {c.realtime.priority - 1}" if rt.fifo else ""),
           f"  asyncio loop: camera frames {c.state_rate_hz:g} Hz, status {c.status_rate_hz:g} Hz, backend "
           "supervisor 10 Hz",
           "  thread recorder: MCAP episodes (writes as messages come; idle when not recording)"]
    if isinstance(d, SimProcessDriver):
        w = d.process_config.worker
        cams = (f"; cameras {', '.join(w.sim.cameras)} at {w.sim.camera_rate_hz:g} Hz, JPEG encoded there"
                if w.sim.cameras else "")
        try:
            info = d.info()
            physics = f" at {info['physics']}"
            locked = ", memory locked" if info.get("memory_locked") else ""
        except Exception:  # a simulator that does not answer now: the line without it
            physics = locked = ""
        out += [f"process simulator (pid {d.pid}): physics and cameras, shared memory with the control process"
                f"{locked}",
                *[line + (physics if "sim-physics" in line else "") for line in _sim_threads(w.sim)],
                f"  state written for the control process at {w.state_rate_hz:g} Hz{cams}",
                "  main thread: requests (scene reset, status, stop); exits with the server"]
    elif isinstance(d, SimDriver):
        out += [line + " (in the control process: --layout inprocess)" for line in _sim_threads(d.config)]
        if d.config.cameras:
            out.append("  worker threads: JPEG encoding of the camera frames (in the control process)")
    elif isinstance(d, ArmHandDriver):
        out.append(f"  driver {d.name}: its I/O threads in the control process (xArm command and state 100 Hz, "
                   "Inspire bus 40 Hz; they wait on sockets and the serial bus, so they release the GIL)")
    out.append(rt.line())
    return out


__all__ = ["describe"]
