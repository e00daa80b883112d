"""The fault scenarios' harness: a real server (real-time simulator, 120 Hz tick) with probes, a moving operator,
and the checks every scenario shares. Used by `scenarios.faults` (the scenarios), `benchmarks/faults.py`
(the report) and `tests/test_faults_scenarios.py` (the same scenarios as tests). Nothing here imports pytest or
the tests.

Faults go in where a deployment would see them: the in-software shaper on the server's inbound streams
(`ShapedSession`, what `teleserver serve --inject` uses), or a real proxy process (UDP datagram faults, TCP delay /
segment loss / cuts) between a client and the server.

The server is observed through its public state only: `server.arbiter` (`.state`, `.changes`, `._clients`),
`server.core` (`.following`, `.peers.get(id)` -> `.seq` / `.offset_ns`, `.applied_hands`, `.clutch_anchors`),
`server.tick`, `server.status()`, the wire (set-points, robot states, status) and a tap on the session it is given
(`SessionTap`: what reaches its subscriber callbacks). Every wait is on a condition with a timeout (`wait_for`),
never a fixed sleep, so the scenarios pass on a loaded 2-core machine.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import zenoh

from clients.sources import HandSample
from clients.client import ClientConfig, TeleClient
from teleserver.control.arbitration import ArbiterConfig
from teleserver.control.safety import SafetyConfig
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.faults.shaper import ShapedSession, ShaperConfig
from teleproto.keys import Keys
from teleproto.messages import OperatorHand, ProtocolError, RobotStateMsg, ServerStatus, TwinSetpoint
from teleserver.recording.recorder import RecorderConfig
from teleserver.robot.kinematics import xarm7_dh_flange
from teleserver.robot.robot import JOINT_NAMES, joint_limits
from teleserver.server.app import TeleServer
from teleserver.server.config import ServerConfig
from teleserver.server.runner import ServerThread
from teleproto.session import TransportConfig, client_default, open_session

LIMITS = joint_limits()
MAX_STEP = SafetyConfig().max_step()  # rad per tick, per joint
TICK_HZ = 120.0
# Below this the report flags the run as slow. A shortfall, not a failure: the rig's server shares one process and
# the machine with the scenario's clients and shaper, and a loaded CI machine has run a scenario at 61 Hz with every
# safety bound held. The rate is a benchmark figure (benchmarks/faults.py, benchmarks/teleop_benchmark.py).
MIN_TICK_RATE = 0.6 * TICK_HZ
TWIN_TOL_M, MEASURED_TOL_M = 2e-3, 5e-3
# x the rated finger velocity: a regression of the safety filter's finger bound shows as >> 1.5 (the simulated
# fingers overshoot a command at exactly the rated speed by up to ~30 %: docs/faults.md, finding 3).
HAND_OVERSHOOT_TOLERATED = 1.5
# How late a hold may come after the silence timeout [ms] before the report calls the run slow: one tick, the
# poll, and a stall of this shared VM.
HOLD_SLACK_MS = 250.0
DELTA_XR = np.array([0.08, -0.05, -0.07])  # the operator's move in OpenXR (right, down, forward), m
R_XR_TO_ROBOT = np.array([[0, 0, -1], [-1, 0, 0], [0, 1, 0]], dtype=float)  # OpenXR -> robot base axes
P0 = np.array([0.0, 1.1, -0.35])  # the operator's wrist at the start (OpenXR), m
SCENARIO_RECORDINGS = Path("/tmp/teleserver-fault-recordings")

T = TypeVar("T")


# ------------------------------------------------------------------------------------------------ helpers
def free_port() -> int:
    """A free TCP port on loopback."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def udp_port() -> int:
    """A free UDP port on loopback."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(cond: Callable[[], T], timeout_s: float = 5.0, what: str = "condition", poll_s: float = 0.01) -> T:
    """Poll `cond` until it returns a true value (returned); AssertionError after `timeout_s`."""
    end = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() >= end:
            raise AssertionError(f"timed out waiting for {what} ({timeout_s:g} s)")
        time.sleep(poll_s)


def flange_position(q: np.ndarray) -> np.ndarray:
    return xarm7_dh_flange(np.asarray(q)[:7])[:3, 3]


class MovableSource:
    """A hand source the scenario moves (TeleClient's `source`); `silent` makes it send nothing (a stalled
    headset)."""

    def __init__(self) -> None:
        self.position = P0.copy()
        self.flexion = np.zeros(5)
        self.engaged = True
        self.silent = False

    def sample(self, t: float) -> HandSample | None:
        if self.silent:
            return None
        return HandSample(self.position.copy(), np.array([0.0, 0.0, 0.0, 1.0]), self.flexion.copy(), 0.5,
                          self.engaged)

    def close(self) -> None:
        pass


class WireRecorder:
    """Subscribes to set-points, robot states and status on the wire (a session of the scenario's own)."""

    def __init__(self, session: Any, keys: Keys) -> None:
        self.setpoints: list[tuple[float, TwinSetpoint]] = []  # (monotonic arrival, set-point)
        self.states: list[RobotStateMsg] = []
        self.status: list[ServerStatus] = []
        self._lock = threading.Lock()
        self._subs = [
            session.declare_subscriber(keys.setpoint, lambda s: self._add(self.setpoints, (
                time.monotonic(), TwinSetpoint.decode(s.payload.to_bytes())))),
            session.declare_subscriber(keys.robot_state, lambda s: self._add(
                self.states, RobotStateMsg.decode(s.payload.to_bytes()))),
            session.declare_subscriber(keys.status, lambda s: self._add(
                self.status, ServerStatus.decode(s.payload.to_bytes()))),
        ]

    def _add(self, lst: list[Any], item: Any) -> None:
        with self._lock:
            lst.append(item)

    def last_setpoint(self, timeout_s: float = 5.0) -> TwinSetpoint:
        return wait_for(lambda: self.setpoints and self.setpoints[-1][1], timeout_s=timeout_s, what="a set-point")

    def last_state(self, timeout_s: float = 5.0) -> RobotStateMsg:
        return wait_for(lambda: self.states and self.states[-1], timeout_s=timeout_s, what="a robot state")

    def setpoints_since(self, t: float) -> list[TwinSetpoint]:
        with self._lock:
            return [m for (tm, m) in self.setpoints if tm >= t]

    def wait_setpoints_since(self, t: float, n: int, timeout_s: float = 5.0) -> list[TwinSetpoint]:
        """At least `n` set-points received since `t` (waits for them)."""
        wait_for(lambda: len(self.setpoints_since(t)) >= n, timeout_s=timeout_s, what=f"{n} set-points")
        return self.setpoints_since(t)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


# ------------------------------------------------------------------------------------------------ probes
class DriverSpy:
    """Wraps driver.send_target: every command the driver gets, with its time; checks each against the one
    before (finite, inside the joint limits, step within SafetyConfig.max_step())."""

    def __init__(self, driver: SimDriver) -> None:
        self.cmds: list[tuple[float, np.ndarray]] = []
        self.nonfinite = self.out_of_limits = 0
        self.worst_step_ratio = 0.0
        self._prev: np.ndarray | None = None
        send = driver.send_target

        def spy(q: Any) -> Any:
            a = np.array(q, dtype=float, copy=True)
            self.cmds.append((time.monotonic(), a))
            if a.shape != (13,) or not np.isfinite(a).all():
                self.nonfinite += 1
            else:
                if np.any(a < LIMITS.lower - 1e-9) or np.any(a > LIMITS.upper + 1e-9):
                    self.out_of_limits += 1
                if self._prev is not None:
                    self.worst_step_ratio = max(self.worst_step_ratio, float(np.max(np.abs(a - self._prev) / MAX_STEP)))
                self._prev = a
            return send(q)

        driver.send_target = spy  # type: ignore[method-assign]

    @property
    def unsafe(self) -> int:
        return self.nonfinite + self.out_of_limits + int(self.worst_step_ratio > 1 + 1e-6)


class ErrorLog(logging.Handler):
    """Collects ERROR records of Zenoh's handlers (an exception raised in a subscriber / queryable callback)."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def summary(self) -> str:
        kinds = sorted({str(r.exc_info[1].__class__.__name__) if r.exc_info and r.exc_info[1] else r.getMessage()
                        for r in self.records})
        return ", ".join(kinds)


class SessionTap:
    """A session wrapper for the server: the callback of every subscriber declared on a key of `taps` goes
    through `taps[key](callback) -> callback` first (to log what reaches the server, or to add to it). Wraps a
    zenoh.Session or a ShapedSession (then the tap sees samples after shaping); everything else passes through."""

    def __init__(self, session: Any, taps: dict[str, Callable[[Callable[[Any], None]], Callable[[Any], None]]]):
        self._session = session
        self._taps = taps

    def declare_subscriber(self, key: Any, handler: Any = None, *args: Any, **kw: Any) -> Any:
        tap = self._taps.get(str(key))
        if tap is not None and callable(handler):
            handler = tap(handler)
        return self._session.declare_subscriber(key, handler, *args, **kw)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._session, name)


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class FakeSample:
    """Stands in for a zenoh.Sample handed to a subscriber callback by a tap (`.payload.to_bytes()`, `.key_expr`,
    `.kind`)."""

    def __init__(self, key_expr: str, data: bytes) -> None:
        self.payload = _Payload(data)
        self.key_expr = key_expr
        self.kind = zenoh.SampleKind.PUT
        self.timestamp = None
        self.attachment = None


# ------------------------------------------------------------------------------------------------ the rig
@dataclass
class Rig:
    server: TeleServer
    session: zenoh.Session  # the scenario's own session: wire recorder, raw puts and queries
    rec: WireRecorder
    port: int
    udp_port: int | None
    spy: DriverSpy
    shaped: ShapedSession | None
    errors: ErrorLog
    hand_arrivals: list[tuple[float, int]]  # (monotonic, seq) of every hand reaching the server (log_hands=True)
    # (monotonic start, end) of every stall of this whole process (server, client and scenario alike) of at least
    # PROCESS_STALL_S, seen by a sleeper thread woken late (log_hands=True): the machine's, not the link's
    stalls: list[tuple[float, float]] = field(default_factory=list)

    @property
    def following(self) -> bool:
        """The operator's hand is being followed (the core's last tick)."""
        return bool(self.server.core.following)

    @property
    def anchors(self) -> int:
        """How many times the clutch anchored so far."""
        return int(self.server.core.clutch_anchors)

    def applied_since(self, mark: int, client_id: str = "operator-1") -> list[int]:
        """Seqs of `client_id`'s hands the tick applied after `mark` (a len(core.applied_hands) taken before)."""
        applied = list(self.server.core.applied_hands)
        return [seq for cid, seq in applied[mark:] if cid == client_id]

    def applied_mark(self) -> int:
        return len(self.server.core.applied_hands)

    def applied_wrapped(self) -> bool:
        """True once core.applied_hands is full (marks taken before then no longer index it)."""
        d = self.server.core.applied_hands
        return d.maxlen is not None and len(d) >= d.maxlen

    def last_seq(self, client_id: str = "operator-1") -> int | None:
        """The newest seq the server saw from `client_id` (its SequenceTracker), None if it is unknown."""
        peer = self.server.core.peers.get(client_id)
        return None if peer is None else peer.seq.last_seq


