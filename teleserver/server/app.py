"""The teleoperation server: a digital twin at 120 Hz, decoupled from the robot's 30 Hz feedback.

The control logic lives in teleserver.control.core.ControlCore, a deterministic state machine; this module is
its adapter: Zenoh samples become core events, a clock gives their arrival times, the tick's command goes to the
driver and its set-point to Zenoh.

Threads and loops (nothing blocking runs on the event loop):
- Zenoh's threads run the subscriber and queryable callbacks: each hands the raw sample to the core under one lock
  (`_core_lock`; decode, validation and the per-peer bookkeeping take microseconds) and returns. Bad messages are
  counted and dropped by the core.
- The tick thread runs the 120 Hz tick (the backend's fault check, the core's step under the lock, the command to
  the driver, the set-point publish), paced by teleserver.timing.Pacer.wait; with `config.realtime` it asks for
  SCHED_FIFO for itself alone and runs the garbage collector between ticks (teleserver.realtime). It never waits
  for the event loop, so a busy loop (camera frames, a status, a reset's reply) cannot delay a tick.
- The state thread publishes the robot state and the glove's haptic command at 30 Hz (one below the tick's
  priority where real-time is granted): the operator feels a contact within milliseconds of the driver's sample,
  whatever the event loop is doing.
- The asyncio loop runs three supervised tasks (a task that fails is logged, counted and restarted): the 30 Hz
  camera task (JPEG encoding goes to a worker thread; a driver that delivers JPEGs itself, the simulator process,
  is not re-encoded), the 1 Hz status task and the 10 Hz backend supervisor (restarts a restartable backend that
  died or stalled).
- The driver runs its own threads or process (teleserver.drivers.sim_process: physics, cameras and JPEG encoding
  in a child process; the real arm's and hand's I/O threads in this one).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import zenoh

from teleserver.control.arbitration import Arbiter
from teleserver.control.core import REQUESTS, ControlCore, CoreConfig, Record, TickOutput
from teleserver.drivers.base import BackendFault, CameraFrame, DriverError, RobotDriver, RobotState
from teleserver.haptics.glove import force_to_duty
from teleproto.keys import Keys, sender
from teleproto.messages import (
    CameraFrameMsg,
    ControlReply,
    HapticCommand,
    ProtocolError,
    RecordReply,
    RecordRequest,
    SCHEMA_VERSION,
    RobotStateMsg,
    SceneReply,
    SceneRequest,
    Sequencer,
    ServerStatus,
    TASK_EVENTS,
    UINT64_MAX,
    peek_version,
)
from teleserver.realtime import (
    ZENOH_THREADS, GcScheduler, RealtimeReport, apply_process_realtime, make_thread_realtime, raise_threads,
    restore_process, thread_policy,
)
from teleserver.provenance import provenance
from teleserver.recording import topics
from teleserver.recording.recorder import Recorder, config_metadata, robot_metadata
from teleserver.robot.robot import HOME, ROBOT
from teleserver.robot.urdf import to_urdf
from teleserver.server.budget import RequestBudget
from teleserver.server.config import ServerConfig
from teleserver.server.stats import RateMeter, Rolling
from teleproto.session import open_session
from teleserver.timing import SYSTEM_CLOCK, Clock, Pacer
from teleproto.slots import Counters

log = logging.getLogger(__name__)

MAX_STATUS_ENTRIES = 256  # per table of ServerStatus (the protocol's bound)
_STATUS_FIRST = ("rejected", "tick", "errors.", "received.", "dropped.", "safety.", "policy.", "peers.", "seq.")


@dataclass
class _Publishers:
    setpoint: zenoh.Publisher
    state: zenoh.Publisher
    haptics: zenoh.Publisher
    status: zenoh.Publisher
    cameras: dict[str, zenoh.Publisher]


def core_config(config: ServerConfig) -> CoreConfig:
    """The control core's rules out of the server's configuration."""
    c = config
    return CoreConfig(rate_hz=c.rate_hz, arbiter=c.arbiter, policy=c.policy, twin=c.twin, clutch=c.clutch,
                      safety=c.safety, peers=c.peers)


def static_metadata(config: ServerConfig, driver: RobotDriver) -> dict[str, dict[str, str]]:
    """The robot / configuration / software entries of each recording the server writes."""
    return {
        "robot": robot_metadata(config.robot, driver.name, driver.profile),
        "config": config_metadata(config),
        "software": provenance() | {"protocol_schema_version": str(SCHEMA_VERSION)},
    }


def state_messages(state: RobotState, haptics_on: bool, state_seq: int, haptics_seq: int,
                   t_ns: int | None = None) -> tuple[RobotStateMsg, HapticCommand]:
    """The robot state and the glove's command the state thread publishes for one driver sample. Feedback off (a
    study condition): the glove key carries zeros (glove shims brake on forces or duty); the measured forces stay
    in the robot state, published and recorded as always. `t_ns`: the messages' send time [ns] (None: the wall
    clock now; a lockstep loop passes its simulated time)."""
    forces = state.fingertip_forces
    when = {} if t_ns is None else {"t_ns": t_ns}
    state_msg = RobotStateMsg(
        q=state.q, dq=state.dq, motor_values=state.motor_values, fingertip_forces=forces,
        contact_forces=state.contact_forces, state_t_ns=state.timestamp_ns, seq=state_seq,
        objects={n: np.concatenate([p.position, p.quaternion]) for n, p in state.objects.items()} or None, **when)
    haptic = HapticCommand(forces=forces if haptics_on else np.zeros(len(forces)),
                           duty=force_to_duty(forces) if haptics_on else np.zeros(len(forces)),
                           state_t_ns=state.timestamp_ns, seq=haptics_seq, **when)
    return state_msg, haptic


class TeleServer:
    def __init__(self, config: ServerConfig, driver: RobotDriver, session: zenoh.Session | None = None,
                 clock: Clock = SYSTEM_CLOCK) -> None:
        self.config = config
        self.driver = driver
        self.keys = Keys(config.robot)
        self.clock = clock
        self._session = session
        self._owns_session = session is None
        self.core = ControlCore(core_config(config), HOME)
        self._core_lock = threading.Lock()  # every core call: Zenoh's threads and the tick
        self._started_core = False  # the core's set-point was put where the robot is (run)
        self._budget = RequestBudget(config.requests)  # control / record / scene queries per client id
        self.counters: Counters = self.core.counters  # one bounded table: the core's and the adapter's (thread-safe)
        self._seq = {name: Sequencer() for name in ("state", "haptics", "status", "camera")}
        self._last_frame_ns: dict[str, int] = {}
        self.tick_lateness_ms = Rolling()
        self.tick_compute_ms = Rolling()
        self.operator_to_command_ms = Rolling()  # client timestamp -> command handed to the driver
        self.hand_wait_ms = Rolling()  # decoded -> picked up by a tick (the wait for the next tick)
        self.tick_to_command_ms = Rolling()  # tick start -> command handed to the driver
        self.rates = {name: RateMeter() for name in ("tick", "state", "operator_hand", "camera", "policy_action")}
        self.recorder: Recorder | None = None
        self.haptics_enabled = config.haptics_enabled  # the glove feedback switch (RecordRequest.haptics flips it)
        self.policy_obs_to_setpoint_ms = Rolling()  # observation (state_t_ns) -> first set-point from its chunk
        self.policy_first_setpoints: deque[tuple[int, int]] = deque(maxlen=4096)  # (obs_t_ns, set-point t_ns)
        self._resetting = False  # a scene reset in progress: the tick commands nothing, the state task waits
        self._tick_lock = threading.Lock()  # one tick at a time; `_resetting` changes only between ticks
        self._reset_lock = asyncio.Lock()  # one reset (or backend restart) at a time
        self.realtime = RealtimeReport(requested=config.realtime.mode)  # completed by the tick thread
        self.gc_ms = Rolling()  # the tick thread's scheduled collections [ms]
        self.backend_fault: BackendFault | None = None  # the robot backend's fault while it lasts
        self._fault_since_ns = 0  # monotonic [ns]
        self._tick_thread: threading.Thread | None = None
        self._state_thread: threading.Thread | None = None
        self._state_lock = threading.Lock()  # one state publish at a time; `_resetting` changes only between
        self._tick_stop = threading.Event()
        self._tick_ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self.started = asyncio.Event()

    # -- the core's state, for the status, the viewer and tests ----------------------------------------------
    @property
    def arbiter(self) -> Arbiter:
        return self.core.arbiter

    @property
    def twin(self):
        return self.core.twin

    @property
    def safety(self):
        return self.core.safety

    @property
    def tick(self) -> int:
        return self.core.tick

    @property
    def operator_one_way_ms(self) -> Rolling:
        """Client timestamp -> arrival at the server [ms] (raw clocks: includes their offset)."""
        return self.core.operator_one_way_ms

    @property
    def command(self) -> np.ndarray:
        """The last command handed to the driver (13,) [rad]."""
        return self.core.command

    @property
    def policy_sources(self) -> dict:
        """The policy workers' chunk sources by client id (a snapshot)."""
        with self._core_lock:
            return {p.client_id: p.policy for p in self.core.peers.peers() if p.policy is not None}

    @property
    def _scene_epoch_ns(self) -> int:
        return self.core.scene_epoch_ns

    # -- Zenoh callbacks (Zenoh's threads: never block) ------------------------------------------------------
    def _feed(self, fn, *args):
        """Call the core under the lock, then hand its records to the recorder. A fault of the core is counted
        and logged, never raised into Zenoh's thread (and never moves the robot: the tick holds on its own)."""
        try:
            with self._core_lock:
                out = fn(*args)
                records = self.core.drain()
        except Exception:
            self.counters.add("errors.core")
            log.exception("control core failed on an input")
            return None
        self._record_all(records)
        return out

    def _on_sample(self, stream: str):
        rate = self.rates.get(stream)

        def on_sample(sample: zenoh.Sample) -> None:
            if rate is not None:
                rate.tick()
            self._feed(self.core.receive, stream, str(sample.key_expr), sample.payload.to_bytes(),
                       self.clock.time_ns())

        return on_sample

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        self._feed(self.core.liveliness, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT,
                   self.clock.time_ns())

    @staticmethod
    def _reply(query: zenoh.Query, reply, payload: bytes | None) -> None:
        """Answer on the queried key; an older client's request (its `v` below ours) is answered in its version,
        so that it can read why it was refused (replies did not change between versions)."""
        v = peek_version(payload) if payload is not None else None
        old = v is not None and 1 <= v < SCHEMA_VERSION
        query.reply(query.key_expr, reply.encode_as_version(v) if old else reply.encode())

    def _over_budget(self, query: zenoh.Query, kind: str) -> str:
        """Why `query` is refused by the request budget of the client id its key names ("" if it is not); keys
        naming none (version 1, wildcards) share one budget. Before any decoding: a flood costs microseconds."""
        who = sender(str(query.key_expr), REQUESTS[kind]) or "?"
        if self._budget.allow(who, self.clock.monotonic_ns()):
            return ""
        self.counters.add(f"refused.rate_limit.{kind}")
        b = self.config.requests
        return f"refused: over {b.rate_hz:g} requests/s (bursts of {b.burst}) from {who}; slow down"

    def _on_control(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else None
        if why := self._over_budget(query, "control"):
            source, holder, _ = self.arbiter.state
            return self._reply(query, ControlReply(ok=False, action="", source=source, holder=holder, reason=why),
                               payload)
        reply = self._feed(self.core.control_request, str(query.key_expr), payload, self.clock.time_ns())
        if reply is not None:
            self._reply(query, reply, payload)

    def _decode_query(self, query: zenoh.Query, cls: type, stream: str):
        """A query's payload decoded as `cls`, or the error (counted) when it cannot be; a PermissionError when
        its key does not name its client id (`<base>/<client_id>`; counted as rejected.identity.<stream>)."""
        try:
            payload = query.payload
            if payload is None:
                raise ValueError(f"{stream} request without payload")
            req = cls.decode(payload.to_bytes())
        except (ProtocolError, ValueError) as e:
            self.counters.add(f"rejected.{stream}.{type(e).__name__}")
            self.counters.add("rejected")
            # A fresh exception, never raised: the caught one's traceback holds this frame and so the query,
            # which Zenoh then finalises only when garbage collection gets to it (the client waited its timeout).
            return ValueError(str(e))
        refusal = self._feed(self.core.identify, stream, str(query.key_expr), req.client_id)
        return req if refusal is None else PermissionError(refusal)

    @staticmethod
    def _refusal(err: Exception) -> str:
        return str(err) if isinstance(err, PermissionError) else f"invalid request: {err}"

    def _on_record(self, query: zenoh.Query) -> None:
        """Recorder requests (Zenoh's thread; waits for the recorder thread, never for the event loop)."""
        r = self.recorder
        assert r is not None
        if why := self._over_budget(query, "record"):
            return self._reply(query, RecordReply(ok=False, action="", recording=r.recording, episode_id=None,
                                                  path="", counters={}, reason=why),
                               query.payload.to_bytes() if query.payload is not None else None)
        req = self._decode_query(query, RecordRequest, "record")
        if isinstance(req, Exception):
            out, action, why = r.status(), "", self._refusal(req)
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
        self._reply(query, reply, query.payload.to_bytes() if query.payload is not None else None)

    def _on_scene(self, query: zenoh.Query, resets: bool) -> None:
        """Scene requests (Zenoh's thread, never blocked): `status` is answered here; a `reset` (on the reset key
        only) runs on the event loop between two ticks, which replies when it is done."""
        key = str(query.key_expr)
        if why := self._over_budget(query, "scene"):
            return self._reply(query, SceneReply(ok=False, action="", reason=why),
                               query.payload.to_bytes() if query.payload is not None else None)
        req = self._decode_query(query, SceneRequest, "scene")
        if isinstance(req, Exception):
            return self._reply(query, SceneReply(ok=False, action="", reason=self._refusal(req)[:1000]),
                               query.payload.to_bytes() if query.payload is not None else None)
        why = self._scene_refusal(req, resets)
        if why:
            self.counters.add(f"refused.scene_{req.action}")
            return query.reply(key, SceneReply(ok=False, action=req.action, reason=why[:1000]).encode())
        self.counters.add(f"received.scene_{req.action}")
        if req.action == "status":
            return query.reply(key, self._scene_reply("status", self.driver.scene().scene_status(),  # type: ignore
                                                      "episode in progress").encode())
        assert self._loop is not None
        # The coroutine holds the query until it replies (a Zenoh query may be answered after its callback).
        asyncio.run_coroutine_threadsafe(self._reset_and_reply(query, key, req), self._loop)

    def _scene_refusal(self, req: SceneRequest, resets: bool) -> str:
        """Why a scene request is refused ("" if it is not)."""
        if self.driver.scene() is None:
            return f"the {self.driver.name} driver has no scene to reset or score (a simulation feature)"
        if req.action != "reset":
            return ""
        if not resets:
            return (f"resets go to {self.keys.scene_reset(req.client_id)} (operators only); this key answers "
                    "status")
        if not self._started_core:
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
        # the protocol's events (TASK_EVENTS); `struck` is not on the wire yet: its older clients refuse unknown ones
        events = {k: v for k, v in vars(r.events).items() if v is not None and k in TASK_EVENTS}
        forces = {k: v for k in ("break_force_n", "slip_force_n") if (v := getattr(st.task, k)) is not None}
        return SceneReply(ok=True, action=action, reason=why, seed=st.seed, episode=st.episode,
                          block=np.array([b.x, b.y, b.yaw, b.half_size]), elapsed_s=max(0.0, st.elapsed_s),
                          success=r.success, result=r.reason[:1000], events=events, task=st.task.variant,
                          forces_n=forces | {"peak_force_n": r.peak_force_n})

    async def _reset_and_reply(self, query: zenoh.Query, key: str, req: SceneRequest) -> None:
        try:
            st = await self._reset_scene(req.client_id, req.seed, req.task)
            reply = self._scene_reply("reset", st, f"scene reset by {req.client_id}; control held")
        except Exception as e:  # a bad seed, a driver failure: say so; control stays held
            self.counters.add("errors.scene")
            log.exception("scene reset failed")
            reply = SceneReply(ok=False, action="reset", reason=f"scene reset failed: {e!r}"[:1000])
        try:
            query.reply(key, reply.encode())
        except Exception as e:  # the client gave up waiting, or the session is closing
            log.debug("scene reply not sent: %s", e)

    async def _reset_scene(self, client_id: str, seed: int | None, task: str | None = None):
        """On the event loop, one at a time: hold, reset the simulation, put the twin (and every source's state)
        where the robot now is. The tick sends nothing meanwhile, so no target of the old scene reaches the new
        one, and policy chunks answering an observation from before the reset are dropped as stale."""
        async with self._reset_lock:
            self._feed(self.core.hold, client_id, self.clock.time_ns())
            with self._tick_lock, self._state_lock:  # not in the middle of a tick or a state publish
                self._resetting = True
            try:
                st = await asyncio.to_thread(self.driver.scene().reset_scene, seed, task)  # type: ignore[union-attr]
                epoch_ns = self.clock.time_ns()
                q0 = (await asyncio.to_thread(self.driver.read_state)).q
                with self._core_lock:  # before the tick runs again: no target of the old scene reaches the new
                    self.core.reset(q0, epoch_ns)
            finally:
                self._resetting = False
            self._last_frame_ns.clear()
        self.counters.add("scene.resets")
        b = st.block
        log.info("scene reset by %s: seed %d, block at (%.3f, %.3f) m, yaw %.2f rad, half edge %.3f m", client_id,
                 st.seed, b.x, b.y, b.yaw, b.half_size)
        self._record(topics.EPISODE, {"event": "scene_reset", "seed": st.seed, "by": client_id,
                                      "block": {"x": b.x, "y": b.y, "yaw": b.yaw, "half_size": b.half_size},
                                      "task": st.task.to_dict()})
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

    def _record_all(self, records: list[Record]) -> None:
        for r in records:
            self._record(r.topic, r.item, r.log_time_ns)

    def _record(self, topic: topics.Topic, item: object, log_time_ns: int | None = None) -> None:
        if self.recorder is not None:
            self.recorder.record(topic, item, log_time_ns)  # type: ignore[arg-type]

    def _static_metadata(self) -> dict[str, dict[str, str]]:
        return static_metadata(self.config, self.driver)

    # -- the 120 Hz tick -----------------------------------------------------------------------------------------
    def step(self, now_ns: int) -> np.ndarray:
        """One control tick at now_ns (the core's step under the lock), the command to the driver, the set-point
        published. Returns the command (13,) [rad]. While the backend is faulted the core holds and nothing is
        sent to the driver."""
        with self._tick_lock:
            return self._step(now_ns)

    def _step(self, now_ns: int) -> np.ndarray:
        if self._resetting:  # the scene is being replaced (held): nothing to command, nothing to publish
            return self.core.command
        fault = self._check_backend(now_ns)
        with self._core_lock:
            out: TickOutput = self.core.step(now_ns)
            records = self.core.drain()
        if fault is None:
            self.driver.send_target(out.q)
        sent_ns = self.clock.time_ns()
        if out.hand is not None:
            self.operator_to_command_ms.add((sent_ns - out.hand.t_ns) / 1e6)
            self.hand_wait_ms.add((now_ns - out.hand.arrival_ns) / 1e6)
            self.tick_to_command_ms.add((sent_ns - now_ns) / 1e6)
        self._pubs.setpoint.put(out.setpoint.encode())
        self._record_all(records)
        self._record(topics.SETPOINT, out.setpoint)
        if out.first_obs_t_ns is not None:
            self.policy_obs_to_setpoint_ms.add((out.setpoint.t_ns - out.first_obs_t_ns) / 1e6)
            self.policy_first_setpoints.append((out.first_obs_t_ns, out.setpoint.t_ns))
        return out.q

    def _check_backend(self, now_ns: int) -> BackendFault | None:
        """The tick's look at the backend (microseconds): a new fault holds at once and says which process and
        why; its end is logged (control stays held until someone takes it again)."""
        fault = self.driver.fault()
        if fault is not None and self.backend_fault is None:
            self.backend_fault, self._fault_since_ns = fault, self.clock.monotonic_ns()
            log.error("robot backend fault: %s; holding", fault.reason)
            with self._core_lock:
                self.core.backend_fault(fault.reason, now_ns)
                records = self.core.drain()
            self._record_all(records)
            self._record(topics.EPISODE, {"event": "backend_fault", "reason": fault.reason, "fatal": fault.fatal})
        elif fault is None and self.backend_fault is not None:
            log.warning("robot backend recovered from: %s (control stays held)", self.backend_fault.reason)
            self.counters.add("backend.recovered")
            self.backend_fault = None
        elif fault is not None:  # the newest reason (a stall may turn out to be an exit); fatal stays fatal
            self.backend_fault = BackendFault(fault.reason, fault.fatal or self.backend_fault.fatal)
        return fault

    def _tick_main(self) -> None:
        """The tick thread: real-time set-up (where configured and permitted), then the 120 Hz loop until
        `_tick_stop` is set."""
        rt = self.config.realtime
        gcs = None
        try:
            if rt.mode != "off":
                why = make_thread_realtime(rt.priority)
                self.realtime.fifo = why is None
                if why:
                    self.realtime.refused = "; ".join(p for p in (self.realtime.refused, f"SCHED_FIFO {why}") if p)
                if rt.gc_control:
                    gcs = GcScheduler()
                    gcs.start()
                    self.realtime.gc_controlled = True
            self.realtime.tick_policy = thread_policy()
        except Exception as e:  # never fatal: the tick runs at normal priority
            self.realtime.refused = f"real-time set-up failed: {e!r}"
            log.exception("real-time set-up failed")
        finally:
            self._tick_ready.set()
        pacer = Pacer(self.config.rate_hz, self.clock)
        try:
            while True:
                tick = pacer.wait(self._tick_stop)
                if tick is None:
                    return
                self.tick_lateness_ms.add(tick.lateness_ns / 1e6)
                if tick.resynced:
                    self.counters.add("tick.resync")
                t0 = self.clock.monotonic_ns()
                try:
                    self.step(self.clock.time_ns())
                except Exception:  # a bug must not kill control silently: count, log, keep ticking (holding)
                    self.counters.add("errors.tick")
                    log.exception("tick failed")
                t1 = self.clock.monotonic_ns()
                self.tick_compute_ms.add((t1 - t0) / 1e6)
                self.rates["tick"].tick()
                if gcs is not None:
                    ms = gcs.after_tick(pacer.next_deadline_ns - t1)
                    if ms:
                        self.gc_ms.add(ms)
        finally:
            if gcs is not None:
                gcs.stop()

    # -- the backend supervisor --------------------------------------------------------------------------------
    async def _backend_loop(self) -> None:
        """10 Hz: restart a restartable backend that exited (at once) or stalled for backend_restart_after_s."""
        if not self.driver.restartable:
            return
        pacer = Pacer(10.0, self.clock)
        while True:
            await pacer.await_next()
            fault = self.backend_fault
            if fault is None:
                continue
            lasted_s = (self.clock.monotonic_ns() - self._fault_since_ns) / 1e9
            if fault.fatal or lasted_s >= self.config.backend_restart_after_s:
                await self._restart_backend(fault)

    async def _restart_backend(self, fault: BackendFault) -> None:
        """A fresh backend (the simulation at HOME): held, the twin and every source reset to where the robot now
        is, as after a scene reset. An episode being recorded is stopped (it would contain a teleport)."""
        async with self._reset_lock:
            with self._tick_lock, self._state_lock:
                self._resetting = True
            try:
                t0 = time.monotonic()
                await asyncio.to_thread(self.driver.restart)
                epoch_ns = self.clock.time_ns()
                q0 = (await asyncio.to_thread(self.driver.read_state)).q
                with self._tick_lock, self._core_lock:
                    self.core.reset(q0, epoch_ns)
                    self.backend_fault = None
            except Exception as e:  # tried again at the next supervisor tick; control stays held
                self.counters.add("errors.backend_restart")
                log.error("robot backend restart failed: %s", e)
                return
            finally:
                self._resetting = False
            self._last_frame_ns.clear()
        self.counters.add("backend.restarts")
        log.warning("robot backend restarted in %.2f s after: %s", time.monotonic() - t0, fault.reason)
        self._record(topics.EPISODE, {"event": "backend_restart", "reason": fault.reason})
        if self.recorder is not None and self.recorder.recording:
            await asyncio.to_thread(self.recorder.stop, "failure", f"robot backend restarted: {fault.reason}")

    # -- the 30 Hz state thread and camera task -------------------------------------------------------------
    def _state_main(self) -> None:
        """The state thread: robot state and haptics at state_rate_hz until `_tick_stop` is set."""
        rt = self.config.realtime
        if rt.mode != "off":
            why = make_thread_realtime(rt.priority - 1)
            if why:
                log.info("state thread at normal priority: %s", why)
        pacer = Pacer(self.config.state_rate_hz, self.clock)
        while pacer.wait(self._tick_stop) is not None:
            try:
                with self._state_lock:
                    self._publish_state()
            except DriverError as e:  # the backend faulted since the check (the tick holds and says why)
                self.counters.add("errors.state")
                log.debug("no state to publish: %s", e)
            except Exception:  # counted and logged; the next period tries again
                self.counters.add("errors.state")
                log.exception("state publishing failed")

    def _publish_state(self) -> None:
        if self._resetting or self.backend_fault is not None:
            return
        state = self.driver.read_state()  # every driver's read_state returns its newest sample without waiting
        if state.timestamp_ns < self._scene_epoch_ns:  # read from the scene being replaced
            return
        self.rates["state"].tick()
        state_msg, haptic = state_messages(state, self.haptics_enabled, self._seq["state"].next(),
                                           self._seq["haptics"].next())
        self._pubs.state.put(state_msg.encode())
        self._pubs.haptics.put(haptic.encode())
        self._record(topics.ROBOT_STATE, state_msg)
        self._record(topics.HAPTICS, haptic)

    async def _camera_loop(self) -> None:
        if not (self.config.publish_cameras and self.driver.camera_names):
            return
        pacer = Pacer(self.config.state_rate_hz, self.clock)
        while True:
            await pacer.await_next()
            if self._resetting or self.backend_fault is not None:
                continue
            frames = await asyncio.to_thread(self._new_frames)
            for name, (msg, data) in frames.items():
                self._pubs.cameras[name].put(data)
                self._record(topics.camera_topic(name), msg)
                self.rates["camera"].tick()

    def _new_frames(self) -> dict[str, tuple[CameraFrameMsg, bytes]]:
        """Worker thread: the frames not sent yet, as messages (JPEG-encoded here unless the driver did it: the
        simulator process delivers EncodedFrames)."""
        try:
            frames = self.driver.read_jpeg_frames()
            if frames is None:  # the server encodes them
                frames = self.driver.read_cameras()
        except Exception as e:
            self.counters.add("errors.camera")
            log.debug("cameras unavailable: %s", e)
            return {}
        out = {}
        for name, f in frames.items():
            if self._last_frame_ns.get(name) == f.timestamp_ns:
                continue
            self._last_frame_ns[name] = f.timestamp_ns
            if isinstance(f, CameraFrame):
                (h, w), jpeg = f.rgb.shape[:2], f.to_jpeg(self.config.jpeg_quality)
            else:
                h, w, jpeg = f.height, f.width, f.jpeg
            msg = CameraFrameMsg(camera=name, width=w, height=h, jpeg=jpeg, capture_t_ns=f.timestamp_ns,
                                 seq=self._seq["camera"].next())
            out[name] = (msg, msg.encode())
        return out

    # -- status ---------------------------------------------------------------------------------------------
    def status(self) -> ServerStatus:
        """The status (never raises: a part that cannot be built is left out and counted under errors.status)."""
        try:
            return self._status()
        except Exception:
            self.counters.add("errors.status")
            log.exception("status could not be built")
            source, holder, reason = self.arbiter.state
            return ServerStatus(source=source, holder=holder, rates_hz={}, latencies_ms={},
                                counters={"errors.status": self.counters.get("errors.status")},
                                message=f"status incomplete (see the server log) | {reason}"[:4000],
                                seq=self._seq["status"].next())

    def _status(self) -> ServerStatus:
        source, holder, reason = self.arbiter.state
        lat = {}
        for name, roll in (("tick_lateness", self.tick_lateness_ms), ("tick_compute", self.tick_compute_ms),
                           ("operator_to_command", self.operator_to_command_ms),
                           ("operator_one_way", self.core.operator_one_way_ms),
                           ("operator_hand_age", self.core.hand_age_ms), ("hand_wait", self.hand_wait_ms),
                           ("tick_to_command", self.tick_to_command_ms),
                           ("policy_obs_to_setpoint", self.policy_obs_to_setpoint_ms), ("gc", self.gc_ms)):
            for k, v in roll.percentiles().items():
                lat[f"{name}_{k}"] = v
        with self._core_lock:
            counters = self.core.status_counters()
        if health := self.driver.health():  # hardware parts: comms, error and status bits (non-blocking)
            reason = f"{reason} | " + "; ".join(f"{k}: {v}" for k, v in health.items())
        counters |= {f"driver.{k}": int(v) for k, v in self.driver.counters().items()}
        counters |= self.realtime.counters()
        counters["backend.fault"] = int(self.backend_fault is not None)
        if self.backend_fault is not None:
            reason = f"{reason} | backend: {self.backend_fault.reason}"
        shaped = getattr(self._session, "counters", None)  # ShapedSession (--inject): faults.<stream>.<counter>
        if callable(shaped):
            counters |= {k: int(v) for k, v in shaped().items()}
        counters["haptics.enabled"] = int(self.haptics_enabled)
        if self.recorder is not None:
            counters["recorder.recording"] = int(self.recorder.recording)
            counters["recorder.dropped"] = self.recorder.dropped_total
            counters["recorder.errors"] = self.recorder.errors
            if self.recorder.last_error and not self.recorder.recording:
                reason = f"{reason} | recorder: {self.recorder.last_error}"
        return ServerStatus(source=source, holder=holder,
                            rates_hz=_bounded({k: r.rate() for k, r in self.rates.items()}),
                            latencies_ms=_bounded(lat), counters=_bounded(counters, lo=0, hi=UINT64_MAX),
                            message=reason[:4000], seq=self._seq["status"].next())

    def _raise_io_threads(self) -> None:
        """The Zenoh runtime's threads to SCHED_FIFO io_priority (real-time on; again each status period: the
        runtime may start threads later)."""
        rt = self.config.realtime
        if rt.mode == "off" or rt.io_priority is None:
            return
        done = raise_threads(ZENOH_THREADS, rt.io_priority)
        self.realtime.io_threads += sum(v.startswith("SCHED_FIFO") for v in done.values())

    async def _status_loop(self) -> None:
        pacer = Pacer(self.config.status_rate_hz, self.clock)  # the first status one period after the start
        while True:
            await pacer.await_next()
            self._raise_io_threads()
            try:
                st = self.status()
                self._pubs.status.put(st.encode())
                self._record(topics.STATUS, st)
            except Exception:
                self.counters.add("errors.status")
                log.exception("status publishing failed")

    async def _supervise(self, name: str, loop_fn) -> None:
        """Run a periodic task for good: one that ends by an exception is logged, counted and restarted."""
        while True:
            try:
                await loop_fn()
                return
            except asyncio.CancelledError:
                raise
            except Exception:
                self.counters.add(f"errors.task_{name}")
                log.exception("server task %s failed; restarting it", name)
                await self.clock.asleep(0.05)

    # -- lifecycle ----------------------------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> None:
        """Run until `stop` is set; then stop every task, undeclare, close the session and the driver."""
        self._loop = asyncio.get_running_loop()
        if self.config.realtime.mode != "off":  # memory locking, the GIL interval: process-wide, before threads
            self.realtime = apply_process_realtime(self.config.realtime)
        await asyncio.to_thread(self.driver.connect)
        # the recordings' provenance runs git once per process: here, off the loop, not at a recording's start
        await asyncio.to_thread(provenance)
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
            q0 = (await asyncio.to_thread(self.driver.read_state)).q
            with self._core_lock:
                self.core.reset(q0, 0)  # the set-point starts where the robot is
            self._started_core = True
            decls = [
                # Per-client keys (`<base>/<client_id>`) and, through `served`, the bare version-1 keys: an old
                # client is counted and told to upgrade, never silently ignored.
                s.declare_subscriber(k.served(k.operator_hand_any), self._on_sample("operator_hand")),
                s.declare_subscriber(k.heartbeat_any, self._on_sample("heartbeat")),
                s.declare_subscriber(k.served(k.policy_action_any), self._on_sample("policy_action")),
                s.liveliness().declare_subscriber(k.liveliness_any, self._on_liveliness, history=True),
                s.declare_queryable(k.served(k.control_any), self._on_control),
                s.declare_queryable(k.served(k.recorder_any), self._on_record),
                s.declare_queryable(k.served(k.scene_reset_any), lambda q: self._on_scene(q, resets=True)),
                s.declare_queryable(k.served(k.scene_status_any), lambda q: self._on_scene(q, resets=False)),
            ]
            self._raise_io_threads()
            self._tick_stop.clear()
            self._tick_thread = threading.Thread(target=self._tick_main, name="teleserver-tick", daemon=True)
            self._tick_thread.start()
            await asyncio.to_thread(self._tick_ready.wait)
            self._state_thread = threading.Thread(target=self._state_main, name="teleserver-state", daemon=True)
            self._state_thread.start()
            tasks = [asyncio.create_task(self._supervise(n, fn), name=n) for n, fn in (
                ("camera", self._camera_loop), ("status", self._status_loop), ("backend", self._backend_loop))]
            try:
                if self.config.realtime.mode == "require" and not self.realtime.fifo:
                    raise RuntimeError(f"real-time scheduling required but not granted: {self.realtime.refused}")
                if self.config.realtime.mode != "off":
                    (log.warning if self.realtime.refused else log.info)("%s", self.realtime.line())
                self.started.set()
                await stop.wait()
            finally:
                self._tick_stop.set()
                await asyncio.to_thread(self._tick_thread.join, 5.0)
                await asyncio.to_thread(self._state_thread.join, 5.0)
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
            restore_process(self.realtime)


def _bounded(table: dict, lo: float | None = None, hi: float | None = None) -> dict:
    """A status table within the protocol's bounds: at most MAX_STATUS_ENTRIES names (the ones of _STATUS_FIRST
    first, then in name order), values clipped to [lo, hi] and non-finite ones dropped. A status must always be
    buildable, whatever the number of peers or counters."""
    items = [(k, v) for k, v in table.items() if isinstance(k, str) and 1 <= len(k) <= 64
             and isinstance(v, (int, float)) and v == v and abs(v) != float("inf")]
    if lo is not None or hi is not None:
        items = [(k, type(v)(min(max(v, lo if lo is not None else v), hi if hi is not None else v))) for k, v in items]
    if len(items) > MAX_STATUS_ENTRIES:
        rank = {p: i for i, p in enumerate(_STATUS_FIRST)}

        def key(kv):
            first = min((rank[p] for p in _STATUS_FIRST if kv[0] == p or kv[0].startswith(p)), default=len(rank))
            return first, kv[0]

        items = sorted(items, key=key)[:MAX_STATUS_ENTRIES]
    return dict(items)
