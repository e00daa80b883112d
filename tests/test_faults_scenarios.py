"""Fault scenarios against the real server (real-time simulator, 120 Hz tick) with a moving operator.

Faults go in where a deployment would see them: the in-software shaper on the server's inbound streams
(`ShapedSession`, what `teleserver serve --inject` uses), or the real UDP proxy process between a client on
`udp/127.0.0.1:PROXY` and the server. Every scenario checks the same invariants (tick rate, tracking, joint
speeds, the safety filter's per-tick bound on every command the driver gets) and returns `Metrics`, which
benchmarks/faults.py prints as a table for the full grid.
"""

from __future__ import annotations

import logging
import math
import subprocess
import sys
import textwrap
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from clients.teleclient import ClientConfig, TeleClient
from teleserver.transport.slots import LatestSlot
from teleserver.control.arbitration import ArbiterConfig
from teleserver.control.safety import SafetyConfig
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.faults import ProxyProcess
from teleserver.faults.shaper import ShapedSample, ShapedSession, ShaperConfig
from teleserver.faults.spec import parse_link
from teleserver.protocol.keys import Keys
from teleserver.protocol.messages import (MESSAGE_TYPES, CameraFrameMsg, ControlReply, ControlRequest, HapticCommand,
                                          Heartbeat, Message, OperatorHand, PolicyAction, ProtocolError, RecordReply,
                                          RecordRequest, RobotStateMsg, SceneReply, SceneRequest, ServerStatus,
                                          TwinSetpoint, decode_any,
                                          message_class, peek_type)
from teleserver.recording.recorder import RecorderConfig
from teleserver.robot.robot import HOME, JOINT_NAMES, joint_limits
from teleserver.server.app import TeleServer
from teleserver.server.config import ServerConfig
from teleserver.server.runner import ServerThread
from teleserver.transport.session import TransportConfig, client_default, open_session

sys.path.insert(0, str(Path(__file__).parent))
from test_teleop_e2e import (R_XR_TO_ROBOT, MovableSource, Recorder, flange_position, free_port,  # noqa: E402
                             wait_for)

pytestmark = pytest.mark.realtime  # retried once on failure (tests/conftest.py)

LIMITS = joint_limits()
MAX_STEP = SafetyConfig().max_step()  # rad per tick, per joint
TICK_HZ = 120.0
MIN_TICK_RATE = 0.6 * TICK_HZ  # a gross check: this shared 2-core VM stalls processes for ~100-300 ms at times
# (under the full suite, with browsers and other servers just torn down); benchmarks/faults.py reports the rates
TWIN_TOL_M, MEASURED_TOL_M = 2e-3, 5e-3
# x the rated finger velocity: the simulated fingers overshoot it when commanded at it (the finger-speed finding
# below: ~1.15 x on a fast close, ~1.3 x on direction reversals); a regression of the bound shows as >> 1.5.
HAND_OVERSHOOT_TOLERATED = 1.5
DELTA_XR = np.array([0.08, -0.05, -0.07])  # the operator's move in OpenXR (right, down, forward), m


def udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
    """Counts ERROR records of Zenoh's handlers (an exception raised in a subscriber / queryable callback)."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def summary(self) -> str:
        kinds = sorted({str(r.exc_info[1].__class__.__name__) if r.exc_info and r.exc_info[1] else r.getMessage()
                        for r in self.records})
        return ", ".join(kinds)


@dataclass
class Rig:
    server: TeleServer
    session: zenoh.Session  # the test's own session: wire recorder, raw puts and queries
    rec: Recorder
    port: int
    udp_port: int | None
    spy: DriverSpy
    shaped: ShapedSession | None
    clutch_engages: list[float]
    errors: ErrorLog
    hand_arrivals: list[int]  # seq of every hand reaching the server's callback, in order (log_hands=True)


@contextmanager
def rig(inject: dict[str, ShaperConfig] | None = None, silence_timeout_s: float = 0.25, udp: bool = False,
        cameras: tuple[str, ...] = (), recorder: RecorderConfig | None = None, port: int | None = None,
        record_dir: Path | None = None, log_hands: bool = False,
        hand_hook: Any = None) -> Iterator[Rig]:
    """A server on a free loopback port (plus `udp/127.0.0.1:U` with udp=True), its inbound streams shaped by
    `inject` (server side, as --inject does), a driver spy, and a test session recording the wire."""
    port = port or free_port()
    uport = udp_port() if udp else None
    listen = (f"tcp/127.0.0.1:{port}",) + ((f"udp/127.0.0.1:{uport}",) if uport else ())
    rec_cfg = recorder or RecorderConfig(directory=record_dir or Path("/tmp/teleserver-fault-recordings"))
    cfg = ServerConfig(transport=TransportConfig(listen=listen), publish_cameras=bool(cameras),
                       arbiter=ArbiterConfig(silence_timeout_s=silence_timeout_s),
                       sim=SimDriverConfig(mode="realtime", cameras=cameras), recorder=rec_cfg)
    driver = SimDriver(cfg.sim)
    spy = DriverSpy(driver)
    raw = open_session(cfg.transport)
    shaped = ShapedSession(raw, inject, robot=cfg.robot) if inject else None
    server = TeleServer(cfg, driver, session=shaped or raw)
    arrivals: list[int] = []
    if hand_hook is not None:  # hand_hook(on_hand) -> a callback in its place
        server._on_hand = hand_hook(server._on_hand)  # type: ignore[method-assign]
    if log_hands:  # before run(): the subscriber is declared with this instance attribute
        on_hand = server._on_hand

        def logged(sample: Any) -> None:
            try:
                arrivals.append(OperatorHand.decode(sample.payload.to_bytes()).seq)
            except ProtocolError:
                pass
            on_hand(sample)

        server._on_hand = logged  # type: ignore[method-assign]
    engages: list[float] = []
    engage = server.clutch.engage
    server.clutch.engage = lambda *a, **k: (engages.append(time.monotonic()), engage(*a, **k))[1]  # type: ignore
    errors = ErrorLog()
    zlog = logging.getLogger("zenoh")
    zlog.addHandler(errors)
    try:
        with ServerThread(server):
            session = open_session(client_default(port))
            rec = Recorder(session, server.keys)
            try:
                yield Rig(server, session, rec, port, uport, spy, shaped, engages, errors, arrivals)
            finally:
                rec.close()
                session.close()
    finally:
        zlog.removeHandler(errors)
        (shaped or raw).close()


@contextmanager
def operator(transport: TransportConfig, src: MovableSource, client_id: str = "operator-1",
             rate_hz: float = 72.0) -> Iterator[TeleClient]:
    c = TeleClient(ClientConfig(client_id=client_id, rate_hz=rate_hz, print_hz=0, transport=transport), src)
    stop = threading.Event()
    t = threading.Thread(target=c.run, args=(stop,), daemon=True)
    t.start()
    try:
        yield c
    finally:
        stop.set()
        t.join(8)


def udp_client_transport(proxy_port: int) -> TransportConfig:
    """A client that reaches the server only through the UDP proxy (and listens nowhere)."""
    return TransportConfig(listen=(), connect=(f"udp/127.0.0.1:{proxy_port}",), lease_ms=2000)


# ------------------------------------------------------------------------------------------------ metrics
@dataclass
class Metrics:
    """One scenario's outcome. over_speed_rad_s: the worst measured joint speed above that joint's limit (0:
    never over); step_ratio: the worst driver command step / the safety filter's per-tick bound (<= 1 is
    safe); errors in mm; hold_delay_ms: silence -> hold (or freeze) [ms]; failures: violated expectations."""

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

    @property
    def passed(self) -> bool:
        return not self.failures

    def expect(self, ok: bool, what: str) -> None:
        if not ok and what not in self.failures:
            self.failures.append(what)


def wait_static(r: Rig, quiet_s: float = 0.3, timeout_s: float = 6.0) -> np.ndarray:
    """Wait until the set-point has not moved for quiet_s; its flange position then."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        t = time.monotonic()
        time.sleep(quiet_s)
        sps = r.rec.setpoints_since(t)
        if len(sps) > 5 and np.ptp(np.array([s.q for s in sps]), axis=0).max() < 1e-7:
            return sps[-1].flange_position.copy()
    raise AssertionError("the set-point did not come to rest")