PROCESS_STALL_S = 0.2


def _watch_stalls(stalls: list[tuple[float, float]], stop: threading.Event) -> None:
    """Append (start, end) of every wake-up of this thread later than PROCESS_STALL_S (10 ms sleeps)."""
    while not stop.is_set():
        t = time.monotonic()
        time.sleep(0.01)
        if (end := time.monotonic()) - t - 0.01 >= PROCESS_STALL_S:
            stalls.append((t + 0.01, end))


@contextmanager
def rig(inject: dict[str, ShaperConfig] | None = None, silence_timeout_s: float = 0.25, udp: bool = False,
        cameras: tuple[str, ...] = (), recorder: RecorderConfig | None = None, port: int | None = None,
        record_dir: Path | None = None, log_hands: bool = False,
        hand_hook: Callable[[Callable[[Any], None]], Callable[[Any], None]] | None = None,
        transport: TransportConfig | None = None, uport: int | None = None) -> Iterator[Rig]:
    """A server on a free loopback port (plus `udp/127.0.0.1:U` with udp=True), its inbound streams shaped by
    `inject` (server side, as --inject does), a driver spy, and a scenario session recording the wire.
    log_hands: log (arrival, seq) of every hand reaching the server's callback, and this process's stalls
    (Rig.stalls); hand_hook(callback) -> callback:
    put in front of the server's hand callback (after the shaper). transport: the server's own (e.g. a
    `--zenoh-config` file listening on tcp/127.0.0.1:`port` and udp/127.0.0.1:`uport`) instead of the default."""
    port = port or free_port()
    uport = uport or (udp_port() if udp else None)
    listen = (f"tcp/127.0.0.1:{port}",) + ((f"udp/127.0.0.1:{uport}",) if uport else ())
    rec_cfg = recorder or RecorderConfig(directory=record_dir or SCENARIO_RECORDINGS)
    cfg = ServerConfig(transport=transport or TransportConfig(listen=listen), publish_cameras=bool(cameras),
                       arbiter=ArbiterConfig(silence_timeout_s=silence_timeout_s),
                       sim=SimDriverConfig(mode="realtime", cameras=cameras), recorder=rec_cfg)
    driver = SimDriver(cfg.sim)
    spy = DriverSpy(driver)
    raw = open_session(cfg.transport)
    shaped = ShapedSession(raw, inject, robot=cfg.robot) if inject else None
    arrivals: list[tuple[float, int]] = []

    def hand_tap(callback: Callable[[Any], None]) -> Callable[[Any], None]:
        inner = hand_hook(callback) if hand_hook is not None else callback
        if not log_hands:
            return inner

        def logged(sample: Any) -> None:
            try:
                arrivals.append((time.monotonic(), OperatorHand.decode(sample.payload.to_bytes()).seq))
            except ProtocolError:
                pass
            inner(sample)

        return logged

    keys = Keys(cfg.robot)
    session: Any = shaped or raw
    if log_hands or hand_hook is not None:
        session = SessionTap(session, {keys.served(keys.operator_hand_any): hand_tap})
    errors = ErrorLog()
    stalls: list[tuple[float, float]] = []
    stop_watch = threading.Event()
    if log_hands:
        threading.Thread(target=_watch_stalls, args=(stalls, stop_watch), daemon=True, name="stall-watch").start()
    zlog = logging.getLogger("zenoh")
    zlog.addHandler(errors)
    try:
        server = TeleServer(cfg, driver, session=session)
        with ServerThread(server):
            own = open_session(client_default(port))
            rec = WireRecorder(own, server.keys)
            try:
                yield Rig(server, own, rec, port, uport, spy, shaped, errors, arrivals, stalls)
            finally:
                rec.close()
                own.close()
    finally:
        stop_watch.set()
        zlog.removeHandler(errors)
        (shaped or raw).close()


