"""The MuJoCo simulation driver.

Two modes:
- "realtime": physics runs at the scene's timestep (500 Hz by default) paced to the wall clock on its own thread;
  cameras render on a second thread at `camera_rate_hz` from a copy of the newest state. `send_target`,
  `read_state` and `read_cameras` are thread-safe and take the physics lock briefly (at most one catch-up burst,
  ~1-3 ms after a stall). A camera failure disables the cameras only; control goes on.
- "lockstep": nothing runs on its own; `step()` advances time deterministically from the seed, as fast as the
  machine allows, and `read_cameras()` renders on the caller's thread. Single-threaded: use it from one thread.
  For data generation and evaluation.

Both modes score the pick-and-place task (teleserver.sim.task) as it happens: the task monitor is updated every
control period (50 Hz) of simulated time, and `reset_scene(seed)` starts a new episode (robot at HOME, the block
drawn from the seed), so a policy or an operator driving the live server is scored like `policy eval`'s rollouts.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field, replace
from typing import Callable, Literal

import mujoco
import numpy as np

from teleserver.drivers.base import AppliedTarget, CameraFrame, DriverError, RobotDriver, RobotState, join_threads
from teleserver.drivers.target import OutOfRange, validate_target
from teleserver.haptics.calibration import ForceProfile, load_profile
from teleserver.robot import inspire_hand
from teleserver.robot.robot import joint_limits
from teleserver.sim.physics import MujocoSim, motor_values_from_sim
from teleserver.sim.render import CameraRig
from teleserver.sim.scene import CAMERAS, BlockSpec, SceneConfig
from teleserver.sim.task import EpisodeTask, TaskConfig, TaskMonitor, TaskResult, check_variant
from teleserver.timing import SYSTEM_CLOCK, Clock, Pacer

log = logging.getLogger(__name__)

MAX_SEED = 2**63 - 1  # the protocol's bound (SceneRequest.seed)


@dataclass(frozen=True)
class SimDriverConfig:
    mode: Literal["realtime", "lockstep"] = "realtime"
    seed: int = 0
    scene: SceneConfig = field(default_factory=SceneConfig)
    cameras: tuple[str, ...] = CAMERAS  # () disables rendering
    camera_rate_hz: float = 30.0  # realtime mode
    calibration: str = "sim_inspire"  # profile name or path: motor value -> N
    out_of_range: OutOfRange = "clamp"
    hand_speed: float = 1.0  # like SPEED_SET / 1000
    # Realtime: after a stall of the process (this VM shows ~150 ms ones), catch up at most this much simulated
    # time in one burst (~2 ms of CPU per 100 ms at 500 Hz); longer stalls are skipped, never raced.
    max_catch_up_s: float = 0.25
    task: TaskConfig = field(default_factory=TaskConfig)  # its fps is the task monitor's update rate

    def __post_init__(self) -> None:
        if self.mode not in ("realtime", "lockstep"):
            raise ValueError(f"mode must be 'realtime' or 'lockstep', got {self.mode!r}")
        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown:
            raise ValueError(f"unknown cameras {unknown}; available: {list(CAMERAS)}")
        if self.camera_rate_hz <= 0:
            raise ValueError("camera_rate_hz must be > 0")


@dataclass(frozen=True)
class SceneStatus:
    """The current episode of the task: its seed and block, simulated time since the reset, and the task check
    evaluated now (TaskResult: success, why not, the events' control steps since the reset)."""

    seed: int
    episode: int  # resets since the driver was made (0: the scene of connect())
    block: BlockSpec
    elapsed_s: float  # simulated [s]
    result: TaskResult
    task: EpisodeTask = field(default_factory=lambda: EpisodeTask("pick_place", 0))  # its variant and threshold


@dataclass
class SimStats:
    steps: int = 0
    targets: int = 0
    clamped_targets: int = 0
    rejected_targets: int = 0
    frames: int = 0
    late_bursts: int = 0  # realtime: times the physics thread fell more than max_catch_up_s behind
    dropped_sim_time_s: float = 0.0  # realtime: simulated time skipped to resynchronise after stalls


class SimDriver(RobotDriver):
    """`clock`: realtime mode's time source (the threads' pacing, the timestamps); a FakeClock makes the realtime
    threads run in lockstep with it (tests)."""

    def __init__(self, config: SimDriverConfig | None = None, clock: Clock = SYSTEM_CLOCK) -> None:
        self.config = config or SimDriverConfig()
        self.clock = clock
        self.profile: ForceProfile = load_profile(self.config.calibration)
        self._limits = joint_limits()
        self._sim: MujocoSim | None = None
        self._lock = threading.Lock()  # guards the physics state against the physics and camera threads
        self._lifecycle = threading.Lock()  # serialises connect / disconnect
        self._frames: dict[str, CameraFrame] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._rig: CameraRig | None = None  # lockstep: lives on the caller's thread
        self._physics_error: BaseException | None = None  # fatal: state and targets fail
        self._camera_error: BaseException | None = None  # cameras only: read_cameras fails, control goes on
        self._task: TaskMonitor | None = None  # guarded by _lock, like the physics it reads
        self._task_every = 1  # physics steps per monitor update (the task's control period)
        self._task_steps = 0  # physics steps since the episode's start
        self._episode = 0  # scene resets since the driver was made
        self.stats = SimStats()
        # Realtime cameras: called on the camera thread with each new set of frames (the simulator process JPEG-
        # encodes them there, so that no other thread waits for it). Must not raise; a failure stops the cameras.
        self.frames_callback: Callable[[dict[str, CameraFrame]], None] | None = None

    # -- RobotDriver ------------------------------------------------------------------------------------------
    @property
    def camera_names(self) -> tuple[str, ...]:
        return self.config.cameras

    @property
    def is_connected(self) -> bool:
        return self._sim is not None

    @property
    def sim(self) -> MujocoSim:
        """The physics (lockstep mode, or tests). Do not touch it from another thread in realtime mode."""
        if self._sim is None:
            raise DriverError("simulation driver is not connected")
        return self._sim

    def connect(self) -> None:
        with self._lifecycle:
            if self._sim is not None:
                return
            self._physics_error = self._camera_error = None
            self._install(self._new_sim(self.config.seed, self.config.task))

    def disconnect(self) -> None:
        with self._lifecycle:
            stuck = self._stop_threads()
            if self._rig is not None:
                self._rig.close()
                self._rig = None
            self._sim = None
            self._task = None
            self._frames = {}
            if stuck:
                raise DriverError(f"simulation threads did not stop within 5 s: {stuck}")

    def _install(self, sim: MujocoSim) -> None:
        """Make `sim` the simulation, a new task episode, and (realtime) start its threads. Holds _lifecycle."""
        with self._lock:
            self._sim = sim
            self._frames = {}
            self._start_task(sim)
        if self.config.mode == "realtime":
            stop = self._stop = threading.Event()  # a fresh event: a straggler of an old run stays stopped
            self._threads = [threading.Thread(target=self._physics_loop, args=(sim, stop), name="sim-physics",
                                              daemon=True)]
            if self.config.cameras:
                self._threads.append(threading.Thread(target=self._camera_loop, args=(sim, stop),
                                                      name="sim-cameras", daemon=True))
            for t in self._threads:
                t.start()

    def _stop_threads(self) -> list[str]:
        """Stop and join the realtime threads; the names of those that did not stop. Holds _lifecycle."""
        stuck = join_threads(self._stop, self._threads, 5.0)
        self._threads = []
        return stuck

    # -- the task's episodes ----------------------------------------------------------------------------------
    def _new_sim(self, seed: int, task: TaskConfig) -> MujocoSim:
        return MujocoSim(self.config.scene, seed, self.config.hand_speed, block_physics=task.episode(seed).block_physics)

    def scene(self) -> "SimDriver":
        return self

    def reset_scene(self, seed: int | None = None, task: str | None = None) -> SceneStatus:
        """A new episode: a fresh simulation with the robot at HOME, at rest, and the block drawn from `seed`
        (None: the current seed + 1), of the task variant `task` (None: the current one; teleserver.sim.task).
        The joints jump there: the caller (the server) holds control and resets its
        twin to the new state. Until the new simulation is in place `read_state` returns the old, frozen one;
        a target sent meanwhile is dropped with it. Realtime cameras: the first new frame comes after the
        renderer's set-up (~0.1-1 s); `read_cameras` returns {} until then."""
        with self._lifecycle:
            self._check()
            seed = self.config.seed + 1 if seed is None else seed
            if not 0 <= seed <= MAX_SEED:
                raise ValueError(f"seed must be in [0, {MAX_SEED}], got {seed}")
            task_cfg = self.config.task if task is None else replace(self.config.task, variant=check_variant(task))
            # Built first (~0.1 s), while the old simulation runs on: a failure here changes nothing.
            sim = self._new_sim(seed, task_cfg)
            stuck = self._stop_threads()
            if stuck:  # a thread that will not stop cannot be left running beside a new one: fail for good
                self._physics_error = DriverError(f"simulation threads did not stop within 5 s: {stuck}")
                raise self._physics_error
            self.config = replace(self.config, seed=seed, task=task_cfg)
            if self._rig is not None:  # lockstep: built on the old model (another block size)
                self._rig.close()
                self._rig = None
            self._episode += 1
            self._install(sim)
        return self.scene_status()

    def scene_status(self) -> SceneStatus:
        """The current episode's score (the block resting in the basket, released, after a lift: success)."""
        self._check()
        with self._lock:
            task, sim = self._task, self.sim
            assert task is not None
            return SceneStatus(self.config.seed, self._episode, sim.block, self._task_steps * sim.timestep,
                               task.result(), task.episode)

    def _start_task(self, sim: MujocoSim) -> None:
        self._task = TaskMonitor(sim, self.config.task)
        self._task_every = max(1, int(round(self.config.task.dt / sim.timestep)))  # physics steps per update
        self._task_steps = 0  # physics steps since the episode's start

    def _stepped(self, n: int) -> None:
        """After n physics steps (under _lock): a monitor update when a control period is complete, indexed by the
        control periods since the start (after a catch-up burst over several periods: one update, at its end)."""
        before, self._task_steps = self._task_steps, self._task_steps + n
        if self._task is not None and self._task_steps // self._task_every > before // self._task_every:
            self._task.step = self._task_steps // self._task_every - 1
            self._task.update()

    def send_target(self, q: np.ndarray) -> AppliedTarget:
        self._check()
        try:
            target, clamped = validate_target(q, self._limits, self.config.out_of_range)
        except Exception:
            self.stats.rejected_targets += 1
            raise
        with self._lock:
            self.sim.set_target(target)
            self.stats.targets += 1
            if clamped.any():
                self.stats.clamped_targets += 1
        return AppliedTarget(target, clamped, self._now_ns())

    def read_state(self) -> RobotState:
        self._check()
        with self._lock:  # built on demand (~50 us): the physics thread does no work nobody reads
            return self._snapshot(self.sim)

    def read_cameras(self) -> dict[str, CameraFrame]:
        self._check()
        if self._camera_error is not None:
            raise DriverError(f"camera rendering failed: {self._camera_error!r}") from self._camera_error
        if self.config.mode == "realtime":
            with self._lock:
                return dict(self._frames)
        if not self.config.cameras:
            return {}
        if self._rig is None:
            s = self.config.scene
            self._rig = CameraRig(self.sim.model, s.camera_height, s.camera_width, self.config.cameras)
        ts = self._now_ns()
        frames = {c: CameraFrame(c, ts, rgb) for c, rgb in self._rig.render_all(self.sim.data).items()}
        self.stats.frames += len(frames)
        return frames

    # -- lockstep ---------------------------------------------------------------------------------------------
    def step(self, seconds: float | None = None, steps: int | None = None) -> None:
        """Lockstep only: advance by `seconds` of simulated time (rounded to whole steps) or `steps` steps."""
        if self.config.mode != "lockstep":
            raise DriverError("step() is for lockstep mode; realtime mode steps on its own thread")
        if (seconds is None) == (steps is None):
            raise ValueError("give exactly one of seconds, steps")
        dt = self.sim.timestep
        n = steps if steps is not None else int(round(seconds / dt))
        if seconds is not None and abs(n * dt - seconds) > 1e-9:
            raise ValueError(f"seconds={seconds} is not a whole number of {dt} s physics steps")
        if n < 0:
            raise ValueError(f"cannot step backwards ({n} steps)")
        # Stepped one control period at a time so that the task monitor sees every one of them.
        sim, left = self.sim, n
        while left > 0:
            k = min(left, self._task_every - self._task_steps % self._task_every)
            sim.step(k)
            left -= k
            self._stepped(k)
        self.stats.steps += n

    # -- internals --------------------------------------------------------------------------------------------
    def _check(self) -> None:
        if self._physics_error is not None:
            raise DriverError(f"simulation physics thread failed: {self._physics_error!r}") from self._physics_error
        if self._sim is None:
            raise DriverError("simulation driver is not connected (use connect() or a with block)")

    def _now_ns(self) -> int:
        if self.config.mode == "lockstep" and self._sim is not None:
            return int(round(self._sim.time * 1e9))
        return self.clock.time_ns()

    def _snapshot(self, sim: MujocoSim) -> RobotState:
        """The state of `sim` now; timestamps in realtime mode are the wall clock at the read."""
        motor = motor_values_from_sim(sim, self.profile)
        return RobotState(
            timestamp_ns=self._now_ns(),
            q=sim.joint_positions(),
            dq=sim.joint_velocities(),
            motor_values=motor,
            fingertip_forces=self.profile.to_newtons(motor[list(inspire_hand.FORCE_DOF)]),
            contact_forces=sim.contact_forces(),
            objects=sim.object_poses(),
            sim_time=sim.time,
        )

    def _physics_loop(self, sim: MujocoSim, stop: threading.Event) -> None:
        """Simulated time follows the clock: each wake-up steps the physics as many whole steps as it is behind
        (several in one burst after a late wake-up), at most max_catch_up_s of them; the rest of a longer stall is
        skipped. The Pacer only wakes the thread when the next step is due: its grid is the simulation's (t0 + the
        simulated time), and after it resynchronises, or the catch-up skipped time, it is put back onto that grid."""
        dt = sim.timestep
        try:
            pacer = Pacer(1.0 / dt, self.clock)
            t0 = now = pacer.anchor_ns  # the clock [ns] at simulated time sim_t0
            sim_t0 = sim.time
            realign = False
            while not stop.is_set():
                behind = (now - t0) * 1e-9 - (sim.time - sim_t0)  # [s]
                n = int(behind / dt + 1e-6)  # (the tolerance: a step due exactly now is taken, as under a FakeClock)
                if n > 0:
                    if behind > self.config.max_catch_up_s:  # a stall: resynchronise instead of racing
                        self.stats.late_bursts += 1
                        skipped = behind - self.config.max_catch_up_s
                        self.stats.dropped_sim_time_s += skipped
                        t0 += round(skipped * 1e9)
                        n = int(self.config.max_catch_up_s / dt)
                        realign = True
                    with self._lock:
                        sim.step(n)
                        self.stats.steps += n
                        self._stepped(n)
                if realign:  # the next wake-up: when the next step is due
                    pacer.restart(t0 + round((sim.time - sim_t0) * 1e9))
                # Sleep until the next step is due.
                tick = pacer.wait(stop)
                if tick is None:
                    break
                now, realign = tick.deadline_ns + tick.lateness_ns, tick.resynced
        except BaseException as e:  # surfaced to callers by _check()
            log.exception("simulation physics thread failed")
            self._physics_error = e

    def _camera_thread_started(self) -> None:
        """Called first on the camera thread, before the renderer (and the renderer's own threads) exist."""

    def _camera_loop(self, sim: MujocoSim, stop: threading.Event) -> None:
        s = self.config.scene
        try:
            self._camera_thread_started()
            rig = CameraRig(sim.model, s.camera_height, s.camera_width, self.config.cameras)
        except BaseException as e:
            log.exception("camera rendering unavailable; control goes on without cameras")
            self._camera_error = e
            return
        data = mujoco.MjData(sim.model)
        pacer = Pacer(self.config.camera_rate_hz, self.clock)  # keeps the 30 Hz grid; resyncs a period behind
        try:
            while not stop.is_set():
                with self._lock:  # copy just what rendering needs; render outside the lock
                    data.qpos[:] = sim.data.qpos
                    data.time = sim.data.time
                    ts = self.clock.time_ns()
                mujoco.mj_kinematics(sim.model, data)
                mujoco.mj_camlight(sim.model, data)
                # Renderer.render() returns a new array each call: no copy needed.
                frames = {c: CameraFrame(c, ts, rgb) for c, rgb in rig.render_all(data).items()}
                with self._lock:
                    self._frames = frames
                    self.stats.frames += len(frames)
                if self.frames_callback is not None:
                    self.frames_callback(frames)
                pacer.wait(stop)
        except BaseException as e:
            log.exception("camera thread failed; control goes on without cameras")
            self._camera_error = e
        finally:
            rig.close()
