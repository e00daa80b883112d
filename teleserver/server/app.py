"""The teleoperation server: a digital twin at 120 Hz, decoupled from the robot's 30 Hz feedback.

Threads and loops (nothing blocking runs on the event loop):
- Zenoh's threads run the subscriber and queryable callbacks: decode + validate, then hand values over through
  latest-value slots (operator hand) or the thread-safe arbiter (control, presence). Bad messages are counted and
  dropped there.
- The asyncio loop runs three tasks: the 120 Hz tick (arbitration watchdog, clutch mapping, one IK step, safety
  filter, command to the driver, set-point publish), the 30 Hz state task (robot state, haptics, camera JPEGs;
  driver reads and JPEG encoding go to worker threads), and the 1 Hz status task.
- The driver runs its own threads (the simulator's physics and cameras).
"""

from __future__ import annotations

import asyncio
import io
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import zenoh

from teleserver.control.arbitration import Arbiter
from teleserver.control.blend import Blend
from teleserver.control.policy_source import PolicySetpoint, PolicySource
from teleserver.control.safety import SafetyFilter
from teleserver.drivers.base import CameraFrame, RobotDriver
from teleserver.haptics.glove import force_to_duty
from teleserver.protocol.keys import Keys, parse_key
from teleserver.protocol.messages import (
    CameraFrameMsg,
    ControlReply,
    ControlRequest,
    HapticCommand,
    Heartbeat,
    OperatorHand,
    PolicyAction,
    ProtocolError,
    RecordReply,
    RecordRequest,
    RobotStateMsg,
    SceneReply,
    SceneRequest,
    SequenceTracker,
    Sequencer,
    ServerStatus,
    TwinSetpoint,
)
from teleserver.recording import topics
from teleserver.recording.recorder import Recorder, config_metadata, robot_metadata
from teleserver.robot.robot import ROBOT
from teleserver.robot.transforms import matrix_to_quat
from teleserver.robot.urdf import to_urdf
from teleserver.server.config import ServerConfig
from teleserver.server.stats import RateMeter, Rolling
from teleserver.transport.session import open_session
from teleserver.transport.slots import Counters, LatestSlot, Stamped
from teleserver.twin.ik import TwinIK
from teleserver.twin.mapping import Clutch, fingers_to_hand_q, openxr_to_robot, quat_xyzw_to_matrix

log = logging.getLogger(__name__)

# The policy worker's accepted action chunks (interventions are on topics.CONTROL, the source of every tick on
# topics.SETPOINT).
MAX_POLICY_WORKERS = 16  # PolicySource instances kept (one per worker client id)


class _Drive(NamedTuple):
    """What produced this tick's set-point (before the safety filter)."""

    q: np.ndarray  # (13,) rad
    source: str  # the arbiter's source for this tick ("hold" if a policy fault held it here)
    drove: str | None  # "operator" | "policy" | None (holding still)
    first_obs_t_ns: int | None  # a chunk used for the first time: the observation it answers


@dataclass
class _Publishers:
    setpoint: zenoh.Publisher
    state: zenoh.Publisher
    haptics: zenoh.Publisher
    status: zenoh.Publisher
    cameras: dict[str, zenoh.Publisher]


def hand_pose_robot(hand: OperatorHand) -> np.ndarray:
    """The operator's wrist pose as a 4x4 in the robot base frame (change of basis for OpenXR input)."""
    if hand.frame == "openxr":
        return openxr_to_robot(hand.wrist_position, hand.wrist_quaternion)
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix(hand.wrist_quaternion)
    T[:3, 3] = hand.wrist_position
    return T