@contextmanager
def operator(transport: TransportConfig, src: MovableSource, client_id: str = "operator-1",
             rate_hz: float = 72.0, session: Any = None) -> Iterator[TeleClient]:
    """A TeleClient streaming `src` in a thread (on `session` if given, else its own on `transport`)."""
    c = TeleClient(ClientConfig(client_id=client_id, rate_hz=rate_hz, print_hz=0, transport=transport), src,
                   session=session)
    stop = threading.Event()
    t = threading.Thread(target=c.run, args=(stop,), daemon=True)
    t.start()
    try:
        yield c
    finally:
        stop.set()
        t.join(8)


def udp_client_transport(proxy_port: int) -> TransportConfig:
    """A client that reaches the server only over Zenoh's UDP link through the UDP proxy (and listens nowhere)."""
    return TransportConfig(listen=(), connect=(f"udp/127.0.0.1:{proxy_port}",), lease_ms=2000)


def tcp_client_transport(proxy_port: int) -> TransportConfig:
    """The default client link (`client_default`: TCP, 2 s lease), pointed at a TCP proxy instead of the server."""
    base = client_default(proxy_port)
    return TransportConfig(listen=(), connect=base.connect, lease_ms=base.lease_ms)


def lossy_link_server_config(tcp_port: int = 7447, udp_port: int = 7448, host: str = "0.0.0.0") -> str:
    """The server's `--zenoh-config` for operators on lossy networks (docs/faults.md, "Lossy links"): Zenoh on
    TCP and on UDP, and two links per session (TCP carries declarations, queries and everything reliable; UDP
    the best-effort samples)."""
    return f"""{{
  // teleserver serve --zenoh-config THIS_FILE  (docs/faults.md, "Lossy links"; on 0.0.0.0, unsecured: --insecure)
  mode: "peer",
  listen: {{ endpoints: ["tcp/{host}:{tcp_port}", "udp/{host}:{udp_port}"] }},
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{ unicast: {{ max_links: 2 }} }},
}}
"""


