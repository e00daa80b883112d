"""A lockstep rig for the control core: simulated operators with clocks of their own, a link with delays, and the
server's clock, all driven by the test (no thread, no sleep, no wall clock)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from teleserver.control.core import ControlCore, CoreConfig, TickOutput
from teleproto.keys import Keys
from teleproto.messages import ControlRequest, Heartbeat, OperatorHand, PolicyAction
from teleserver.robot.kinematics import xarm7_dh_flange
from teleserver.robot.robot import HOME

MS = 1_000_000
KEYS = Keys("xarm7")
T0_NS = 1_800_000_000 * 10**9  # the server's clock at the start (time.time_ns() domain)


@dataclass
class Operator:
    """A headset shim: its own clock (server clock + clock_offset_ns), its own seq counters, a hand pose in the
    robot frame (metres)."""

    client_id: str
    clock_offset_ns: int = 0
    position: np.ndarray = field(default_factory=lambda: np.array([0.3, 0.0, 1.1]))
    engaged: bool = True
    seq: int = 0
    hb_seq: int = 0

    def hand(self, server_now_ns: int, seq: int | None = None) -> bytes:
        if seq is None:
            seq, self.seq = self.seq, (self.seq + 1) % 2**64
        return OperatorHand(client_id=self.client_id, operator_id="op", engaged=self.engaged, frame="robot",
                            wrist_position=self.position.copy(), wrist_quaternion=np.array([0.0, 0.0, 0.0, 1.0]),
                            flexion=np.zeros(5), thumb_abduction=0.0, seq=seq,
                            t_ns=server_now_ns + self.clock_offset_ns).encode()

    def heartbeat(self, server_now_ns: int) -> bytes:
        self.hb_seq += 1
        return Heartbeat(client_id=self.client_id, role="operator", seq=self.hb_seq,
                         t_ns=server_now_ns + self.clock_offset_ns).encode()


def control(client_id: str, action: str, source: str | None = None) -> bytes:
    return ControlRequest(client_id=client_id, operator_id="op", action=action, source=source).encode()


def chunk(client_id: str, q: np.ndarray, obs_t_ns: int, seq: int, n: int = 50, dt_s: float = 0.02) -> bytes:
    return PolicyAction(actions=np.tile(np.asarray(q, dtype=float), (n, 1)), dt_s=dt_s, obs_t_ns=obs_t_ns,
                        client_id=client_id, seq=seq, t_ns=obs_t_ns).encode()


def flange(q: np.ndarray) -> np.ndarray:
    """Flange position (3,) [m] of a 13-joint command (vendor DH)."""
    return xarm7_dh_flange(np.asarray(q)[:7])[:3, 3]


class Rig:
    """The core at 120 Hz with a server clock the test advances."""

    def __init__(self, config: CoreConfig | None = None, q0: np.ndarray = HOME) -> None:
        self.config = config or CoreConfig()
        self.core = ControlCore(self.config, q0)
        self.now_ns = T0_NS
        self.period_ns = round(1e9 / self.config.rate_hz)
        self.outputs: list[TickOutput] = []

    def hand(self, op: Operator, delay_ns: int = 1 * MS, sent_ns: int | None = None, seq: int | None = None) -> None:
        """op's hand, sent at server time sent_ns (default now - delay), arriving now."""
        sent = self.now_ns - delay_ns if sent_ns is None else sent_ns
        self.core.receive("operator_hand", KEYS.operator_hand(op.client_id), op.hand(sent, seq), self.now_ns)

    def heartbeat(self, op: Operator, delay_ns: int = 1 * MS) -> None:
        self.core.receive("heartbeat", KEYS.heartbeat(op.client_id), op.heartbeat(self.now_ns - delay_ns), self.now_ns)

    def request(self, client_id: str, action: str, source: str | None = None):
        return self.core.control_request(KEYS.control(client_id), control(client_id, action, source), self.now_ns)

    def tick(self, n: int = 1) -> TickOutput:
        out = None
        for _ in range(n):
            self.now_ns += self.period_ns
            out = self.core.step(self.now_ns)
            self.outputs.append(out)
        assert out is not None
        return out

    def drive(self, op: Operator, seconds: float, velocity: np.ndarray | None = None, hand_hz: float = 90.0,
              delay_ns: int = 1 * MS, lose: set[int] | None = None, heartbeats: bool = True) -> None:
        """Tick for `seconds` while op streams hands at hand_hz (moving at `velocity` m/s); the hands numbered in
        `lose` (0-based within this call) are lost; a heartbeat every 100 ms."""
        v = np.zeros(3) if velocity is None else np.asarray(velocity, dtype=float)
        hand_period = round(1e9 / hand_hz)
        t_end = self.now_ns + int(seconds * 1e9)
        next_hand = next_hb = self.now_ns
        i = 0
        while self.now_ns < t_end:
            self.tick()
            while next_hand <= self.now_ns:
                op.position = op.position + v * hand_period / 1e9
                if lose is None or i not in lose:
                    self.hand(op, delay_ns)
                else:
                    op.seq += 1  # sent, lost on the way
                i += 1
                next_hand += hand_period
            while heartbeats and next_hb <= self.now_ns:
                self.heartbeat(op, delay_ns)
                next_hb += 100 * MS

    @property
    def q(self) -> np.ndarray:
        return self.core.command