class TeleServer:
    def __init__(self, config: ServerConfig, driver: RobotDriver, session: zenoh.Session | None = None) -> None:
        self.config = config
        self.driver = driver
        self.keys = Keys(config.robot)
        self._session = session
        self._owns_session = session is None
        self.arbiter = Arbiter(config.arbiter)
        self.safety = SafetyFilter(config.safety)
        self.clutch = Clutch(config.clutch)
        self.twin: TwinIK | None = None
        self.counters = Counters()
        # One latest-value slot per operator client: a second headset streaming fast can never supersede the
        # holder's newest target (the tick only reads the holder's slot).
        self.hand_slots: dict[str, LatestSlot[OperatorHand]] = {}
        self._hand_seq: dict[str, SequenceTracker] = {}  # per operator client: drop stale (reordered, duplicate)
        self._hand_seq_lock = threading.Lock()
        self.tick = 0
        self._cmd: np.ndarray | None = None  # last command handed to the driver (13,)
        self._hand: Stamped[OperatorHand] | None = None
        self._following = False
        self._control_seen: tuple[str, str | None, str] | None = None
        self._seq = {name: Sequencer() for name in ("setpoint", "state", "haptics", "status", "camera")}
        self._last_frame_ns: dict[str, int] = {}
        self.tick_lateness_ms = Rolling()
        self.tick_compute_ms = Rolling()
        self.operator_to_command_ms = Rolling()  # client timestamp -> command handed to the driver
        self.operator_one_way_ms = Rolling()  # client timestamp -> decoded in the server's callback
        self.hand_wait_ms = Rolling()  # decoded -> picked up by a tick (the wait for the next tick)
        self.tick_to_command_ms = Rolling()  # tick start -> command handed to the driver
        self.rates = {name: RateMeter() for name in ("tick", "state", "operator_hand", "camera")}
        self.recorder: Recorder | None = None
        self._changes_recorded = 0
        self.haptics_enabled = config.haptics_enabled  # the glove feedback switch (RecordRequest.haptics flips it)
        # The policy source: chunks per worker (Zenoh's threads offer, the tick reads), the handover blend.
        self.policy_sources: dict[str, PolicySource] = {}
        self._policy_lock = threading.Lock()
        self._blend: Blend | None = None
        self._drove: str | None = None  # who produced the previous tick's set-point ("operator" | "policy" | None)
        self._last_driver: str | None = None  # the last one that did (holds in between do not count)
        self._policy_since_ns: int | None = None  # when the policy got control (the first-chunk timeout)
        self.policy_obs_to_setpoint_ms = Rolling()  # observation (state_t_ns) -> first set-point from its chunk
        self.policy_first_setpoints: deque[tuple[int, int]] = deque(maxlen=4096)  # (obs_t_ns, set-point t_ns)
        self.rates["policy_action"] = RateMeter()
        self._resetting = False  # a scene reset in progress: the tick commands nothing, the state task waits
        self._reset_lock = asyncio.Lock()  # one reset at a time
        self._scene_epoch_ns = 0  # the last scene reset: chunks answering older observations are stale
        self._loop: asyncio.AbstractEventLoop | None = None
        self.started = asyncio.Event()

    # -- Zenoh callbacks (Zenoh's threads: never block) ------------------------------------------------------
    def _reject(self, stream: str, err: Exception) -> None:
        kind = type(err).__name__
        self.counters.add(f"rejected.{stream}.{kind}")
        self.counters.add("rejected")
        log.debug("dropped %s message: %s", stream, err)

    def _on_hand(self, sample: zenoh.Sample) -> None:
        try:
            hand = OperatorHand.decode(sample.payload.to_bytes())
        except ProtocolError as e:
            return self._reject("operator_hand", e)
        now = time.time_ns()
        with self._hand_seq_lock:
            tracker = self._hand_seq.setdefault(hand.client_id, SequenceTracker())
            fresh = tracker.observe(hand.seq, hand.t_ns)
        if not fresh:  # a duplicate, or older than one already applied: a newer target must never be undone
            self.counters.add("dropped.operator_hand.stale")
            return
        self.counters.add("received.operator_hand")
        self.rates["operator_hand"].tick()
        self.operator_one_way_ms.add((now - hand.t_ns) / 1e6)
        self.arbiter.seen(hand.client_id, "operator", now)
        if hand.client_id != self.arbiter.state[1]:
            self.counters.add("ignored.operator_hand_not_holder")  # kept in its own slot, never applied
        slot = self.hand_slots.get(hand.client_id)
        if slot is None:
            with self._hand_seq_lock:
                slot = self.hand_slots.setdefault(hand.client_id, LatestSlot())
        slot.put(hand)
        self._record(topics.OPERATOR_HAND, hand, now)

    def _on_heartbeat(self, sample: zenoh.Sample) -> None:
        try:
            hb = Heartbeat.decode(sample.payload.to_bytes())
        except ProtocolError as e:
            return self._reject("heartbeat", e)
        info = parse_key(str(sample.key_expr))
        if info is None or not info.args or info.args[0] != hb.client_id:
            return self._reject("heartbeat", ValueError("client id of key and payload differ"))
        self.counters.add("received.heartbeat")
        self.arbiter.seen(hb.client_id, hb.role, time.time_ns())

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        info = parse_key(str(sample.key_expr))
        if info is None or len(info.args) != 2:
            return self._reject("liveliness", ValueError(f"unexpected token key {sample.key_expr}"))
        role, client_id = info.args
        alive = sample.kind == zenoh.SampleKind.PUT
        change = self.arbiter.liveliness(client_id, role, alive, time.time_ns())
        self.counters.add("liveliness.appeared" if alive else "liveliness.vanished")
        if change is not None:
            log.warning("control: %s", change.reason)

    def _on_policy_action(self, sample: zenoh.Sample) -> None:
        """An action chunk: validated, stale / out-of-order ones ignored; a bad one from the policy in control holds."""
        now = time.time_ns()
        try:
            msg = PolicyAction.decode(sample.payload.to_bytes())
        except ProtocolError as e:
            self._reject("policy_action", e)
            # Only policy workers publish here (access control enforces it in deployments): hold, to be safe.
            return self._policy_fault(None, f"undecodable action chunk ({e})", now)
        self.arbiter.seen(msg.client_id, "policy", now)
        if msg.obs_t_ns < self._scene_epoch_ns:  # planned for the scene before the last reset
            self.counters.add("dropped.policy_action.stale")
            return
        with self._policy_lock:
            src = self.policy_sources.get(msg.client_id)
            if src is None:
                if len(self.policy_sources) >= MAX_POLICY_WORKERS:
                    return self._reject("policy_action", ValueError(f"more than {MAX_POLICY_WORKERS} policy workers"))
                src = self.policy_sources[msg.client_id] = PolicySource(self.config.policy)
        offer = src.offer(msg, now)
        if offer.kind == "accepted":
            self.counters.add("received.policy_action")
            self.rates["policy_action"].tick()
            self._record(topics.POLICY_ACTION, msg, now)
        elif offer.kind == "invalid":
            self.counters.add("rejected.policy_action.invalid")
            self.counters.add("rejected")
            log.debug("invalid action chunk from %s: %s", msg.client_id, offer.reason)
            self._policy_fault(msg.client_id, f"invalid action chunk ({offer.reason})", now)
        else:
            self.counters.add(f"dropped.policy_action.{offer.kind}")

    def _policy_fault(self, client_id: str | None, why: str, now_ns: int) -> None:
        """Hold if the policy in control (or, client_id None, whichever policy is) misbehaved; any thread."""
        pid = self.arbiter.policy
        if self.arbiter.state[0] != "policy" or (client_id is not None and client_id != pid):
            return
        change = self.arbiter.fault_hold(f"policy {pid}: {why}"[:1000], now_ns)
        if change is not None:
            self.counters.add("policy.fault_holds")
            log.warning("control: %s", change.reason)

    def _decode_query(self, query: zenoh.Query, cls: type, stream: str):
        """A query's payload decoded as `cls`, or the error (counted) when it cannot be."""
        try:
            payload = query.payload
            if payload is None:
                raise ValueError(f"{stream} request without payload")
            return cls.decode(payload.to_bytes())
        except (ProtocolError, ValueError) as e:
            self._reject(stream, e)
            return e

    def _on_control(self, query: zenoh.Query) -> None:
        req = self._decode_query(query, ControlRequest, "control")
        if isinstance(req, Exception):
            source, holder, _ = self.arbiter.state
            reply = ControlReply(ok=False, action="", source=source, holder=holder,
                                 reason=f"invalid request: {req}"[:1000])
        else:
            self.counters.add("received.control")
            d = self.arbiter.request(req.client_id, req.action, req.source, time.time_ns())
            reply = ControlReply(ok=d.ok, action=d.action, source=d.source, holder=d.holder, reason=d.reason)
            log.info("control request %s/%s from %s: %s (%s)", req.action, req.source, req.client_id,
                     "ok" if d.ok else "refused", d.reason)
        query.reply(self.keys.control, reply.encode())

    def _on_record(self, query: zenoh.Query) -> None:
        """Recorder requests (Zenoh's thread; waits for the recorder thread, never for the event loop)."""
        r = self.recorder
        assert r is not None
        req = self._decode_query(query, RecordRequest, "record")
        if isinstance(req, Exception):
            out, action, why = r.status(), "", f"invalid request: {req}"
        else:
            self.counters.add("received.record")
            if req.haptics is not None:
                self.set_haptics(req.haptics == "on", by=req.client_id)
            conditions = {"haptic_feedback": "on" if self.haptics_enabled else "off"}
            out = {"start": lambda: r.start(req.task, req.operator_id, req.notes, req.operator_group or "",
                                            conditions),
                   "stop": lambda: r.stop(req.label, req.notes or None),
                   "label": lambda: r.label(req.label, req.notes or None),
                   "status": r.status}[req.action]()
            action, why = req.action, out.reason
            log.info("record %s from %s: %s", req.action, req.client_id, out.reason)
        ok = out.ok and not isinstance(req, Exception)
        reply = RecordReply(ok=ok, action=action, recording=out.recording, episode_id=out.episode_id, path=out.path,
                            counters=out.counters | {"haptics_on": int(self.haptics_enabled)}, reason=why[:1000])
        query.reply(self.keys.recorder, reply.encode())

    def _on_scene(self, query: zenoh.Query, resets: bool) -> None:
        """Scene requests (Zenoh's thread, never blocked): `status` is answered here; a `reset` (on the reset key
        only) runs on the event loop between two ticks, which replies when it is done."""
        key = self.keys.scene_reset if resets else self.keys.scene_status
        req = self._decode_query(query, SceneRequest, "scene")
        if isinstance(req, Exception):
            return query.reply(key, SceneReply(ok=False, action="", reason=f"invalid request: {req}"[:1000]).encode())
        why = self._scene_refusal(req, resets)
        if why:
            self.counters.add(f"refused.scene_{req.action}")
            return query.reply(key, SceneReply(ok=False, action=req.action, reason=why[:1000]).encode())
        self.counters.add(f"received.scene_{req.action}")
        if req.action == "status":
            return query.reply(key, self._scene_reply("status", self.driver.scene_status(),  # type: ignore
                                                      "episode in progress").encode())
        assert self._loop is not None
        # The coroutine holds the query until it replies (a Zenoh query may be answered after its callback).
        asyncio.run_coroutine_threadsafe(self._reset_and_reply(query, key, req), self._loop)

    def _scene_refusal(self, req: SceneRequest, resets: bool) -> str:
        """Why a scene request is refused ("" if it is not)."""
        if not callable(getattr(self.driver, "reset_scene", None)):
            return (f"the {getattr(self.driver, 'name', 'robot')} driver has no scene to reset or score (a simulation "
                    "feature)")
        if req.action != "reset":
            return ""
        if not resets:
            return f"resets go to {self.keys.scene_reset} (operators only); this key answers status"
        if self.twin is None:
            return "the server is starting"
        holder = self.arbiter.state[1]
        if holder is not None and holder != req.client_id:
            return f"{holder} holds control: only the holder (or anyone while nobody holds it) may reset the scene"
        if self.recorder is not None and self.recorder.recording:
            return "an episode is being recorded: stop it first (a recording must not contain a teleport)"
        return ""

    @staticmethod
    def _scene_reply(action: str, st, why: str) -> SceneReply:
        b, r = st.block, st.result
        events = {k: v for k, v in vars(r.events).items() if v is not None}
        return SceneReply(ok=True, action=action, reason=why, seed=st.seed, episode=st.episode,
                          block=np.array([b.x, b.y, b.yaw, b.half_size]), elapsed_s=max(0.0, st.elapsed_s),
                          success=r.success, result=r.reason[:1000], events=events)

    async def _reset_and_reply(self, query: zenoh.Query, key: str, req: SceneRequest) -> None:
        try:
            st = await self._reset_scene(req.client_id, req.seed)
            reply = self._scene_reply("reset", st, f"scene reset by {req.client_id}; control held")
        except Exception as e:  # a bad seed, a driver failure: say so; control stays held
            self.counters.add("errors.scene")
            log.exception("scene reset failed")
            reply = SceneReply(ok=False, action="reset", reason=f"scene reset failed: {e!r}"[:1000])
        try:
            query.reply(key, reply.encode())
        except Exception as e:  # the client gave up waiting, or the session is closing
            log.debug("scene reply not sent: %s", e)

    async def _reset_scene(self, client_id: str, seed: int | None):
        """On the event loop, one at a time: hold, reset the simulation, put the twin (and every source's state)
        where the robot now is. The tick sends nothing meanwhile, so no target of the old scene reaches the new
        one, and policy chunks answering an observation from before the reset are dropped as stale."""
        assert self.twin is not None
        async with self._reset_lock:
            self.arbiter.request(client_id, "hold", None, time.time_ns())
            self._record_control_changes()
            self._resetting = True
            try:
                st = await asyncio.to_thread(self.driver.reset_scene, seed)  # type: ignore[attr-defined]
                self._scene_epoch_ns = time.time_ns()
                q0 = (await asyncio.to_thread(self.driver.read_state)).q
            finally:
                self._resetting = False
            self.twin.reset(q0)
            self.clutch.disengage()
            self._following, self._control_seen, self._hand = False, None, None
            self._cmd, self._blend, self._drove = q0.copy(), None, None
            with self._policy_lock:
                for src in self.policy_sources.values():
                    src.reset()  # their chunks answer observations of the old scene
            self._last_frame_ns.clear()
        self.counters.add("scene.resets")
        b = st.block
        log.info("scene reset by %s: seed %d, block at (%.3f, %.3f) m, yaw %.2f rad, half edge %.3f m", client_id,
                 st.seed, b.x, b.y, b.yaw, b.half_size)
        self._record(topics.EPISODE, {"event": "scene_reset", "seed": st.seed, "by": client_id,
                                      "block": {"x": b.x, "y": b.y, "yaw": b.yaw, "half_size": b.half_size}})
        return st

    def set_haptics(self, enabled: bool, by: str = "") -> None:
        """Switch the glove feedback on / off (any thread). A change mid-episode is recorded as an episode event."""
        if enabled == self.haptics_enabled:
            return
        self.haptics_enabled = enabled
        state = "on" if enabled else "off"
        self.counters.add(f"haptics.switched_{state}")
        log.info("haptic feedback %s (by %s)", state, by or "server")
        self._record(topics.EPISODE, {"event": "haptics", "haptic_feedback": state, "by": by})

    def _record(self, topic: topics.Topic, item: object, log_time_ns: int | None = None) -> None:
        if self.recorder is not None:
            self.recorder.record(topic, item, log_time_ns)  # type: ignore[arg-type]

    def _static_metadata(self) -> dict[str, dict[str, str]]:
        import importlib.metadata as md
        import platform

        from teleserver import __version__

        profile = getattr(self.driver, "profile", None)
        versions = {"teleserver": __version__, "python": platform.python_version()}
        for pkg in ("mujoco", "placo", "eclipse-zenoh", "mcap", "numpy"):
            try:
                versions[pkg] = md.version(pkg)
            except md.PackageNotFoundError:
                pass
        from teleserver.protocol.messages import SCHEMA_VERSION

        versions["protocol_schema_version"] = str(SCHEMA_VERSION)
        return {
            "robot": robot_metadata(self.config.robot, getattr(self.driver, "name", type(self.driver).__name__),
                                    profile),
            "config": config_metadata(self.config),
            "software": versions,
        }

    # -- the 120 Hz tick -----------------------------------------------------------------------------------------
    def step(self, now_ns: int) -> np.ndarray:
        """One control tick: arbitration, mapping, IK, safety, command, set-point. Returns the command (13,)."""
        assert self.twin is not None and self._cmd is not None
        if self._resetting:  # the scene is being replaced (held): nothing to command, nothing to publish
            return self._cmd
        change = self.arbiter.check(now_ns)
        if change is not None:
            log.warning("control: %s", change.reason)
        self._record_control_changes()
        control = self.arbiter.state
        source, holder, _ = control
        slot = self.hand_slots.get(holder) if holder is not None else None
        new = slot.take_new() if slot is not None else None
        if new is not None:
            self._hand = new
        hand = self._hand if self._hand is not None and self._hand.value.client_id == holder else None
        fresh = hand is not None and now_ns - hand.received_ns <= self.config.arbiter.silence_timeout_s * 1e9
        following = (source == "operator" and fresh and hand is not None and hand.value.client_id == holder
                     and hand.value.engaged)
        target = hand_q = None
        if following:
            assert hand is not None
            pose = hand_pose_robot(hand.value)
            if not self._following or control != self._control_seen:
                # Engage (or re-engage after any change of control): anchor at the current set-point: no jump.
                self.clutch.engage(pose, self.twin.flange_pose())
            target = self.clutch.target(pose)
            hand_q = fingers_to_hand_q(hand.value.flexion, hand.value.thumb_abduction)
        elif self._following:
            # Clutch released, hold or silence: freeze the set-point where it is (drop the IK target).
            self.clutch.disengage()
            self.twin.reset(self.twin.q)
        self._following, self._control_seen = following, control
        drive = self._drive(self.twin.step(target, hand_q), source, following, now_ns)
        source = drive.source
        safe = self.safety.filter(self._cmd, drive.q)
        if drive.drove != "operator":
            if not np.array_equal(self.twin.q, safe.q):  # policy or hold: the twin is what the robot is told,
                self.twin.reset(safe.q)  # so an operator taking over anchors the clutch there
        elif safe.rejected or safe.clamped.any():
            # Keep the twin on what the robot is actually told; it keeps tracking the operator's target (a target
            # outside the workspace is simply not followed until the hand comes back).
            self.twin.sync(safe.q)
        self._cmd = safe.q
        self.driver.send_target(safe.q)
        if following and new is not None:
            sent_ns = time.time_ns()
            self.operator_to_command_ms.add((sent_ns - new.value.t_ns) / 1e6)
            self.hand_wait_ms.add((now_ns - new.received_ns) / 1e6)
            self.tick_to_command_ms.add((sent_ns - now_ns) / 1e6)
        T = self.twin.flange_pose()
        msg = TwinSetpoint(q=safe.q, source=source, tick=self.tick, flange_position=T[:3, 3],
                           flange_quaternion=matrix_to_quat(T[:3, :3]), seq=self._seq["setpoint"].next())
        self._pubs.setpoint.put(msg.encode())
        self._record(topics.SETPOINT, msg)
        if drive.first_obs_t_ns is not None:
            self.policy_obs_to_setpoint_ms.add((msg.t_ns - drive.first_obs_t_ns) / 1e6)
            self.policy_first_setpoints.append((drive.first_obs_t_ns, msg.t_ns))
        self.tick += 1
        return safe.q

    def _drive(self, q_twin: np.ndarray, source: str, following: bool, now_ns: int) -> _Drive:
        """The set-point wanted this tick: the twin's while the operator follows, the policy's chunk (interpolated
        at now) while the policy is the source, else the current set-point (hold still). When the source producing
        it changes to the policy, or from the policy back to the operator, it is blended from the current
        set-point over `policy.blend_s`. A policy fault (horizon exceeded, no chunk in time) holds here."""
        cfg = self.config.policy
        assert self._cmd is not None
        q, drove, first_obs = (q_twin, "operator", None) if following else (self._cmd, None, None)
        if source != "policy":
            self._policy_since_ns = None
        else:
            if self._policy_since_ns is None:
                self._policy_since_ns = now_ns
            pid = self.arbiter.policy
            with self._policy_lock:
                src = self.policy_sources.get(pid) if pid is not None else None
            sp = src.setpoint(now_ns) if src is not None else PolicySetpoint(None)
            fault = sp.fault
            if sp.q is None and not fault and now_ns - self._policy_since_ns > cfg.first_chunk_timeout_s * 1e9:
                fault = f"no action chunk covering now within {cfg.first_chunk_timeout_s:g} s of taking control"
            if fault:
                self.counters.add("policy.horizon_exceeded" if "horizon" in fault else "policy.no_chunk")
                self._policy_fault(pid, fault, now_ns)
                self._record_control_changes()
                source = "hold"
            elif sp.q is not None:
                q, drove = sp.q, "policy"
                first_obs = sp.obs_t_ns if sp.first_use else None
        if drove is not None and drove != self._drove and (drove == "policy" or self._last_driver == "policy"):
            # A handover: start from where the robot is told to be now (operator -> policy, policy -> operator,
            # the policy resuming after a hold). Hold -> operator needs none: the clutch anchors at the set-point.
            self._blend = Blend(self._cmd, now_ns, cfg.blend_s) if cfg.blend_s > 0 else None
            self.counters.add(f"policy.handovers_to_{drove}")
        if drove is None or (self._blend is not None and self._blend.done(now_ns)):
            self._blend = None
        if self._blend is not None:
            q = self._blend.apply(q, now_ns)
        self._drove = drove
        self._last_driver = drove or self._last_driver
        return _Drive(q, source, drove, first_obs)

    def _record_control_changes(self) -> None:
        """Every change of control (engage, hold, take-over, ...) goes into the recording: interventions."""
        new = self.arbiter.change_count - self._changes_recorded
        if new <= 0:
            return
        for c in list(self.arbiter.changes)[-min(new, len(self.arbiter.changes)):]:
            self._record(topics.CONTROL, {"t_ns": c.t_ns, "source": c.source, "holder": c.holder, "reason": c.reason},
                         c.t_ns)
        self._changes_recorded = self.arbiter.change_count

    async def _tick_loop(self) -> None:
        period = 1.0 / self.config.rate_hz
        next_t = time.perf_counter()
        while True:
            now = time.perf_counter()
            self.tick_lateness_ms.add((now - next_t) * 1e3)
            try:
                self.step(time.time_ns())
            except Exception:  # a bug must not kill control silently: count, log, keep ticking (holding)
                self.counters.add("errors.tick")
                log.exception("tick failed")
            self.tick_compute_ms.add((time.perf_counter() - now) * 1e3)
            self.rates["tick"].tick()
            next_t += period
            if next_t < time.perf_counter() - period:  # fell a whole period behind: resynchronise
                self.counters.add("tick.resync")
                next_t = time.perf_counter()
            await asyncio.sleep(max(0.0, next_t - time.perf_counter()))

    # -- the 30 Hz state task ----------------------------------------------------------------------------------
    async def _state_loop(self) -> None:
        period = 1.0 / self.config.state_rate_hz
        next_t = time.perf_counter()
        while True:
            try:
                await self._publish_state()
            except Exception:
                self.counters.add("errors.state")
                log.exception("state publishing failed")
            next_t += period
            if next_t < time.perf_counter() - period:
                next_t = time.perf_counter()
            await asyncio.sleep(max(0.0, next_t - time.perf_counter()))

    async def _publish_state(self) -> None:
        if self._resetting:
            return
        state = await asyncio.to_thread(self.driver.read_state)
        if self._resetting or state.timestamp_ns < self._scene_epoch_ns:  # read from the scene being replaced
            return
        self.rates["state"].tick()
        state_msg = RobotStateMsg(
            q=state.q, dq=state.dq, motor_values=state.motor_values, fingertip_forces=state.fingertip_forces,
            contact_forces=state.contact_forces, state_t_ns=state.timestamp_ns, seq=self._seq["state"].next(),
            objects={n: np.concatenate([p.position, p.quaternion]) for n, p in state.objects.items()} or None,
        )
        self._pubs.state.put(state_msg.encode())
        forces = state.fingertip_forces
        # Feedback off (a study condition): the glove key carries zeros (glove shims brake on forces or duty); the
        # measured forces stay in the robot state, published and recorded as always.
        on = self.haptics_enabled
        haptic = HapticCommand(forces=forces if on else np.zeros(len(forces)),
                               duty=force_to_duty(forces) if on else np.zeros(len(forces)),
                               state_t_ns=state.timestamp_ns, seq=self._seq["haptics"].next())
        self._pubs.haptics.put(haptic.encode())
        self._record(topics.ROBOT_STATE, state_msg)
        self._record(topics.HAPTICS, haptic)
        if self.config.publish_cameras and self.driver.camera_names:
            frames = await asyncio.to_thread(self._encode_new_frames)
            for name, (msg, data) in frames.items():
                self._pubs.cameras[name].put(data)
                self._record(topics.camera_topic(name), msg)
                self.rates["camera"].tick()

    def _encode_new_frames(self) -> dict[str, tuple[CameraFrameMsg, bytes]]:
        """Worker thread: JPEG-encode frames not sent yet."""
        from PIL import Image

        try:
            frames: dict[str, CameraFrame] = self.driver.read_cameras()
        except Exception as e:
            self.counters.add("errors.camera")
            log.debug("cameras unavailable: %s", e)
            return {}
        out = {}
        for name, f in frames.items():
            if self._last_frame_ns.get(name) == f.timestamp_ns:
                continue
            self._last_frame_ns[name] = f.timestamp_ns
            buf = io.BytesIO()
            Image.fromarray(f.rgb).save(buf, format="JPEG", quality=self.config.jpeg_quality)
            h, w = f.rgb.shape[:2]
            msg = CameraFrameMsg(camera=name, width=w, height=h, jpeg=buf.getvalue(), capture_t_ns=f.timestamp_ns,
                                 seq=self._seq["camera"].next())
            out[name] = (msg, msg.encode())
        return out

    # -- status ---------------------------------------------------------------------------------------------
    def status(self) -> ServerStatus:
        source, holder, reason = self.arbiter.state
        lat = {}
        for name, roll in (("tick_lateness", self.tick_lateness_ms), ("tick_compute", self.tick_compute_ms),
                           ("operator_to_command", self.operator_to_command_ms),
                           ("operator_one_way", self.operator_one_way_ms), ("hand_wait", self.hand_wait_ms),
                           ("tick_to_command", self.tick_to_command_ms),
                           ("policy_obs_to_setpoint", self.policy_obs_to_setpoint_ms)):
            for k, v in roll.percentiles().items():
                lat[f"{name}_{k}"] = v
        counters = self.counters.snapshot()
        sc = self.safety.counters
        counters |= {f"safety.{k}": int(v) for k, v in vars(sc).items()}
        health = getattr(self.driver, "health", None)
        if callable(health):  # hardware parts: comms, error and status bits (non-blocking)
            reason = f"{reason} | " + "; ".join(f"{k}: {v}" for k, v in health().items())
        driver_counters = getattr(self.driver, "counters", None)
        if callable(driver_counters):
            counters |= {f"driver.{k}": int(v) for k, v in driver_counters().items()}
        shaped = getattr(self._session, "counters", None)  # ShapedSession (--inject): faults.<stream>.<counter>
        if callable(shaped):
            counters |= {k: int(v) for k, v in shaped().items()}
        counters["hand.superseded"] = sum(slot.superseded for slot in list(self.hand_slots.values()))
        with self._hand_seq_lock:
            for cid, tr in self._hand_seq.items():
                counters[f"seq.{cid}.lost"] = tr.lost
                counters[f"seq.{cid}.reordered"] = tr.reordered
                counters[f"seq.{cid}.duplicates"] = tr.duplicates
        with self._policy_lock:
            for src in self.policy_sources.values():  # summed over workers: the status table is bounded
                for kind, n in src.counts.items():
                    counters[f"policy.chunks_{kind}"] = counters.get(f"policy.chunks_{kind}", 0) + n
        counters["tick"] = self.tick
        counters["haptics.enabled"] = int(self.haptics_enabled)
        if self.recorder is not None:
            counters["recorder.recording"] = int(self.recorder.recording)
            counters["recorder.dropped"] = self.recorder.dropped_total
            counters["recorder.errors"] = self.recorder.errors
            if self.recorder.last_error and not self.recorder.recording:
                reason = f"{reason} | recorder: {self.recorder.last_error}"
        return ServerStatus(source=source, holder=holder, rates_hz={k: r.rate() for k, r in self.rates.items()},
                            latencies_ms=lat, counters=counters, message=reason[:4000],
                            seq=self._seq["status"].next())

    async def _status_loop(self) -> None:
        while True:
            await asyncio.sleep(1.0 / self.config.status_rate_hz)
            try:
                st = self.status()
                self._pubs.status.put(st.encode())
                self._record(topics.STATUS, st)
            except Exception:
                self.counters.add("errors.status")
                log.exception("status publishing failed")

    # -- lifecycle ----------------------------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> None:
        """Run until `stop` is set; then stop every task, undeclare, close the session and the driver."""
        self._loop = asyncio.get_running_loop()
        await asyncio.to_thread(self.driver.connect)
        self.recorder = Recorder(self.config.recorder, self._static_metadata, to_urdf(ROBOT))
        try:
            if self._session is None:
                self._session = await asyncio.to_thread(open_session, self.config.transport)
            s, k = self._session, self.keys
            drop, rt = zenoh.CongestionControl.DROP, zenoh.Priority.REAL_TIME
            self._pubs = _Publishers(
                setpoint=s.declare_publisher(k.setpoint, congestion_control=drop, priority=rt, express=True),
                state=s.declare_publisher(k.robot_state, congestion_control=drop, priority=rt, express=True),
                haptics=s.declare_publisher(k.haptics, congestion_control=drop, priority=rt, express=True),
                status=s.declare_publisher(k.status),
                cameras={c: s.declare_publisher(k.camera(c), congestion_control=drop, priority=zenoh.Priority.DATA)
                         for c in self.driver.camera_names},
            )
            decls = [
                s.declare_subscriber(k.operator_hand, self._on_hand),
                s.declare_subscriber(k.heartbeat_any, self._on_heartbeat),
                s.declare_subscriber(k.policy_action, self._on_policy_action),
                s.liveliness().declare_subscriber(k.liveliness_any, self._on_liveliness, history=True),
                s.declare_queryable(k.control, self._on_control),
                s.declare_queryable(k.recorder, self._on_record),
            ]
            q0 = (await asyncio.to_thread(self.driver.read_state)).q
            self.twin = TwinIK(self.config.twin, q0=q0)
            self._cmd = self.twin.q
            decls += [s.declare_queryable(k.scene_reset, lambda q: self._on_scene(q, resets=True)),
                      s.declare_queryable(k.scene_status, lambda q: self._on_scene(q, resets=False))]
            tasks = [asyncio.create_task(c, name=n) for n, c in (
                ("tick", self._tick_loop()), ("state", self._state_loop()), ("status", self._status_loop()))]
            self.started.set()
            try:
                await stop.wait()
            finally:
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
                for d in decls:
                    d.undeclare()
                for p in (self._pubs.setpoint, self._pubs.state, self._pubs.haptics, self._pubs.status,
                          *self._pubs.cameras.values()):
                    p.undeclare()
        finally:
            await asyncio.to_thread(self.recorder.close)  # finishes an episode still recording
            if self._owns_session and self._session is not None:
                self._session.close()
                self._session = None
            await asyncio.to_thread(self.driver.disconnect)