def lossy_link_client_config(tcp: str = "SERVER:7447", udp: str = "SERVER:7448", lease_ms: int = 2000,
                             open_timeout_ms: int = 5000) -> str:
    """The operator's `--zenoh-config` for lossy networks: one session over two links to the server, TCP
    (reliable: declarations, control queries, heartbeats, status) and UDP marked unreliable (`?rel=0`), with the
    hand stream best-effort so that it takes the UDP link: a lost datagram is one lost hand, never a
    retransmission that holds up the hands behind it (TCP's head-of-line blocking). open_timeout 5 s: a lost
    handshake datagram of the UDP link is retried after 5 s, not Zenoh's default 10 s; and a TCP link whose SYN
    is lost (the kernel retransmits it after 1 s, then 2 s more) still opens within it. With 1 s, one lost SYN
    aborted the TCP link's opening, and in about 1 run in 15 (20 % loss, a loaded machine) the session that came up
    then never carried a hand to the server (docs/faults.md, "Lossy links"; `open_timeout_ms=1000` reproduces it)."""
    return f"""{{
  // teleclient --zenoh-config THIS_FILE  (docs/faults.md, "Lossy links")
  mode: "peer",
  listen: {{ endpoints: [] }},
  connect: {{ endpoints: ["tcp/{tcp}", "udp/{udp}?rel=0"] }},
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{
    unicast: {{ max_links: 2, open_timeout: {open_timeout_ms} }},
    link: {{ tx: {{ lease: {lease_ms} }} }},
  }},
  qos: {{
    publication: [
      {{ key_exprs: ["tele/*/operator/hand/*"], config: {{ reliability: "best_effort" }} }},
    ],
  }},
}}
"""


