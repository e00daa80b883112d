"""Episodes of the pick-and-place task in the lockstep simulator: a controller in the loop, the task monitor,
and (optionally) the episode written as a recording in the same MCAP format as teleoperated ones.

Per control step k (t_k = k / fps): the robot state and the camera frames are read at t_k, the controller returns
the 13-joint set-point a_k, the driver applies it and the physics advances one control period. Recorded streams
carry t_k as their timestamps (robot state, set-point, cameras), so `policy.dataset.load_episode` at the task's
rate pairs observation k with action k exactly. Camera frames go through JPEG (the server's quality) both in the
file and on their way to the controller, so a policy sees at evaluation what it was trained on.
"""

from __future__ import annotations

import io
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol

import numpy as np
from PIL import Image

from teleserver.sim.task import EpisodeTask, TaskConfig, TaskResult
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.haptics.glove import force_to_duty
from teleproto.messages import CameraFrameMsg, HapticCommand, RobotStateMsg, Sequencer, TwinSetpoint
from teleserver.recording import topics as T
from teleserver.recording.recorder import Recorder, RecorderConfig, config_metadata, robot_metadata
from teleserver.provenance import provenance
from teleserver.robot.kinematics import link_poses
from teleserver.robot.robot import FINGERS, FLANGE, JOINT_NAMES, ROBOT, full_joint_positions
from teleserver.robot.transforms import matrix_to_quat
from teleserver.robot.urdf import to_urdf
from teleserver.sim.scene import CAMERAS, BlockSpec, SceneConfig


@dataclass(frozen=True)
class RolloutConfig:
    task: TaskConfig = field(default_factory=TaskConfig)
    cameras: tuple[str, ...] = CAMERAS
    camera_size: tuple[int, int] = (240, 320)  # (height, width) px rendered; the paper's 480x640 also works
    jpeg_quality: int = 80  # the server's

    def __post_init__(self) -> None:
        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown:
            raise ValueError(f"unknown cameras {unknown}; available: {list(CAMERAS)}")
        if min(self.camera_size) < 16:
            raise ValueError(f"camera_size {self.camera_size} too small (min 16x16)")
        if not 10 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [10, 100], got {self.jpeg_quality}")

    def scene(self) -> SceneConfig:
        return SceneConfig(camera_height=self.camera_size[0], camera_width=self.camera_size[1])


@dataclass
class Observation:
    step: int
    t_s: float  # s since the episode start
    q: np.ndarray  # (13,) rad, measured
    forces_n: np.ndarray  # (5,) N, fingertip forces (FINGERS order)
    images: dict[str, np.ndarray]  # camera -> (H, W, 3) uint8, after the JPEG round trip
    block: BlockSpec  # privileged: only the scripted demonstrator may look


class Controller(Protocol):
    name: str
    needs_images: bool

    def reset(self, block: BlockSpec, task: EpisodeTask) -> None:
        """A new episode; `block` and `task` (its drawn threshold) are privileged: only the scripted demonstrator
        may look."""

    def act(self, obs: Observation) -> np.ndarray: ...


@dataclass
class EpisodeRollout:
    seed: int
    controller: str
    result: TaskResult
    forces_n: np.ndarray  # (steps, 5) fingertip forces [N] at every step
    q: np.ndarray  # (steps, 13) measured joints [rad]
    actions: np.ndarray  # (steps, 13) set-points [rad]
    path: Path | None  # the recording, if one was written
    wall_s: float
    act_s: np.ndarray  # (steps,) seconds the controller took per step
    block: BlockSpec  # the episode's block (its seed's draw)


