"""The operator-side shim (the `teleclient` command is clients/teleclient.py). Publishes the operator's hand (from a source) to the server over Zenoh,
with a heartbeat and a liveliness token, asks for control, and shows the haptic duty cycles it receives (the
glove sink's role).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import zenoh

from clients.sources import HandSample, HandSource
from teleserver.haptics.glove_profiles import NOVA, GloveProfile, glove_duty
from teleproto.keys import Keys, validate_name
from teleserver.control.client import request_control
from teleproto.messages import (ControlReply, HapticCommand, Heartbeat, OperatorHand, ProtocolError,
                                          Sequencer, ServerStatus)
from teleserver.robot.robot import FINGERS
from teleserver.timing import SYSTEM_CLOCK, Clock, Pacer
from teleproto.session import (TransportConfig, client_default, open_session)

log = logging.getLogger(__name__)

# The server counts as silent after this many status periods without a ServerStatus: its control state is then
# shown as unknown (it may have held, another client may have taken over, it may be gone).
SILENT_PERIODS = 3


def describe_control(status: ServerStatus | None, received_at: float, now: float, period_s: float = 1.0) -> str:
    """The control part of a status line, from the last ServerStatus, its arrival time and now (seconds, one
    monotonic clock): the control state with the status's age while the server is heard; once no status came for
    more than SILENT_PERIODS periods of `period_s`, that the server is silent, the last known state only as such."""
    if status is None:
        return "control=? (no status from the server yet)"
    age = max(0.0, now - received_at)
    known = f"{status.source}/{status.holder or 'nobody'}"
    if age <= SILENT_PERIODS * period_s:
        return f"control={known} (status {age:.1f} s old)"
    return (f"control=? (last known {known}) server silent for {age:.1f} s: no status in over {SILENT_PERIODS} "
            f"status periods ({SILENT_PERIODS * period_s:g} s); a server that is down commands nothing, one that no "
            f"longer hears this client holds the robot (silence timeout)")


@dataclass(frozen=True)
class ClientConfig:
    robot: str = "xarm7"
    client_id: str = "operator-1"
    operator_id: str = ""
    rate_hz: float = 72.0  # Quest 3 display default
    heartbeat_hz: float = 10.0
    engage: bool = True  # ask for control once the source gives a hand (and again every retry_s while refused)
    retry_s: float = 1.0
    # Give control back after the source has given no hand for this long (a headset page closed, a replay ended),
    # so that another operator or the policy can take over; asked for again with the next hand. 0: never.
    idle_release_s: float = 5.0
    print_hz: float = 1.0  # 0: quiet
    # The server's status period (ServerConfig.status_rate_hz, 1 Hz by default): silent after SILENT_PERIODS of them.
    status_period_s: float = 1.0
    # Applied here, on the operator's side: brakes, gain, dead-band (a file names a profile: TeleclientConfig.glove).
    glove: GloveProfile = field(default=NOVA, metadata={"config": False})
    transport: TransportConfig = field(default_factory=client_default)

    def __post_init__(self) -> None:
        validate_name(self.client_id, "client_id")
        if not 1 <= self.rate_hz <= 500:
            raise ValueError(f"rate_hz must be in [1, 500], got {self.rate_hz}")
        if not (math.isfinite(self.idle_release_s) and self.idle_release_s >= 0):
            raise ValueError(f"idle_release_s must be >= 0 s, got {self.idle_release_s}")
        if not (math.isfinite(self.status_period_s) and 0.1 <= self.status_period_s <= 10):
            raise ValueError(f"status_period_s must be in [0.1, 10] s, got {self.status_period_s}")


@dataclass
class ClientStats:
    sent: int = 0
    haptics: int = 0
    rejected: int = 0
    last_duty: np.ndarray = field(default_factory=lambda: np.zeros(5))  # the server's duty law
    last_brake: np.ndarray = field(default_factory=lambda: np.zeros(5))  # what this glove's brakes get
    last_reply: ControlReply | None = None
    # (the client's clock at arrival, that status): one tuple, so the loop never pairs a status with another's time
    status_rx: tuple[float, ServerStatus | None] = (0.0, None)
    haptic_latency_ms: float = float("nan")  # robot state sample -> duty received here

    @property
    def last_status(self) -> ServerStatus | None:
        return self.status_rx[1]


def hand_message(sample: HandSample, client_id: str, operator_id: str, seq: int) -> OperatorHand:
    """The OperatorHand a client sends for one source sample, stamped with the sample's t_ns (None: now)."""
    return OperatorHand(client_id=client_id, operator_id=operator_id, engaged=sample.engaged, frame=sample.frame,
                        wrist_position=sample.wrist_position, wrist_quaternion=sample.wrist_quaternion,
                        flexion=sample.flexion, thumb_abduction=sample.thumb_abduction, seq=seq,
                        **({"t_ns": sample.t_ns} if sample.t_ns is not None else {}))