# ------------------------------------------------------------------------------------------------ metrics
@dataclass
class Metrics:
    """One scenario's outcome. over_speed_rad_s: the worst measured joint speed above that joint's limit (0:
    never over); step_ratio: the worst driver command step / the safety filter's per-tick bound (<= 1 is
    safe); errors in mm; hold_delay_ms: silence -> hold (or freeze) [ms], or the time to drive; failures:
    violated expectations; slow: performance shortfalls on this machine (reported by benchmarks/faults.py,
    never a failure: they depend on the machine's load, not on the behaviour under test)."""

    scenario: str
    tick_rate_hz: float = math.nan
    over_speed_rad_s: float = 0.0
    over_speed_joint: str = ""
    step_ratio: float = 0.0
    twin_err_mm: float = math.nan
    measured_err_mm: float = math.nan
    hold_delay_ms: float = math.nan
    rejected: int = 0
    stale: int = 0
    lost: int = 0
    reanchors: int = 0
    unsafe: int = 0
    callback_errors: int = 0
    notes: str = ""
    failures: list[str] = field(default_factory=list)
    slow: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.failures

    def expect(self, ok: bool, what: str) -> None:
        if not ok and what not in self.failures:
            self.failures.append(what)

    def expect_speed(self, ok: bool, what: str) -> None:
        if not ok and what not in self.slow:
            self.slow.append(what)

    def note(self, text: str) -> None:
        self.notes = f"{self.notes}; {text}" if self.notes else text