def _jpeg(rgb: np.ndarray, quality: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _unjpeg(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def recorder_metadata(config: RolloutConfig, extra: Callable[[], dict[str, dict[str, str]]] | None = None
                      ) -> Callable[[], dict[str, dict[str, str]]]:
    """The static metadata of a simulated episode's file: the robot, the task and rollout configuration."""
    from teleserver.haptics.calibration import load_profile

    profile = load_profile(SimDriverConfig().calibration)

    def meta() -> dict[str, dict[str, str]]:
        out = {"robot": robot_metadata("xarm7", "sim-lockstep", profile), "rollout": config_metadata(config),
               "software": provenance()}
        return out | (extra() if extra else {})

    return meta


class EpisodeRecorder:
    """Writes rollouts as recordings (one MCAP file each) through the server's own Recorder."""

    def __init__(self, directory: Path, config: RolloutConfig, operator_id: str,
                 extra_metadata: Callable[[], dict[str, dict[str, str]]] | None = None) -> None:
        self.operator_id = operator_id
        self.task = config.task.variant  # the recording's task id: datasets and exports select by it
        self._seed: int | None = None
        self._block: BlockSpec | None = None

        def episode_meta() -> dict[str, dict[str, str]]:
            b = self._block
            sim = {"seed": str(self._seed), "block": "" if b is None else
                   f"x={b.x:.6f} y={b.y:.6f} yaw={b.yaw:.6f} half_size={b.half_size:.6f}"}
            return {"sim": sim} | (extra_metadata() if extra_metadata else {})

        # Large queue: the lockstep loop produces faster than real time, and nothing may be dropped.
        self.recorder = Recorder(RecorderConfig(directory=Path(directory), queue_size=65536),
                                 recorder_metadata(config, episode_meta), to_urdf(ROBOT))
        self.seq = {k: Sequencer() for k in ("state", "setpoint", "expert", "camera", "haptics")}

    def start(self, seed: int, block: BlockSpec, t_ns: int) -> None:
        """`t_ns`: the episode's simulated time at its start [ns] (every record of the file is on that clock)."""
        self._seed, self._block = seed, block
        out = self.recorder.start(task=self.task, operator_id=self.operator_id, notes=f"seed={seed}", t_ns=t_ns)
        if not out.ok:
            raise RuntimeError(f"cannot record: {out.reason}")

    def stop(self, success: bool, notes: str, t_ns: int) -> Path:
        """`t_ns`: the simulated time at the end of the last control period [ns]."""
        out = self.recorder.stop(label="success" if success else "failure", notes=notes, t_ns=t_ns)
        if not out.ok:
            raise RuntimeError(f"recording failed: {out.reason}")
        if out.counters.get("dropped", 0):
            raise RuntimeError(f"recording dropped {out.counters['dropped']} messages")
        return Path(out.path)

    def close(self) -> None:
        self.recorder.close()


def run_episode(seed: int, controller: Controller, config: RolloutConfig = RolloutConfig(),
                recorder: EpisodeRecorder | None = None) -> EpisodeRollout:
    """One episode from `seed` (block pose and size) with `controller` in the loop."""
    record = recorder is not None
    render = record or controller.needs_images
    cams = config.cameras if render else ()
    task = config.task
    # The driver scores the task (its monitor is updated after every control period stepped).
    drv = SimDriver(SimDriverConfig(mode="lockstep", seed=seed, scene=config.scene(), cameras=cams, task=task))
    forces = np.zeros((task.steps, len(FINGERS)))
    qs = np.zeros((task.steps, len(JOINT_NAMES)))
    actions = np.zeros_like(qs)
    act_s = np.zeros(task.steps)
    path = None
    t_wall = time.perf_counter()
    with drv:
        sim = drv.sim
        episode_task = drv.scene_status().task
        controller.reset(sim.block, episode_task)
        # Every record of the file is stamped in simulated time, counted from the wall clock at the start (which
        # names the file). The episode ends once its last control period is simulated: one step after its data.
        base_ns = time.time_ns()
        step_ns = int(round(1e9 / task.fps))
        if record:
            recorder.start(seed, sim.block, base_ns)
        sim_steps = int(round(task.dt / sim.timestep))
        for k in range(task.steps):
            state = drv.read_state()
            frames = drv.read_cameras() if cams else {}
            jpegs = {c: _jpeg(f.rgb, config.jpeg_quality) for c, f in frames.items()}
            images = {c: _unjpeg(j) for c, j in jpegs.items()} if controller.needs_images else {}
            obs = Observation(k, k * task.dt, state.q, state.fingertip_forces, images, sim.block)
            t0 = time.perf_counter()
            a = np.asarray(controller.act(obs), dtype=float)
            act_s[k] = time.perf_counter() - t0
            applied = drv.send_target(a)
            forces[k], qs[k], actions[k] = state.fingertip_forces, state.q, applied.q
            if record:
                t_ns = base_ns + k * step_ns
                _record_step(recorder, t_ns, state, applied.q, jpegs, frames, controller.name, k,
                             getattr(controller, "expert_action", None))
            drv.step(steps=sim_steps)
        result = drv.scene_status().result
    if record:
        path = recorder.stop(result.success, f"seed={seed}; {result.reason}", base_ns + task.steps * step_ns)
    return EpisodeRollout(seed, controller.name, result, forces, qs, actions, path, time.perf_counter() - t_wall,
                          act_s, sim.block)


def _record_step(rec: EpisodeRecorder, t_ns: int, state, q_cmd: np.ndarray, jpegs: dict[str, bytes],
                 frames: dict, source: str, tick: int, expert_action: np.ndarray | None = None) -> None:
    """One step's records; `expert_action`: a noise-injected demonstrator's intended set-point (T.EXPERT_ACTION)."""
    r, seq = rec.recorder, rec.seq
    msg = RobotStateMsg(q=state.q, dq=state.dq, motor_values=state.motor_values,
                        fingertip_forces=state.fingertip_forces, contact_forces=state.contact_forces,
                        state_t_ns=t_ns, t_ns=t_ns, seq=seq["state"].next(),
                        objects={n: np.concatenate([p.position, p.quaternion]) for n, p in state.objects.items()})
    r.record(T.ROBOT_STATE, msg, t_ns)
    r.record(T.HAPTICS, HapticCommand(forces=state.fingertip_forces, duty=force_to_duty(state.fingertip_forces),
                                      state_t_ns=t_ns, t_ns=t_ns, seq=seq["haptics"].next()), t_ns)
    flange = link_poses(ROBOT, full_joint_positions(q_cmd))[FLANGE]
    driver = "policy" if source != "scripted" else "operator"
    r.record(T.SETPOINT, TwinSetpoint(q=q_cmd, source=driver, tick=tick, flange_position=flange[:3, 3],
                                      flange_quaternion=matrix_to_quat(flange[:3, :3]), driver=driver,
                                      t_ns=t_ns, seq=seq["setpoint"].next()), t_ns)
    if expert_action is not None:
        # the same arm as the set-point sent (the noise is in the hand only), so the same flange
        r.record(T.EXPERT_ACTION, TwinSetpoint(q=np.asarray(expert_action, dtype=float), source=driver, tick=tick,
                                               flange_position=flange[:3, 3],
                                               flange_quaternion=matrix_to_quat(flange[:3, :3]), driver=driver,
                                               t_ns=t_ns, seq=seq["expert"].next()), t_ns)
    for c, data in jpegs.items():
        h, w = frames[c].rgb.shape[:2]
        r.record(T.camera_topic(c), CameraFrameMsg(camera=c, width=w, height=h, jpeg=data, capture_t_ns=t_ns,
                                                   t_ns=t_ns, seq=seq["camera"].next()), t_ns)


def read_rows(path: Path) -> list[dict]:
    """The rows of a JSON-lines file of finished episodes (an interrupted run's resume point); none if it does not
    exist, and a last line cut short by the interruption is skipped."""
    import json

    rows = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows


class ScriptedController:
    """The scripted demonstrator as a rollout controller."""

    name = "scripted"
    needs_images = False

    def __init__(self, config=None, task: TaskConfig = TaskConfig(), scene: SceneConfig = SceneConfig()) -> None:
        from policy.scripted import ScriptedConfig, ScriptedPickPlace

        self.demo = ScriptedPickPlace(config or ScriptedConfig(), task, scene)

    def reset(self, block: BlockSpec, task: EpisodeTask | None = None) -> None:
        self.demo.reset(block, task=task)

    def act(self, obs: Observation) -> np.ndarray:
        return self.demo.act(obs.step, obs.q, obs.forces_n)

    @property
    def expert_action(self) -> np.ndarray | None:
        """With noise injection, the last step's intended set-point (recorded on T.EXPERT_ACTION, what training
        learns); else None (the set-point sent is what it learns)."""
        return self.demo.expert_action if self.demo.config.closure_noise > 0 else None


class ScriptedArmController:
    """A policy's hand on the scripted demonstrator's arm (`policy eval --arm scripted`): every set-point's seven arm
    joints are the demonstrator's, its six hand DoFs the policy's. The hand's skill alone, the arm's error taken
    away: the arm brings the hand to the block as in the demonstrations, so whether the block is grasped, lifted
    whole and placed is decided by the closure the policy chose. The policy still sees everything it was trained
    on (the cameras, the joints as measured, the forces) and its chunks still predict the arm; that part is unused."""

    needs_images = True

    def __init__(self, policy, config=None, task: TaskConfig = TaskConfig(), scene: SceneConfig = SceneConfig()
                 ) -> None:
        from policy.scripted import HAND, ScriptedConfig, ScriptedPickPlace

        self.policy, self._hand = policy, HAND
        self.demo = ScriptedPickPlace(config or ScriptedConfig(), task, scene)

    @property
    def name(self) -> str:
        return self.policy.name

    def reset(self, block: BlockSpec, task: EpisodeTask | None = None) -> None:
        self.policy.reset(block, task)
        self.demo.reset(block, task=task)

    def act(self, obs: Observation) -> np.ndarray:
        hand = np.asarray(self.policy.act(obs), dtype=float)[self._hand]
        q = np.array(self.demo.act(obs.step, obs.q, obs.forces_n), dtype=float)  # its arm tracks its own twin
        q[self._hand] = hand
        return q


__all__ = ["Controller", "EpisodeRecorder", "EpisodeRollout", "Observation", "RolloutConfig", "ScriptedArmController",
           "ScriptedController", "read_rows", "run_episode"]
