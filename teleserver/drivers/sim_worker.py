"""The simulator process: MuJoCo physics (500 Hz), camera rendering (30 Hz) and JPEG encoding, out of the control
process. Started by teleserver.drivers.sim_process.SimProcessDriver as

    python -m teleserver.drivers.sim_worker --control FD --target FD --state FD --frames FD --frames-capacity N

Threads: the physics thread (the SimDriver's realtime loop; real-time priority when permitted) takes the newest
target from the target slot and writes the state into the state slot at `state_rate_hz`, both right after its
steps, under the physics lock; the camera thread renders (Mesa's rasteriser threads niced), encodes JPEG and
writes the frames slot; the main thread
answers requests on the control connection (reset, scene status, counters, stop) and exits when the connection
closes or the parent is gone (checked every 0.1 s), so it never outlives the server. SIGINT is ignored: Ctrl-C
in a terminal reaches the whole process group, and the parent stops its child itself.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import time
from multiprocessing.connection import Connection

from teleserver.drivers.base import CameraFrame
from teleserver.drivers.sim import SimDriver
from teleserver.drivers.sim_process import WorkerConfig, decode_target, encode_frames, encode_state
from teleserver.ipc.slot import SharedSlot, SlotError
from teleserver.realtime import lock_memory, make_thread_realtime, renice_threads, thread_policy

log = logging.getLogger("teleserver.sim_worker")


class ExportingSimDriver(SimDriver):
    """The realtime SimDriver, exchanging targets and state through shared slots from its physics thread."""

    def __init__(self, config: WorkerConfig, target: SharedSlot, state: SharedSlot, frames: SharedSlot) -> None:
        super().__init__(config.sim)
        self.worker = config
        self._target, self._state, self._frames_slot = target, state, frames
        self._target_version = target.version  # a target already there when (re)started belongs to an old scene
        self._state_period_ns = round(1e9 / config.state_rate_hz)
        self._last_state_ns = 0
        self.physics_policy = "not started"
        self._priority_set = False
        self.frames_callback = self._publish_frames
        self.frame_errors = 0
        self._reniced = False
        self.memory_locked = False


    def _stepped(self, n: int) -> None:  # the physics thread, under the physics lock
        super()._stepped(n)
        if not self._priority_set:
            self._priority_set = True
            if self.worker.physics_priority is not None:
                why = make_thread_realtime(self.worker.physics_priority)
                if why:
                    log.info("simulator physics thread at normal priority: %s", why)
            self.physics_policy = thread_policy()
        v = self._target.version
        if v != self._target_version:
            got = self._target.read()
            if got is not None:
                self._target_version = got[0]
                q = decode_target(got[1])
                if q is not None and self._sim is not None:
                    self._sim.set_target(q)
                    self.stats.targets += 1
        now = self.clock.time_ns()
        if now - self._last_state_ns >= self._state_period_ns:
            self.write_state()

    def write_state(self) -> None:
        """The state slot := the physics now. Under the physics lock (the physics thread, or a reset)."""
        if self._sim is None:
            return
        self._last_state_ns = self.clock.time_ns()
        self._state.write(encode_state(self._snapshot(self._sim), self.stats))

    def discard_targets(self) -> None:
        """Targets written before now belong to the old scene."""
        self._target_version = self._target.version

    def _publish_frames(self, frames: dict[str, CameraFrame]) -> None:  # the camera thread
        if not self._reniced and self.worker.camera_nice:
            # Mesa's rasteriser threads (software rendering), not the camera thread itself: that one takes the
            # GIL, and a niced GIL holder starved by other processes would stall the real-time physics thread.
            self._reniced = True
            n = renice_threads(("llvmpipe-",), self.worker.camera_nice)
            log.info("%d renderer threads at nice %d", n, self.worker.camera_nice)
        out = {name: (f.timestamp_ns, f.rgb.shape[1], f.rgb.shape[0], f.to_jpeg(self.worker.jpeg_quality))
               for name, f in frames.items()}
        try:
            self._frames_slot.write(encode_frames(out))
        except SlotError:  # larger than the slot: counted, the cameras go on
            self.frame_errors += 1


def _serve(conn: Connection, driver: ExportingSimDriver, parent: int) -> None:
    while True:
        try:
            ready = conn.poll(0.1)
        except (EOFError, OSError):
            return
        if os.getppid() != parent:  # the server is gone (even by SIGKILL): so is its simulator
            return
        if not ready:
            continue
        try:
            req_id, op, arg = conn.recv()
        except (EOFError, OSError):
            return
        if op == "stop":
            conn.send((req_id, "ok", None))
            return
        try:
            if op == "reset":
                st = driver.reset_scene(*arg)  # (seed, task variant)
                with driver._lock:  # the new scene's state is in the slot before the reply
                    driver.discard_targets()
                    driver.write_state()
                out = st
            elif op == "scene_status":
                out = driver.scene_status()
            elif op == "info":
                out = {"pid": os.getpid(), "physics": driver.physics_policy, "frame_errors": driver.frame_errors,
                       "memory_locked": driver.memory_locked,
                       "camera_error": repr(driver._camera_error) if driver._camera_error else ""}
            elif op == "hang":  # tests: the simulator stops answering and stepping (a stuck process)
                driver._lock.acquire()
                time.sleep(3600)
                out = None
            else:
                raise ValueError(f"unknown request {op!r}")
            conn.send((req_id, "ok", out))
        except Exception as e:
            conn.send((req_id, "error", f"{type(e).__name__}: {e}"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="teleserver.drivers.sim_worker")
    for name in ("control", "target", "state", "frames", "frames-capacity", "state-capacity", "parent"):
        ap.add_argument(f"--{name}", type=int, required=True)
    a = ap.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s sim-process: %(message)s")
    if os.getppid() != a.parent:  # the server died while this process started
        return 1
    conn = Connection(a.control)
    config: WorkerConfig = conn.recv()
    from teleserver.drivers.sim_process import TARGET_CAPACITY

    slots = (SharedSlot.attach(a.target, TARGET_CAPACITY), SharedSlot.attach(a.state, a.state_capacity),
             SharedSlot.attach(a.frames, a.frames_capacity))
    if config.physics_priority is not None:  # a real-time physics thread gets the GIL within 0.5 ms, not 5 ms
        sys.setswitchinterval(0.0005)
    driver = ExportingSimDriver(config, *slots)
    try:
        driver.connect()
    except Exception as e:
        conn.send((0, "error", f"the simulation could not start: {type(e).__name__}: {e}"))
        return 1
    # Ready once the cameras render: creating the renderer holds the GIL for 100s of ms, which would stall the
    # physics thread (the server would see a stall right after the start).
    deadline = time.monotonic() + 30.0  # the parent waits start_timeout_s (60 s) in all
    while driver.camera_names and not driver._frames and driver._camera_error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    if config.lock_memory:  # after the renderer's set-up: its buffers are among the pages kept resident
        why = lock_memory()
        driver.memory_locked = why is None
        if why:
            log.info("simulator memory not locked: %s", why)
    with driver._lock:
        driver.write_state()
    conn.send((0, "ready", {"pid": os.getpid(), "cameras": driver.camera_names, "profile": driver.profile}))
    try:
        _serve(conn, driver, a.parent)
    finally:
        try:
            driver.disconnect()
        except Exception as e:  # a stuck thread: leave anyway, the process ends with it
            log.warning("simulator did not stop cleanly: %s", e)
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    os._exit(code)  # no waiting for daemon threads (a hung renderer) at interpreter exit