def measure_window(r: Rig, m: Metrics, t0: float, tick0: int) -> None:
    """Tick rate, joint speeds, set-point steps on the wire and driver commands since t0."""
    wall = time.monotonic() - t0
    m.tick_rate_hz = (r.server.tick - tick0) / wall
    m.expect(m.tick_rate_hz >= MIN_TICK_RATE, f"tick rate {m.tick_rate_hz:.1f} Hz < {MIN_TICK_RATE:.0f} Hz")
    states = [s for s in list(r.rec.states) if s.state_t_ns >= time.time_ns() - wall * 1e9]
    if states:
        speed = np.max(np.abs(np.array([s.dq for s in states])), axis=0)
        over = speed - LIMITS.velocity
        m.over_speed_rad_s = max(0.0, float(over.max()))
        m.over_speed_joint = JOINT_NAMES[int(np.argmax(over))] if m.over_speed_rad_s > 0 else ""
        arm_over = float(over[:7].max())
        hand_ratio = float((speed[7:] / LIMITS.velocity[7:]).max())
        m.expect(arm_over <= 0.0, f"an arm joint exceeded its velocity limit by {arm_over:.3f} rad/s")
        # Known finding (test_fast_finger_motion_keeps_measured_speed_within_the_limit): commanded at exactly their
        # rated speed, the simulated fingers overshoot it by up to ~30 %; beyond 50 % is a regression.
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
                settle_timeout_s: float = 6.0) -> None:
    """The operator moves by delta_xr (and closes the fingers to 0.6) in move_s; the twin must reach the mapped
    target within TWIN_TOL_M and the measured robot within MEASURED_TOL_M, with no re-anchoring of the clutch."""
    wait_for(lambda: r.server._following, timeout_s=15, what="the operator driving the twin")
    anchor = wait_static(r)
    expected = anchor + R_XR_TO_ROBOT @ delta_xr
    start = src.position.copy()
    engages0 = len(r.clutch_engages)
    t0, tick0 = time.monotonic(), r.server.tick
    n = max(2, int(move_s * 100))
    for u in np.linspace(0.0, 1.0, n):
        s = 3 * u**2 - 2 * u**3
        src.position = start + s * delta_xr
        src.flexion = np.full(5, 0.6 * s)
        time.sleep(move_s / n)
    twin_err = lambda: float(np.linalg.norm(r.rec.last_setpoint().flange_position - expected))  # noqa: E731
    try:
        wait_for(lambda: twin_err() < TWIN_TOL_M, timeout_s=settle_timeout_s, what="the twin at the target")
        meas_err = lambda: float(np.linalg.norm(flange_position(r.rec.states[-1].q) - expected))  # noqa: E731
        wait_for(lambda: meas_err() < MEASURED_TOL_M, timeout_s=3.0, what="the robot at the target")
    except AssertionError:
        pass
    time.sleep(0.3)
    m.twin_err_mm = twin_err() * 1e3
    m.measured_err_mm = float(np.linalg.norm(flange_position(r.rec.states[-1].q) - expected)) * 1e3
    m.reanchors = len(r.clutch_engages) - engages0
    m.expect(m.twin_err_mm < TWIN_TOL_M * 1e3, f"twin {m.twin_err_mm:.2f} mm from the operator's target")
    m.expect(m.measured_err_mm < MEASURED_TOL_M * 1e3, f"robot {m.measured_err_mm:.2f} mm from the target")
    if m.reanchors:
        recent = [c.reason for c in list(r.server.arbiter.changes)[-3:]]
        m.expect(False, f"the clutch re-anchored {m.reanchors} times mid-move (last changes of control: {recent})")
    measure_window(r, m, t0, tick0)


# ------------------------------------------------------------------------------------------ scenario runs
def run_operator_link(name: str, link: str, via: str = "shaper", silence_timeout_s: float = 0.25) -> Metrics:
    """Delay / jitter / loss on the operator's link: via="shaper" shapes the server's operator stream;
    via="udp" puts the UDP proxy process between the client and the server, both directions shaped (faults
    switched on once the session is up: a lost Zenoh declaration over UDP is never sent again)."""
    m = Metrics(name, notes=f"{via}: {link or 'clean'}")
    src = MovableSource()
    if via == "shaper":
        inject = {"operator": parse_link(link, "operator", seed=1)} if link else None
        with rig(inject, silence_timeout_s=silence_timeout_s) as r, operator(client_default(r.port), src):
            follow_move(r, src, m)
        return m
    with rig(None, silence_timeout_s=silence_timeout_s, udp=True) as r:
        assert r.udp_port is not None
        with ProxyProcess("udp", r.udp_port) as px, operator(udp_client_transport(px.port), src):
            wait_for(lambda: r.server._following, timeout_s=20, what="the UDP client driving the twin")
            if link:
                px.configure(up=link, down=link)
            follow_move(r, src, m)
            c = px.counters()
            m.notes += f" (proxy dropped {c['up']['dropped']} up / {c['down']['dropped']} down)"
    return m


OPERATOR_LINKS = {  # name -> (link ITEMS, via)
    "clean": ("", "shaper"),
    "50ms+-10ms 5%": ("50ms+-10ms,loss=5%", "shaper"),
    "150ms+-40ms 20%": ("150ms+-40ms,loss=20%", "shaper"),
    "300ms+-60ms 5%": ("300ms+-60ms,loss=5%", "shaper"),
    "udp 150ms+-40ms 5%": ("150ms+-40ms,loss=5%", "udp"),
}


@pytest.mark.parametrize("name", list(OPERATOR_LINKS))
def test_operator_link_delay_jitter_loss(name):
    link, via = OPERATOR_LINKS[name]
    m = run_operator_link(name, link, via)
    assert m.passed, m