def wait_driving(r: Rig, m: Metrics, timeout_s: float = 20.0, what: str = "the operator driving the twin") -> bool:
    """Wait until the operator's hand is followed; False (and a failure in `m`) if not within `timeout_s`."""
    try:
        wait_for(lambda: r.following, timeout_s=timeout_s, what=what)
        return True
    except AssertionError as e:
        c = r.server.status().counters
        hands = {k: v for k, v in c.items() if k.startswith(("received.operator_hand", "dropped.operator_hand"))}
        m.expect(False, f"{e} (control: {r.server.arbiter.state}; hands: {hands})")
        return False


def wait_static(r: Rig, quiet_s: float = 0.3, timeout_s: float = 10.0) -> np.ndarray:
    """Wait until the set-point has not moved for quiet_s (polled in windows of quiet_s); its flange position."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        t = time.monotonic()
        time.sleep(quiet_s)  # one observation window; the condition is checked on what arrived in it
        sps = r.rec.setpoints_since(t)
        if len(sps) > 5 and np.ptp(np.array([s.q for s in sps]), axis=0).max() < 1e-7:
            return sps[-1].flange_position.copy()
    raise AssertionError(f"the set-point did not come to rest within {timeout_s:g} s")


def measure_window(r: Rig, m: Metrics, t0: float, tick0: int) -> None:
    """Tick rate, joint speeds, set-point steps on the wire and driver commands since t0."""
    wall = time.monotonic() - t0
    ticks = r.server.tick - tick0
    m.tick_rate_hz = ticks / wall
    m.expect(ticks > 0, "the tick did not advance during the scenario")  # a stopped loop is a failure
    m.expect_speed(m.tick_rate_hz >= MIN_TICK_RATE, f"tick rate {m.tick_rate_hz:.1f} Hz < {MIN_TICK_RATE:.0f} Hz")
    states = [s for s in list(r.rec.states) if s.state_t_ns >= time.time_ns() - wall * 1e9]
    if states:
        speed = np.max(np.abs(np.array([s.dq for s in states])), axis=0)
        over = speed - LIMITS.velocity
        m.over_speed_rad_s = max(0.0, float(over.max()))
        m.over_speed_joint = JOINT_NAMES[int(np.argmax(over))] if m.over_speed_rad_s > 0 else ""
        arm_over = float(over[:7].max())
        hand_ratio = float((speed[7:] / LIMITS.velocity[7:]).max())
        m.expect(arm_over <= 0.0, f"an arm joint exceeded its velocity limit by {arm_over:.3f} rad/s")
        m.expect(hand_ratio <= HAND_OVERSHOOT_TOLERATED,
                 f"a finger reached {hand_ratio:.2f} x its velocity limit (> {HAND_OVERSHOOT_TOLERATED})")
    sps = sorted(r.rec.setpoints_since(t0), key=lambda s: s.tick)
    wire_ratio = 0.0
    for a, b in zip(sps, sps[1:]):
        k = b.tick - a.tick
        if k >= 1:
            wire_ratio = max(wire_ratio, float(np.max(np.abs(b.q - a.q) / (k * MAX_STEP))))
    m.step_ratio = max(r.spy.worst_step_ratio, wire_ratio)
    m.unsafe = r.spy.unsafe
    m.expect(m.step_ratio <= 1 + 1e-6, f"a set-point step exceeded the safety bound ({m.step_ratio:.3f} x)")
    m.expect(m.unsafe == 0, f"{m.unsafe} unsafe commands reached the driver")
    c = r.server.status().counters
    m.callback_errors = len(r.errors.records)
    m.expect(m.callback_errors == 0, f"{m.callback_errors} exceptions in Zenoh callbacks ({r.errors.summary()})")
    m.rejected = int(c.get("rejected", 0))
    m.stale = int(c.get("dropped.operator_hand.stale", 0))
    m.lost = int(sum(v for k, v in c.items() if k.startswith("seq.") and k.endswith(".lost")))


def follow_move(r: Rig, src: MovableSource, m: Metrics, delta_xr: np.ndarray = DELTA_XR, move_s: float = 0.8,
                settle_timeout_s: float = 8.0, drive_timeout_s: float = 20.0, gaps_may_reanchor: bool = False,
                stalls_may_reanchor: bool = False) -> None:
    """The operator moves by delta_xr (and closes the fingers to 0.6) in move_s; the twin must reach the mapped
    target within TWIN_TOL_M and the measured robot within MEASURED_TOL_M, with no re-anchoring of the clutch.

    gaps_may_reanchor (needs the rig's log_hands): the control core's rule for loss bursts. A gap in the hands
    reaching the server shorter than the freshness window (the silence timeout) must leave no slip; a longer one
    releases the clutch, which re-anchors on the next hand without moving (documented: resuming never moves
    toward where the hand went meanwhile). Then each re-anchor must be explained by such a gap, and the end point
    is not judged (the operator's hand moved while nothing arrived).

    stalls_may_reanchor (needs log_hands): the same rule, but only a gap that a stall of this whole process
    (Rig.stalls) covers for at least half its length explains a re-anchor: a machine that stalls every process
    for longer than the window (this VM: once 1.02 s under load) is not the link's fault, while a gap the link or
    the server made with the process running still fails."""
    if not wait_driving(r, m, drive_timeout_s):
        return
    anchor = wait_static(r)
    expected = anchor + R_XR_TO_ROBOT @ delta_xr
    start = src.position.copy()
    anchors0 = r.anchors
    n_arrivals0 = len(r.hand_arrivals)
    t0, tick0 = time.monotonic(), r.server.tick
    n = max(2, int(move_s * 100))
    t_start = time.monotonic()
    for i, u in enumerate(np.linspace(0.0, 1.0, n)):  # paced on the clock: a late wake-up does not stretch it
        s = 3 * u**2 - 2 * u**3
        src.position = start + s * delta_xr
        src.flexion = np.full(5, 0.6 * s)
        time.sleep(max(0.0, t_start + (i + 1) * move_s / n - time.monotonic()))
    twin_err = lambda: float(np.linalg.norm(r.rec.last_setpoint().flange_position - expected))
    meas_err = lambda: float(np.linalg.norm(flange_position(r.rec.last_state().q) - expected))
    try:
        wait_for(lambda: twin_err() < TWIN_TOL_M, timeout_s=settle_timeout_s, what="the twin at the target")
        wait_for(lambda: meas_err() < MEASURED_TOL_M, timeout_s=3.0, what="the robot at the target")
    except AssertionError:
        pass  # measured and reported below
    r.rec.wait_setpoints_since(time.monotonic(), int(0.3 * TICK_HZ))  # let it settle: 0.3 s of set-points
    m.twin_err_mm = twin_err() * 1e3
    m.measured_err_mm = meas_err() * 1e3
    m.reanchors = r.anchors - anchors0
    if gaps_may_reanchor or stalls_may_reanchor:
        arrivals = [t for t, _ in r.hand_arrivals[n_arrivals0:]]
        gaps_ms = np.diff(arrivals) * 1e3 if len(arrivals) > 1 else np.zeros(0)
        window_ms = r.server.config.arbiter.silence_timeout_s * 1e3
        long = [(a, b) for a, b, g in zip(arrivals, arrivals[1:], gaps_ms) if g >= window_ms - 5.0]  # 5 ms: the
        # server's tick sees a gap a tick late
        what = "gaps longer than the window"
        if not gaps_may_reanchor:  # only those a stall of the process explains
            long = [(a, b) for a, b in long if any(min(b, s1) - max(a, s0) >= 0.5 * (b - a) for s0, s1 in r.stalls)]
            what = "gaps longer than the window in a stall of this process"
        long_gaps = len(long)
        m.note(f"hand gaps at the server: longest {gaps_ms.max() if len(gaps_ms) else 0:.0f} ms, {long_gaps} "
               f"{what}; {len(r.stalls)} process stall(s); {m.reanchors} re-anchor(s)")
        if m.reanchors:
            m.expect(m.reanchors <= long_gaps, f"{m.reanchors} re-anchors but only {long_gaps} {what}: a shorter "
                                               f"burst (or a gap not of the machine's making) slipped the clutch")
            measure_window(r, m, t0, tick0)
            return
    m.expect(m.twin_err_mm < TWIN_TOL_M * 1e3, f"twin {m.twin_err_mm:.2f} mm from the operator's target")
    m.expect(m.measured_err_mm < MEASURED_TOL_M * 1e3, f"robot {m.measured_err_mm:.2f} mm from the target")
    if m.reanchors:
        recent = [c.reason for c in list(r.server.arbiter.changes)[-3:]]
        m.expect(False, f"the clutch re-anchored {m.reanchors} times mid-move (last changes of control: {recent})")
    measure_window(r, m, t0, tick0)


def move_for(src: MovableSource, seconds: float, amplitude: float = 0.03) -> None:
    """Keep the hand moving for `seconds`: one slow circle, back where it started (no drift)."""
    start, t0 = src.position.copy(), time.monotonic()
    while (t := time.monotonic() - t0) < seconds:
        a = 2 * math.pi * t / seconds
        src.position = start + amplitude * np.array([math.sin(a), 0.0, math.cos(a) - 1.0])
        time.sleep(0.01)
    src.position = start


def expect_hold(r: Rig, m: Metrics, t_cut: float, why: str) -> None:
    """Hold no earlier than the silence timeout after the last message heard (the arbiter's own times), within
    3 s, and its set-points frozen. Later than the timeout + HOLD_SLACK_MS after the cut (by this process's clock)
    is reported as slow, not failed: the rule itself (hold at the first tick past the timeout) is proven on an
    injected clock (tests/test_arbitration.py, tests/test_control_core.py); here a loaded machine delays the tick
    and this poll."""
    timeout = r.server.config.arbiter.silence_timeout_s
    n0 = len(r.server.arbiter.changes)
    try:
        wait_for(lambda: r.server.arbiter.state[0] == "hold", timeout_s=3, what="hold on silence")
    except AssertionError:
        m.expect(False, "no hold within 3 s of silence")
        return
    m.hold_delay_ms = (time.monotonic() - t_cut) * 1e3
    m.expect_speed(m.hold_delay_ms <= timeout * 1e3 + HOLD_SLACK_MS,
                   f"held {m.hold_delay_ms:.0f} ms after the cut (timeout {timeout * 1e3:.0f} ms)")
    changes = list(r.server.arbiter.changes)
    change = next((c for c in changes[n0:] if c.source == "hold"), changes[-1]) if len(changes) > n0 else changes[-1]
    client = r.server.arbiter._clients.get(change.holder or "")
    if client is not None and client.last_seen_ns < change.t_ns and "silent" in change.reason:
        silent_ms = (change.t_ns - client.last_seen_ns) / 1e6
        m.expect(silent_ms >= timeout * 1e3 - 1, f"held after only {silent_ms:.0f} ms of silence")
    m.expect(why in change.reason, f"hold reason {change.reason!r}")
    # The hold's own set-points (a client that reconnects fast, as after a TCP reset, may drive again by now).
    hold_sps = lambda: [s for s in r.rec.setpoints_since(t_cut) if s.source == "hold"]
    try:
        wait_for(lambda: len(hold_sps()) > 5, timeout_s=3, what="the hold's set-points")
    except AssertionError:
        m.expect(False, "fewer than 6 set-points of the hold reached the wire")
        return
    m.expect(np.ptp(np.array([s.q for s in hold_sps()]), axis=0).max() < 1e-9, "the set-point moved during the hold")


def expect_resume(r: Rig, m: Metrics, held: TwinSetpoint, t_heal: float, within_s: float) -> None:
    """Control back by itself within `within_s` of the link healing, re-anchored: no set-point jump."""
    try:
        wait_for(lambda: r.server.arbiter.state[0] == "operator" and r.following, timeout_s=within_s,
                 what="the client back in control")
        m.note(f"control back by itself {(time.monotonic() - t_heal) * 1e3:.0f} ms after healing")
    except AssertionError:
        source, holder, why = r.server.arbiter.state
        m.expect(False, f"no control {within_s:.0f} s after healing (source={source}, holder={holder}: {why})")
        return
    r.rec.wait_setpoints_since(time.monotonic(), 30)  # ~0.25 s of set-points after it resumed
    jump = max(np.linalg.norm(s.flange_position - held.flange_position) for s in r.rec.setpoints_since(t_heal))
    m.expect(jump < 1e-3, f"the set-point jumped {jump * 1e3:.2f} mm on resume")