class TeleClient:
    def __init__(self, config: ClientConfig, source: HandSource, session: zenoh.Session | None = None,
                 clock: Clock = SYSTEM_CLOCK) -> None:
        self.config = config
        self._clock = clock  # the loop's pacing and the status's arrival (tests pass a teleserver.timing.FakeClock)
        self.source = source
        self.keys = Keys(config.robot)
        self._session = session
        self._owns_session = session is None
        self.stats = ClientStats()
        self.engaged_control = False

    def clock(self) -> float:
        """Monotonic seconds on the client's clock."""
        return self._clock.monotonic_ns() / 1e9

    def _on_haptics(self, sample: zenoh.Sample) -> None:
        try:
            h = HapticCommand.decode(sample.payload.to_bytes())
        except ProtocolError:
            self.stats.rejected += 1
            return
        self.stats.haptics += 1
        self.stats.last_duty = h.duty
        self.stats.last_brake = glove_duty(h.forces, self.config.glove)
        self.stats.haptic_latency_ms = (time.time_ns() - h.state_t_ns) / 1e6

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            self.stats.status_rx = (self.clock(), ServerStatus.decode(sample.payload.to_bytes()))
        except ProtocolError:
            self.stats.rejected += 1

    def request(self, action: str, source: str | None = None, timeout_s: float = 2.0) -> ControlReply | None:
        """Send a control request; the server's reply (None if no server answered in time)."""
        assert self._session is not None
        r = request_control(self._session, self.keys, self.config.client_id, action, source,
                            operator_id=self.config.operator_id, timeout_s=timeout_s)
        if r is not None:
            self.stats.last_reply = r
        return r

    def run(self, stop: threading.Event, duration_s: float | None = None) -> ClientStats:
        """Stream until `stop` is set (or for duration_s). Paced by a Pacer at rate_hz; control requests go out on
        a worker thread, so a lost query or reply (a lossy link) never stalls the hands and heartbeats."""
        cfg, k, clock = self.config, self.keys, self.clock
        if self._session is None:
            self._session = open_session(cfg.transport)
        s = self._session
        token = s.liveliness().declare_token(k.liveliness("operator", cfg.client_id))
        hand_pub = s.declare_publisher(k.operator_hand(cfg.client_id),
                                       congestion_control=zenoh.CongestionControl.DROP,
                                       priority=zenoh.Priority.REAL_TIME, express=True)
        hb_pub = s.declare_publisher(k.heartbeat(cfg.client_id))
        subs = [s.declare_subscriber(k.haptics, self._on_haptics), s.declare_subscriber(k.status, self._on_status)]
        attach = getattr(self.source, "attach", None)  # a source that shows feedback (WebXR: camera, haptics)
        if callable(attach):
            attach(s, k)
        hand_seq, hb_seq = Sequencer(), Sequencer()
        hb_period = 1.0 / cfg.heartbeat_hz
        pacer = Pacer(cfg.rate_hz, self._clock)
        t0 = clock()
        next_hb = next_print = next_engage = t0
        last_hand: float | None = None  # clock() at the source's last hand
        engaged_at = 0.0  # clock() at the last engage reply (a status that arrived before it is out of date)
        requests = ThreadPoolExecutor(max_workers=1, thread_name_prefix="teleclient-control")
        inflight: tuple[str, Future] | None = None  # one control request at a time
        try:
            while not stop.is_set():
                now = clock()
                t = now - t0
                if duration_s is not None and t >= duration_s:
                    break
                sample = self.source.sample(t)
                if sample is not None:
                    last_hand = now
                # Control only while somebody drives: not before the first hand (a WebXR page not connected yet),
                # and given back after idle_release_s without one.
                idle = last_hand is None or (cfg.idle_release_s > 0 and now - last_hand > cfg.idle_release_s)
                if inflight is not None and inflight[1].done():
                    action, r = inflight[0], inflight[1].result()
                    inflight = None
                    if action == "engage":
                        self.engaged_control = bool(r and r.ok)
                        engaged_at = clock()
                        print(f"teleclient: engage -> {'ok' if self.engaged_control else 'refused'}: "
                              f"{r.reason if r else 'no server answered'}", flush=True)
                    elif r is not None:  # disengage; no answer: still the holder, ask again next time round
                        self.engaged_control = False
                        print(f"teleclient: no hand for {cfg.idle_release_s:g} s: disengage -> "
                              f"{'ok' if r.ok else r.reason}", flush=True)
                if (cfg.engage and not idle and not self.engaged_control and now >= next_engage
                        and inflight is None):
                    inflight = ("engage", requests.submit(self.request, "engage"))
                    next_engage = now + cfg.retry_s
                status_rx, status = self.stats.status_rx
                if (self.engaged_control and status is not None and status_rx > engaged_at
                        and status.holder != cfg.client_id):
                    self.engaged_control = False  # lost control (taken over, a vanished hold): ask again
                # Not while the policy drives for this operator: putting the headset down must not stop it (and if
                # this status is out of date, the server keeps a driving policy on a disengage anyway).
                if (self.engaged_control and idle and (status is None or status.source != "policy")
                        and inflight is None):
                    inflight = ("disengage", requests.submit(self.request, "disengage", None, 0.5))
                if now >= next_hb:
                    hb_pub.put(Heartbeat(client_id=cfg.client_id, role="operator", seq=hb_seq.next()).encode())
                    next_hb += hb_period
                if sample is not None:
                    hand_pub.put(hand_message(sample, cfg.client_id, cfg.operator_id, hand_seq.next()).encode())
                    self.stats.sent += 1
                if cfg.print_hz > 0 and now >= next_print:
                    self._print(t, now)
                    next_print += 1.0 / cfg.print_hz
                pacer.wait(stop)
        finally:
            requests.shutdown(wait=True)  # an engage still in flight ends first: its answer decides below
            if inflight is not None and inflight[0] == "engage" and inflight[1].done():
                r = inflight[1].result()
                self.engaged_control = self.engaged_control or bool(r and r.ok)
            try:
                if self.engaged_control:
                    self.request("disengage", timeout_s=0.5)
            finally:
                for sub in subs:
                    sub.undeclare()
                detach = getattr(self.source, "detach", None)
                if callable(detach):
                    detach()
                hand_pub.undeclare()
                hb_pub.undeclare()
                token.undeclare()
                if self._owns_session:
                    s.close()
                self.source.close()
        return self.stats

    def _print(self, t: float, now: float) -> None:
        st = self.stats
        brakes = self.config.glove.fingers_with_brakes
        bars = " ".join(f"{f[:2]}:{('#' * int(round(d * 10))) if b else '(none)':<10}"
                        for f, d, b in zip(FINGERS, st.last_brake, brakes))
        received_at, status = st.status_rx
        control = describe_control(status, received_at, now, self.config.status_period_s)
        print(f"t={t:6.1f}s sent={st.sent} {control} {self.config.glove.name} brakes {bars} "
              "haptic_latency=" + ("-" if st.haptic_latency_ms != st.haptic_latency_ms
                                   else f"{st.haptic_latency_ms:.1f}ms"),
              flush=True)