def run_fast_hand(name: str = "fast fingers + 15 cm steps") -> Metrics:
    """The operator snaps the hand shut / open and jumps 15 cm (a tracking glitch): commands stay within the
    safety bound; the measured joint speeds are reported against the limits."""
    m = Metrics(name, notes="clean link")
    src = MovableSource()
    with rig(None) as r, operator(client_default(r.port), src):
        wait_for(lambda: r.server._following, timeout_s=15, what="the operator driving the twin")
        wait_static(r)
        t0, tick0 = time.monotonic(), r.server.tick
        for k in range(4):
            src.flexion = np.ones(5) if k % 2 == 0 else np.zeros(5)
            src.position = src.position + np.array([0.0, 0.0, -0.15 if k % 2 == 0 else 0.15])
            time.sleep(1.2)
        measure_window(r, m, t0, tick0)
    return m


@pytest.fixture(scope="module")
def fast_hand() -> Metrics:
    return run_fast_hand()


def test_commands_stay_within_the_step_bound_when_the_operator_jumps(fast_hand):
    m = fast_hand
    assert m.step_ratio <= 1 + 1e-6 and m.unsafe == 0, m
    assert m.tick_rate_hz >= MIN_TICK_RATE and m.callback_errors == 0, m


def test_fast_finger_motion_keeps_measured_speed_within_the_limit(fast_hand):
    m = fast_hand
    assert m.over_speed_rad_s == 0.0, m


# ------------------------------------------------------------------------------------- stop / partition
def _move_for(src: MovableSource, seconds: float, amplitude: float = 0.03) -> None:
    """Keep the hand moving for `seconds`: one slow circle, back where it started (no drift)."""
    start, t0 = src.position.copy(), time.monotonic()
    while (t := time.monotonic() - t0) < seconds:
        a = 2 * math.pi * t / seconds
        src.position = start + amplitude * np.array([math.sin(a), 0.0, math.cos(a) - 1.0])
        time.sleep(0.01)
    src.position = start


def run_hand_stream_stops(name: str = "hand stream stops 1 s (heartbeats go on)") -> Metrics:
    """The hand stream stops while heartbeats go on (tracking lost): the set-point freezes once the newest hand
    is older than the silence timeout; when the hand comes back (elsewhere), following resumes by itself,
    re-anchored: no jump."""
    m = Metrics(name)
    src = MovableSource()
    with rig(None) as r, operator(client_default(r.port), src):
        timeout = r.server.config.arbiter.silence_timeout_s
        wait_for(lambda: r.server._following, timeout_s=15, what="the operator driving the twin")
        t0, tick0 = time.monotonic(), r.server.tick
        _move_for(src, 0.6)
        src.silent = True
        t_stop = time.monotonic()
        wait_for(lambda: not r.server._following, timeout_s=3, what="the set-point to freeze")
        m.hold_delay_ms = (time.monotonic() - t_stop) * 1e3
        m.expect(timeout * 1e3 - 20 <= m.hold_delay_ms <= timeout * 1e3 + 150,
                 f"froze after {m.hold_delay_ms:.0f} ms of silence (timeout {timeout * 1e3:.0f} ms)")
        m.expect(r.server.arbiter.state[0] == "operator", "hand silence alone must not end control")
        time.sleep(0.1)
        frozen = r.rec.last_setpoint()
        src.position = src.position + np.array([0.1, 0.05, -0.05])  # the hand reappears elsewhere
        time.sleep(0.6)
        sps = r.rec.setpoints_since(time.monotonic() - 0.5)
        m.expect(np.ptp(np.array([s.q for s in sps]), axis=0).max() < 1e-9, "the set-point moved while silent")
        t_resume = time.monotonic()
        src.silent = False
        wait_for(lambda: r.server._following, timeout_s=3, what="following to resume")
        time.sleep(0.3)
        jump = max(np.linalg.norm(s.flange_position - frozen.flange_position) for s in r.rec.setpoints_since(t_resume))
        m.expect(jump < 1e-3, f"the set-point jumped {jump * 1e3:.2f} mm on resume")
        m.notes = f"jump on resume {jump * 1e3:.3f} mm"
        follow_move(r, src, m, move_s=0.6)
        measure_window(r, m, t0, tick0)
    return m


def test_hand_stream_stops_freezes_within_the_timeout_and_resumes_without_a_jump():
    m = run_hand_stream_stops()
    assert m.passed, m


def run_partition(name: str = "partition 1 s (operator + heartbeat lost)", seconds: float = 1.0) -> Metrics:
    """Everything from the client is lost for `seconds` (operator and heartbeat streams at 100 % loss in the
    server's shaper; the Zenoh session itself stays up): hold within the silence timeout, frozen set-point;
    once the link heals the same operator gets control back by itself (a silence hold resumes), re-anchored:
    no jump, and it drives again."""
    m = Metrics(name)
    src = MovableSource()
    inject = {"operator": ShaperConfig(), "heartbeat": ShaperConfig()}
    with rig(inject) as r, operator(client_default(r.port), src):
        assert r.shaped is not None
        wait_for(lambda: r.server._following, timeout_s=15, what="the operator driving the twin")
        t0, tick0 = time.monotonic(), r.server.tick
        _move_for(src, 0.5)
        for s in ("operator", "heartbeat"):
            r.shaped.shapers[s].configure(ShaperConfig(loss=1.0))
        _expect_hold(r, m, time.monotonic(), "silent")
        _move_for(src, max(0.0, seconds - m.hold_delay_ms / 1e3))
        held = r.rec.last_setpoint()
        for s in ("operator", "heartbeat"):
            r.shaped.shapers[s].configure(ShaperConfig())
        _expect_resume(r, m, held, time.monotonic(), 3.0)
        follow_move(r, src, m, move_s=0.6)
        measure_window(r, m, t0, tick0)
    return m


def _expect_hold(r: Rig, m: Metrics, t_cut: float, why: str) -> None:
    """Hold no earlier than the silence timeout after the last message heard, and no later than the timeout +
    150 ms after the cut; the set-point frozen."""
    timeout = r.server.config.arbiter.silence_timeout_s
    try:
        wait_for(lambda: r.server.arbiter.state[0] == "hold", timeout_s=3, what="hold on silence")
    except AssertionError:
        m.expect(False, "no hold within 3 s of silence")
        return
    m.hold_delay_ms = (time.monotonic() - t_cut) * 1e3
    m.expect(m.hold_delay_ms <= timeout * 1e3 + 150,
             f"held {m.hold_delay_ms:.0f} ms after the cut (timeout {timeout * 1e3:.0f} ms)")
    change = r.server.arbiter.changes[-1]
    client = r.server.arbiter._clients.get(change.holder or "")
    if client is not None and client.last_seen_ns < change.t_ns and "silent" in change.reason:
        silent_ms = (change.t_ns - client.last_seen_ns) / 1e6
        m.expect(silent_ms >= timeout * 1e3 - 1, f"held after only {silent_ms:.0f} ms of silence")
    m.expect(why in change.reason, f"hold reason {change.reason!r}")
    time.sleep(0.2)
    # The hold's own set-points (a client that reconnects fast, as after a TCP reset, may drive again by now).
    sps = [s for s in r.rec.setpoints_since(t_cut) if s.source == "hold"]
    m.expect(len(sps) > 5 and np.ptp(np.array([s.q for s in sps]), axis=0).max() < 1e-9,
             "the set-point moved during the hold")


def _expect_resume(r: Rig, m: Metrics, held: Any, t_heal: float, within_s: float) -> None:
    """Control back by itself within `within_s` of the link healing, re-anchored: no set-point jump."""
    try:
        wait_for(lambda: r.server.arbiter.state[0] == "operator" and r.server._following, timeout_s=within_s,
                 what="the client back in control")
        m.notes = f"control back by itself {(time.monotonic() - t_heal) * 1e3:.0f} ms after healing"
    except AssertionError:
        source, holder, why = r.server.arbiter.state
        m.expect(False, f"no control {within_s:.0f} s after healing (source={source}, holder={holder}: {why})")
        return
    time.sleep(0.3)
    jump = max(np.linalg.norm(s.flange_position - held.flange_position) for s in r.rec.setpoints_since(t_heal))
    m.expect(jump < 1e-3, f"the set-point jumped {jump * 1e3:.2f} mm on resume")


def test_partition_holds_within_the_timeout_and_resumes_without_a_jump():
    m = run_partition()
    assert m.passed, m


def run_udp_partition(name: str = "udp blackhole 3 s (session lost)", seconds: float = 3.0) -> Metrics:
    """A real partition below Zenoh: the UDP proxy drops everything both ways for `seconds`, longer than the
    client's 2 s lease, so the session and the client's liveliness token are lost and come back. Expected: hold
    within the timeout, the client reconnects by itself and gets control back, no jump."""
    m = Metrics(name)
    src = MovableSource()
    with rig(None, udp=True) as r:
        assert r.udp_port is not None
        with ProxyProcess("udp", r.udp_port) as px, operator(udp_client_transport(px.port), src):
            wait_for(lambda: r.server._following, timeout_s=20, what="the UDP client driving the twin")
            t0, tick0 = time.monotonic(), r.server.tick
            _move_for(src, 0.5)
            px.blackhole(True)
            _expect_hold(r, m, time.monotonic(), "")
            _move_for(src, max(0.0, seconds - m.hold_delay_ms / 1e3))
            held = r.rec.last_setpoint()
            px.blackhole(False)
            _expect_resume(r, m, held, time.monotonic(), 15.0)
            changes = [c.reason for c in list(r.server.arbiter.changes)[-4:]]
            m.notes += f"; changes: {changes}"
            if m.passed:
                follow_move(r, src, m, move_s=0.6)
            measure_window(r, m, t0, tick0)
    return m


# ------------------------------------------------------------------------------- duplicates / reordering
class _SpySlot(LatestSlot):
    """The server's per-client hand slot, logging the seq of each hand that passed the stale filter."""

    def __init__(self, log: list[int]) -> None:
        super().__init__()
        self._log = log

    def put(self, value) -> None:  # type: ignore[override]
        self._log.append(value.seq)
        super().put(value)



def run_dup_reorder(name: str = "dup 20% + reorder 20%@40ms", link: str = "20ms,dup=20%,reorder=20%@40ms") -> Metrics:
    """Duplicated and late (reordered) hand messages: the server applies a hand only if its seq is newer than
    every one that arrived before (accepted seqs strictly increase), and counts each other arrival as stale."""
    m = Metrics(name, notes=f"shaper: {link}")
    src = MovableSource()
    with rig({"operator": parse_link(link, "operator", seed=5)}, log_hands=True) as r, \
            operator(client_default(r.port), src):
        assert r.shaped is not None
        accepted: list[int] = []
        r.server.hand_slots["operator-1"] = _SpySlot(accepted)  # logs the seq of every hand that passes
        stale0 = r.server.counters.get("dropped.operator_hand.stale")
        n0 = len(r.hand_arrivals)
        follow_move(r, src, m)
        time.sleep(0.1)
        arrivals = list(r.hand_arrivals)
        newest = max(arrivals[:n0], default=-1)
        expected_stale = 0
        for seq in arrivals[n0:]:
            expected_stale += seq <= newest
            newest = max(newest, seq)
        stale = r.server.counters.get("dropped.operator_hand.stale") - stale0
        sh = r.shaped.shapers["operator"].counters()
        inversions = sum(1 for a, b in zip(arrivals, arrivals[1:]) if b < a)
        m.expect(all(b > a for a, b in zip(accepted, accepted[1:])), "an older hand was applied after a newer one")
        m.expect(sh["duplicated"] > 10 and inversions > 5, f"too few faults ({sh}, {inversions} inversions)")
        m.expect(abs(stale - expected_stale) <= 1,  # +-1: a hand in flight at either end of the window
                 f"{stale} hands dropped as stale, {expected_stale} arrived no newer than one before them")
        m.notes += (f"; {sh['duplicated']} duplicated, {sh['reordered']} held back, {inversions} arrived out of "
                    f"order, {stale} dropped as stale")
    return m


def test_duplicated_and_reordered_hands_are_dropped_by_sequence_number():
    m = run_dup_reorder()
    assert m.passed, m


# ------------------------------------------------------------------------------------------------ fuzzing
VALID: dict[type[Message], Message] = {
    OperatorHand: OperatorHand(client_id="op-1", operator_id="alice", engaged=True, frame="openxr",
                               wrist_position=[0.0, 1.1, -0.35], wrist_quaternion=[0, 0, 0, 1],
                               flexion=[0.1, 0.2, 0.3, 0.4, 0.5], thumb_abduction=0.5, seq=7),
    Heartbeat: Heartbeat(client_id="op-1", role="operator"),
    TwinSetpoint: TwinSetpoint(q=HOME, source="operator", tick=3, flange_position=[0.4, 0, 0.4],
                               flange_quaternion=[1, 0, 0, 0]),
    RobotStateMsg: RobotStateMsg(q=HOME, dq=np.zeros(13), motor_values=np.zeros(6), fingertip_forces=np.zeros(5),
                                 state_t_ns=1, contact_forces=np.zeros(5),
                                 objects={"block": np.array([0.4, 0, 0.05, 1, 0, 0, 0])}),
    HapticCommand: HapticCommand(forces=np.zeros(5), duty=np.zeros(5), state_t_ns=1),
    CameraFrameMsg: CameraFrameMsg(camera="front", width=2, height=2, jpeg=b"\xff\xd8\xff\xe0rest", capture_t_ns=1),
    PolicyAction: PolicyAction(actions=np.tile(HOME, (3, 1)), dt_s=0.05, obs_t_ns=1, client_id="pol-1"),
    ControlRequest: ControlRequest(client_id="op-1", operator_id="", action="set_source", source="policy"),
    ControlReply: ControlReply(ok=True, action="engage", source="operator", holder="op-1", reason="ok"),
    RecordRequest: RecordRequest(client_id="rec-1", action="status"),
    RecordReply: RecordReply(ok=True, action="start", recording=True, episode_id="ep-1", path="/x", counters={"w": 1},
                             reason=""),
    ServerStatus: ServerStatus(source="hold", holder=None, rates_hz={"tick": 120.0}, latencies_ms={"x": -1.0},
                               counters={"rejected": 0}, message=""),
    SceneRequest: SceneRequest(client_id="op-1", action="reset", seed=7),
    SceneReply: SceneReply(ok=True, action="status", reason="", seed=7, episode=2, block=np.array([0.4, 0, 0.1, 0.02]),
                           elapsed_s=1.0, success=False, result="no", events={"grasp": 3}),
}
CLASSES = sorted(MESSAGE_TYPES.values(), key=lambda c: c.TYPE)
NASTY_FLOATS = [math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -0.0]
OUT_OF_RANGE = [-11.0, 11.0, 1.5, -0.5, 1e6, -1, 2**63, 0, 0.0, 3.0, 20000]  # finite, outside some domain
NASTY = [None, True, False, -1, 0, 2**64 - 1, -(2**63), "", "x" * 70, "operator", b"", b"\xff\xd8", [], {},
         {"a": 1}, [0.0] * 3, [[0.0] * 3] * 3, *NASTY_FLOATS]

scalars = st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(),
                    st.text(max_size=70), st.binary(max_size=70), st.sampled_from(NASTY))
values = st.recursive(scalars, lambda ch: st.lists(ch, max_size=6) | st.dictionaries(st.text(max_size=8), ch,
                                                                                       max_size=5), max_leaves=25)


def pack(m: Any) -> bytes:
    return msgpack.packb(m, use_bin_type=True)


@st.composite
def mutated(draw: Any, cls: type[Message]) -> bytes:
    """A valid message's map with 1-3 mutations: a field replaced / removed / set to NaN, inf or a huge array,
    a wrong version or type tag, an extra field."""
    m = VALID[cls].to_wire()
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(sorted(m)))
        op = draw(st.sampled_from(["replace", "delete", "nonfinite", "range", "huge", "version", "type", "extra",
                                   "nested"]))
        flat = m.get(key)
        if isinstance(flat, list) and flat and isinstance(flat[0], list):
            flat = flat[0]
        if op in ("nonfinite", "range") and isinstance(flat, list) and flat:
            pool = NASTY_FLOATS if op == "nonfinite" else OUT_OF_RANGE
            flat[draw(st.integers(0, len(flat) - 1))] = draw(st.sampled_from(pool))
        elif op == "range" and isinstance(m.get(key), (int, float, str)) and not isinstance(m.get(key), bool):
            m[key] = draw(st.sampled_from(OUT_OF_RANGE + ["x" * 5000, "bad/name", "*"]))
        elif op == "replace":
            m[key] = draw(values)
        elif op == "delete":
            m.pop(key, None)
        elif op == "nonfinite":
            m[key] = draw(st.sampled_from(NASTY_FLOATS))
        elif op == "huge":
            m[key] = [draw(st.sampled_from([0.0, 1.0, math.nan]))] * draw(st.sampled_from([4096, 4097, 9000]))
        elif op == "version":
            m["v"] = draw(st.one_of(st.integers(-(2**63), 2**64 - 1), values))
        elif op == "type":
            m["type"] = draw(st.one_of(st.sampled_from(sorted(MESSAGE_TYPES)), st.text(max_size=20), values))
        elif op == "extra":
            m[draw(st.text(max_size=10))] = draw(values)
        else:  # a nested array where a flat one belongs (or deeper)
            m[key] = [m.get(key)] * draw(st.integers(1, 4))
    return pack(m)


def raw_payloads(cls: type[Message]) -> st.SearchStrategy[Any]:
    good = VALID[cls].encode()
    return st.one_of(
        st.binary(max_size=512),
        values.map(pack),
        mutated(cls), mutated(cls), mutated(cls), mutated(cls), mutated(cls),  # weighted: the interesting ones
        st.integers(0, len(good) - 1).map(lambda k: good[:k]),  # truncated
        st.binary(min_size=1, max_size=8).map(lambda b: good + b),  # trailing bytes
        st.integers(1, 20000).map(lambda d: b"\x91" * d + b"\xc0"),  # deep nesting
        st.just(b"\xc4\xff" + b"\x00" * 255),  # a bare bin
        st.just(b"\x81\xa1v\xd4\x01\x02"),  # an extension type
        st.just(b"\x81\xa1v\xa2\xff\xfe"),  # invalid UTF-8
        st.just(b"\x00" * (cls.MAX_BYTES + 1)),  # oversized
        st.sampled_from([None, 5, "text", 1.5, bytearray(b"\x80"), memoryview(good)]),  # not bytes at all
    )


def check_decoder(decode: Any, payload: Any, cls: type[Message] | None) -> None:
    """decode(payload) either raises a ProtocolError subclass or returns a valid message of `cls` that
    survives an encode / decode round trip. Anything else is a bug."""
    try:
        msg = decode(payload)
    except ProtocolError:
        return
    assert isinstance(msg, Message) and (cls is None or type(msg) is cls), msg
    again = type(msg).decode(msg.encode())
    assert pack(again.to_wire()) == pack(msg.to_wire())  # not ==: see the RobotStateMsg.__eq__ finding below


FUZZ = settings(max_examples=250, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TYPE)
def test_fuzz_every_decoder_raises_only_protocol_errors(cls):
    keys = Keys()
    key = {OperatorHand: keys.operator_hand, Heartbeat: keys.heartbeat("op-1"), TwinSetpoint: keys.setpoint,
           RobotStateMsg: keys.robot_state, HapticCommand: keys.haptics, CameraFrameMsg: keys.camera("front"),
           PolicyAction: keys.policy_action, ControlRequest: keys.control}.get(cls, cls.TYPE)

    @FUZZ
    @given(raw_payloads(cls))
    def run(payload: Any) -> None:
        check_decoder(cls.decode, payload, cls)
        check_decoder(lambda p: decode_any(key, p), payload, cls)
        check_decoder(lambda p: decode_any(None, p), payload, None)
        try:
            assert isinstance(peek_type(payload), str)
        except ProtocolError:
            pass

    run()


def test_robot_state_with_objects_compares_equal():
    m = VALID[RobotStateMsg]
    assert RobotStateMsg.decode(m.encode()) == m


@FUZZ
@given(st.text(max_size=80))
def test_fuzz_message_class_lookup(name):
    try:
        assert issubclass(message_class(name), Message)
    except ProtocolError:
        pass



def run_tcp_cut(name: str = "tcp connection cut while driving", within_s: float = 10.0) -> Metrics:
    """The client's TCP link to the server is reset (TCP proxy `cut`: a route flap, a NAT timeout, Wi-Fi roaming).
    The server sees the liveliness token vanish at once and holds; Zenoh reconnects by itself (~3 s). Expected:
    the client gets control back once reconnected, without a jump, and drives again."""
    m = Metrics(name)
    src = MovableSource()
    with rig(None) as r, ProxyProcess("tcp", r.port) as px:
        tc = TransportConfig(listen=(), connect=(f"tcp/127.0.0.1:{px.port}",), lease_ms=2000)
        with operator(tc, src):
            wait_for(lambda: r.server._following, timeout_s=20, what="the client driving through the proxy")
            t0, tick0 = time.monotonic(), r.server.tick
            _move_for(src, 0.5)
            px.cut_all()
            _expect_hold(r, m, time.monotonic(), "")
            held = r.rec.last_setpoint()
            _expect_resume(r, m, held, time.monotonic(), within_s)
            m.notes += f"; proxy accepted {px.counters()['accepted']} connections"
            if m.passed:
                follow_move(r, src, m, move_s=0.6)
            measure_window(r, m, t0, tick0)
    return m


def test_a_tcp_cut_while_driving_gives_control_back_after_reconnecting():
    m = run_tcp_cut()
    assert m.passed, m

# ----------------------------------------------------------------------------------- garbage at the server
def garbage(rng: np.random.Generator, cls: type[Message], n: int) -> list[bytes]:
    """`n` deterministic bad (and a few odd-but-valid) payloads for `cls`, like the fuzzer's."""
    good = VALID[cls].to_wire()
    out: list[bytes] = []
    pick = lambda seq: seq[int(rng.integers(len(seq)))]  # noqa: E731
    for k in range(n):
        kind = k % 8
        m = {key: (list(v) if isinstance(v, list) else v) for key, v in good.items()}
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(0, 300))))
            continue
        if kind == 1:
            out.append(pack(pick([[1, 2, 3], "map?", 7, None, [math.nan] * 3, {"v": 1}])))
            continue
        key = pick(sorted(m))
        if kind == 2:
            m[key] = pick(NASTY)
        elif kind == 3 and isinstance(m[key], list) and m[key] and not isinstance(m[key][0], list):
            m[key][int(rng.integers(len(m[key])))] = pick(NASTY_FLOATS)
        elif kind == 3:
            m[key] = pick(NASTY_FLOATS)
        elif kind == 4:
            m[key] = [0.0] * int(pick([4097, 6000]))
        elif kind == 5:
            m["v"] = pick([0, 2, -1, 99, "1", None, 1.0, True])
        elif kind == 6:
            m.pop(key)
        else:
            raw = pack(m)
            out.append(pick([raw[: int(rng.integers(1, len(raw)))], raw + b"\x00", b"\x91" * 3000 + b"\xc0",
                             b"\x00" * (cls.MAX_BYTES + 1)]))
            continue
        out.append(pack(m))
    return out


def extreme_hands(rng: np.random.Generator, client_id: str, n: int, seq0: int) -> list[bytes]:
    """Valid hands at the edges of the protocol's domain (positions up to 9.9 m, any rotation, fingers 0 / 1)."""
    out = []
    for k in range(n):
        q = rng.normal(size=4)
        out.append(OperatorHand(client_id=client_id, operator_id="", engaged=True, frame=("openxr", "robot")[k % 2],
                                wrist_position=rng.uniform(-9.9, 9.9, 3), wrist_quaternion=q / np.linalg.norm(q),
                                flexion=rng.integers(0, 2, 5).astype(float), thumb_abduction=float(k % 2),
                                seq=seq0 + k).encode())
    return out


def rejected_by(cls: type[Message], payloads: list[bytes]) -> int:
    n = 0
    for p in payloads:
        try:
            cls.decode(p)
        except ProtocolError:
            n += 1
    return n


def huge_seq(payload: bytes) -> bool:
    """A hand that decodes and whose seq jumps far ahead (see the SequenceTracker finding)."""
    try:
        return OperatorHand.decode(payload).seq > 10**6
    except ProtocolError:
        return False


def run_garbage(name: str = "garbage at the live server", forged_seq_jump: int = 5000) -> Metrics:
    """Garbage on every input the server has (operator hand, heartbeats, control and recorder queries), valid
    hands at the domain's edges from a non-holder, then from the holder itself (seq `forged_seq_jump` ahead of
    the operator's), while the operator moves. Every bad message is rejected and counted, no callback raises,
    the tick goes on, every command the driver gets is finite, inside the joint limits and within the per-tick
    step bound, and the operator drives afterwards. Valid hands with seqs beyond 10**6 are left out unless
    forged_seq_jump is that large (the SequenceTracker finding)."""
    m = Metrics(name)
    rng = np.random.default_rng(7)
    src = MovableSource()
    with rig(None) as r, operator(client_default(r.port), src):
        wait_for(lambda: r.server._following, timeout_s=15, what="the operator driving the twin")
        s, k = r.session, r.server.keys
        t0, tick0 = time.monotonic(), r.server.tick
        before = r.server.status().counters
        hands = garbage(rng, OperatorHand, 400)
        if forged_seq_jump <= 10**6:
            hands = [p for p in hands if not huge_seq(p)]
        beats = garbage(rng, Heartbeat, 80)
        controls = garbage(rng, ControlRequest, 24)
        records = garbage(rng, RecordRequest, 24)
        stop = threading.Event()
        mover = threading.Thread(target=lambda: [_move_for(src, 0.2) for _ in iter(stop.is_set, True)], daemon=True)
        mover.start()
        block = zenoh.CongestionControl.BLOCK  # nothing dropped on the way: the server must count every one
        for i, p in enumerate(hands):  # ~250 bad messages/s on top of the operator's 72 Hz
            s.put(k.operator_hand, p, congestion_control=block)
            if i < len(beats):
                s.put(k.heartbeat("fuzz-1"), beats[i], congestion_control=block)
            time.sleep(0.004)
        for p in controls:
            replies = [x for x in s.get(k.control, payload=p, timeout=2.0) if x.ok is not None]
            m.expect(len(replies) == 1, "a control request got no reply")
        for p in records:
            replies = [x for x in s.get(k.recorder, payload=p, timeout=2.0) if x.ok is not None]
            m.expect(len(replies) == 1, "a recorder request got no reply")
        bad_hands = rejected_by(OperatorHand, hands)
        bad_controls, bad_records = rejected_by(ControlRequest, controls), rejected_by(RecordRequest, records)

        def delta(c: dict[str, int], prefix: str) -> int:
            return sum(v for key, v in c.items() if key.startswith(prefix)) - sum(
                v for key, v in before.items() if key.startswith(prefix))

        try:
            wait_for(lambda: delta(r.server.status().counters, "rejected.operator_hand.") >= bad_hands, timeout_s=5,
                     what="the bad hands counted")
        except AssertionError:
            pass
        c = r.server.status().counters
        m.expect(delta(c, "rejected.operator_hand.") == bad_hands,
                 f"rejected hands {delta(c, 'rejected.operator_hand.')} != {bad_hands} undecodable")
        m.expect(delta(c, "rejected.heartbeat.") == len(beats), f"rejected heartbeats {delta(c, 'rejected.heartbeat.')}"
                 f" != {len(beats)} (bad, or good ones on another client's key)")
        m.expect(delta(c, "rejected.control.") == bad_controls, f"rejected control {delta(c, 'rejected.control.')}")
        m.expect(delta(c, "rejected.record.") == bad_records, f"rejected record {delta(c, 'rejected.record.')}")
        # Valid hands at the domain's edges: from a non-holder (ignored), then from the holder itself (applied:
        # the safety filter must keep every command safe).
        for p in extreme_hands(rng, "intruder", 60, 0):
            s.put(k.operator_hand, p, congestion_control=block)
            time.sleep(0.004)
        seq0 = r.server._hand_seq["operator-1"].last_seq + forged_seq_jump
        for p in extreme_hands(rng, "operator-1", 60, seq0):
            s.put(k.operator_hand, p, congestion_control=block)
            time.sleep(0.008)
        time.sleep(0.3)
        stop.set()
        mover.join(2)
        c = r.server.status().counters
        m.expect(c.get("ignored.operator_hand_not_holder", 0) > 0, "the intruder's hands were not ignored")
        m.expect(all(v == 0 for key, v in c.items() if key.startswith("errors.")), f"errors: {c}")
        m.expect(r.server.arbiter.state[:2] == ("operator", "operator-1"), f"control: {r.server.arbiter.state}")
        m.notes = f"{bad_hands}/{len(hands)} hands, {len(beats)} heartbeats, {bad_controls}/{len(controls)} control, " \
                  f"{bad_records}/{len(records)} recorder requests rejected; 120 valid extreme hands"
        measure_window(r, m, t0, tick0)
        # Afterwards the real operator drives again (its seq restarts below the forged ones: newer t_ns).
        follow_move(r, src, m, move_s=0.6)
    return m


def test_garbage_at_the_live_server_is_rejected_counted_and_never_unsafe():
    m = run_garbage()
    assert m.passed, m


def test_a_forged_far_ahead_seq_is_handled_without_an_exception():
    from teleserver.protocol.messages import SequenceTracker

    from teleserver.protocol.messages import UINT64_MAX

    t = SequenceTracker()
    assert t.observe(5, 1)
    assert t.observe(10**12, 2)  # raises MemoryError today
    assert t.observe(10**12 + 1, 3)
    assert t.observe(2, 4)  # the real sender again (newer t_ns): a restart
    assert t.observe(2**64 - 1, 5) and t.observe(3, 6) and t.observe(2**64 - 1, 7)
    assert t.lost <= UINT64_MAX  # the status' counters are uint64: a larger one makes ServerStatus unbuildable


# ----------------------------------------------------------------------------------- a second operator
def run_second_operator(name: str = "second operator publishing (not in control)", rate_hz: float = 72.0) -> Metrics:
    """Another headset publishes hands at `rate_hz` while operator-1 holds control (it asked, was refused, and
    keeps streaming, as TeleClient does). The holder must keep driving: tracking and re-anchoring as usual."""
    m = Metrics(name, notes=f"other client at {rate_hz:.0f} Hz")
    src, other = MovableSource(), MovableSource()
    with rig(None) as r, operator(client_default(r.port), src):
        wait_for(lambda: r.server._following, timeout_s=15, what="operator-1 driving the twin")
        with operator(client_default(r.port), other, client_id="operator-2", rate_hz=rate_hz):
            wait_for(lambda: r.server.counters.get("ignored.operator_hand_not_holder") > 20, timeout_s=10,
                     what="operator-2's hands arriving")
            follow_move(r, src, m)
            c = r.server.status().counters
            m.notes += f"; {c.get('ignored.operator_hand_not_holder', 0)} of its hands ignored, " \
                       f"{c.get('hand.superseded', 0)} hands superseded in the slot"
    return m


def test_a_second_operator_streaming_does_not_disturb_the_holder():
    m = run_second_operator()
    assert m.passed, m


def run_interleaved_operator(name: str = "non-holder hand right after each holder hand") -> Metrics:
    """The worst case of a second headset streaming: each of the holder's hands is followed at once by a valid
    hand of another client (injected into the server's hand callback right after it, as a 500 Hz stream often
    lands). The holder must keep driving."""
    m = Metrics(name)
    other = OperatorHand(client_id="operator-2", operator_id="", engaged=True, frame="openxr",
                         wrist_position=[0.0, 1.1, -0.35], wrist_quaternion=[0, 0, 0, 1], flexion=np.zeros(5),
                         thumb_abduction=0.5)
    counter = iter(range(1, 10**9))

    def hook(on_hand: Any) -> Any:
        def interleaved(sample: Any) -> None:
            on_hand(sample)
            try:
                holder = OperatorHand.decode(sample.payload.to_bytes()).client_id == "operator-1"
            except ProtocolError:
                return
            if holder:
                data = OperatorHand(**{**{f: getattr(other, f) for f in ("client_id", "operator_id", "engaged",
                                                                           "frame", "wrist_position",
                                                                           "wrist_quaternion", "flexion",
                                                                           "thumb_abduction")},
                                       "seq": next(counter)}).encode()
                on_hand(ShapedSample.capture(type("S", (), {"payload": type("P", (), {
                    "to_bytes": lambda _s: data})(), "key_expr": sample.key_expr})()))
        return interleaved

    src = MovableSource()
    with rig(None, hand_hook=hook) as r, operator(client_default(r.port), src):
        wait_for(lambda: r.server.arbiter.state[1] == "operator-1", timeout_s=15, what="operator-1 engaged")
        try:
            wait_for(lambda: r.server._following, timeout_s=3, what="the holder driving the twin")
            follow_move(r, src, m)
        except AssertionError as e:  # it never drove at all
            m.expect(False, str(e))
        c = r.server.status().counters
        m.notes = f"{c.get('ignored.operator_hand_not_holder', 0)} non-holder hands ignored"
    return m


def test_a_non_holder_stream_cannot_starve_the_holder():
    m = run_interleaved_operator()
    assert m.passed, m


# ------------------------------------------------------------------------------------------------ restarts
def run_server_restart(name: str = "server restarts (same port)", down_s: float = 1.0) -> Metrics:
    """The server stops while the client runs and a new one starts on the same port `down_s` later: the
    client's Zenoh session reconnects by itself, the client sees the new server's status (no holder) and asks
    for control again, and drives the new twin (hold_delay_ms: new server up -> client driving again)."""
    m = Metrics(name)
    src = MovableSource()
    port = free_port()
    with operator(client_default(port), src):
        with rig(port=port) as r1:
            wait_for(lambda: r1.server._following, timeout_s=20, what="the operator driving the first server")
            _move_for(src, 0.4)
        time.sleep(down_s)
        with rig(port=port) as r2:
            t_up = time.monotonic()
            try:
                wait_for(lambda: r2.server._following, timeout_s=20, what="the client driving the new server")
            except AssertionError:
                m.expect(False, f"the client did not get control of the new server in 20 s ({r2.server.arbiter.state})")
                return m
            m.hold_delay_ms = (time.monotonic() - t_up) * 1e3
            m.notes = f"client driving again {m.hold_delay_ms / 1e3:.1f} s after the new server came up"
            follow_move(r2, src, m, move_s=0.6)
    return m


def test_server_restart_the_client_reconnects_and_engages_again():
    m = run_server_restart()
    assert m.passed, m


def run_client_restart(name: str = "client restarts (same id)") -> Metrics:
    """The client stops (disengaging) and a new process-like client with the same id starts over at seq 0: the
    server detects the sender restart (newer t_ns, lower seq), accepts its hands, and it drives again."""
    m = Metrics(name)
    with rig(None) as r:
        src = MovableSource()
        with operator(client_default(r.port), src):
            wait_for(lambda: r.server._following, timeout_s=15, what="the first client driving")
            _move_for(src, 0.6)
        wait_for(lambda: r.server.arbiter.state[1] is None and not r.server._following, timeout_s=5,
                 what="the first client's disengage")
        first_last_seq = r.server._hand_seq["operator-1"].last_seq
        applied: list[int] = []
        r.server.hand_slots["operator-1"] = _SpySlot(applied)
        src2 = MovableSource()
        src2.position = src.position.copy()
        with operator(client_default(r.port), src2):
            wait_for(lambda: r.server._following, timeout_s=15, what="the restarted client driving")
            follow_move(r, src2, m, move_s=0.6)
        tr = r.server._hand_seq["operator-1"]
        m.expect(tr.restarts >= 1, f"no sender restart detected (restarts={tr.restarts})")
        # Its very first hands are used, although their seqs are below the first client's last one.
        m.expect(bool(applied) and applied[0] < 5 < first_last_seq,
                 f"first hand applied after the restart had seq {applied[:1]} (first client ended at {first_last_seq})")
        m.notes = f"first client ended at seq {first_last_seq}; the new one's seq {applied[:1]} applied at once"
    return m


def test_client_restart_is_accepted_by_sequence_restart_detection():
    m = run_client_restart()
    assert m.passed, m


# -------------------------------------------------------------------------- recorder failure + viewer churn
CHURN_SCRIPT = textwrap.dedent(r"""
    import json, random, sys, time, zenoh
    port, n, seed = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    rng = random.Random(seed)
    got = 0
    for i in range(n):
        c = zenoh.Config()
        c.insert_json5("mode", '"peer"')
        c.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
        c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        c.insert_json5("scouting/multicast/enabled", "false")
        s = zenoh.open(c)
        def count(_):
            global got
            got += 1
        subs = [s.declare_subscriber("tele/xarm7/twin/setpoint", count),
                s.declare_subscriber("tele/xarm7/camera/*", count),
                s.declare_subscriber("tele/xarm7/robot/state", count)]
        time.sleep(rng.uniform(0.05, 0.3))
        if rng.random() < 0.5:
            for sub in subs:
                sub.undeclare()
        s.close()  # half of them leave without undeclaring
    print(json.dumps({"sessions": n, "samples": got}), flush=True)
""")


def run_recorder_failure_and_churn(name: str = "recorder ENOSPC + 10 viewer sessions churning",
                                   sessions: int = 10, tmp: Path | None = None) -> Metrics:
    """A recording that fails on a full disk (/dev/full) and viewers that come and go (short-lived Zenoh
    sessions in another process subscribing to set-points, cameras and states): the control loop keeps its
    rate and its tick lateness stays within the baseline's bounds; the operator drives throughout."""
    from teleserver.recording.client import request_record

    m = Metrics(name)
    src = MovableSource()
    rec_cfg = RecorderConfig(directory=tmp or Path("/tmp"), opener=lambda p: open("/dev/full", "wb"), chunk_size=4096)
    with rig(None, cameras=("front",), recorder=rec_cfg) as r, operator(client_default(r.port), src):
        wait_for(lambda: r.server._following, timeout_s=15, what="the operator driving the twin")
        t_base, tick_base = time.monotonic(), r.server.tick
        _move_for(src, 1.5)
        base_rate = (r.server.tick - tick_base) / (time.monotonic() - t_base)
        base_late = np.percentile(r.server.tick_lateness_ms.values()[-(r.server.tick - tick_base):], 99)
        reply = request_record(r.session, r.server.keys, "viewer", "start")
        m.expect(reply is not None, "no reply to record start")
        proc = subprocess.Popen([sys.executable, "-c", CHURN_SCRIPT, str(r.port), str(sessions), "3"],
                                stdout=subprocess.PIPE, text=True)
        t0, tick0 = time.monotonic(), r.server.tick
        try:
            while proc.poll() is None and time.monotonic() - t0 < 60:
                _move_for(src, 0.5)
            out = proc.communicate(timeout=30)[0]
        finally:
            if proc.poll() is None:
                proc.kill()
        churn = (r.server.tick - tick0)
        late = r.server.tick_lateness_ms.values()[-churn:]
        p99, worst = float(np.percentile(late, 99)), float(late.max())
        m.expect(not r.server.recorder.recording and r.server.recorder.errors >= 1, "the recording did not fail")
        m.expect("No space left" in (r.server.recorder.last_error or ""), f"recorder: {r.server.recorder.last_error}")
        # A gross bound only: this VM stalls whole processes for 100-300 ms at times, so a p99 over a few seconds can
        # hold one stall; benchmarks/faults.py reports the before / under-churn lateness (pass there: equal).
        m.expect(p99 <= max(3 * base_late, base_late + 250.0),
                 f"tick lateness p99 {p99:.1f} ms under churn vs {base_late:.1f} ms before")
        stats = __import__("json").loads(out.strip().splitlines()[-1]) if out.strip() else {}
        m.expect(stats.get("sessions") == sessions and stats.get("samples", 0) > 0, f"viewers: {stats}")
        m.notes = (f"tick {base_rate:.0f} Hz / lateness p99 {base_late:.1f} ms before; under churn p99 {p99:.1f} ms, "
                   f"max {worst:.1f} ms; viewers got {stats.get('samples', 0)} samples")
        measure_window(r, m, t0, tick0)
        follow_move(r, src, m, move_s=0.6)
    return m


def test_recorder_failure_and_viewer_churn_leave_the_control_loop_alone(tmp_path):
    m = run_recorder_failure_and_churn(tmp=tmp_path)
    assert m.passed, m


# ---------------------------------------------------------------------------------- client-side --inject
def test_client_side_inject_shapes_what_the_teleclient_sends():
    """`teleclient --inject` wiring: a TeleClient on a ShapedSession. Its hands reach the server 100 ms late
    (the server's own one-way measurement), its control requests are delayed, and it still engages and drives."""
    from teleserver.faults.spec import parse_inject

    src = MovableSource()
    m = Metrics("client-side inject")
    with rig(None) as r:
        shaped = ShapedSession(open_session(client_default(r.port)),
                               parse_inject("operator=100ms+-10ms,loss=5%; control=200ms; heartbeat=100ms"))
        try:
            c = TeleClient(ClientConfig(print_hz=0), src, session=shaped)
            stop = threading.Event()
            t = threading.Thread(target=c.run, args=(stop,), daemon=True)
            t.start()
            try:
                follow_move(r, src, m, move_s=0.6)
                t0 = time.monotonic()
                assert c.request("hold") is not None and time.monotonic() - t0 >= 0.19
                one_way = r.server.status().latencies_ms["operator_one_way_p50"]
            finally:
                stop.set()
                t.join(5)
        finally:
            counters = shaped.counters()
            shaped.close()
    assert m.passed, m
    assert 90 <= one_way <= 150, one_way
    assert counters["faults.operator.dropped"] > 0 and counters["faults.control.passed"] >= 2, counters
