"""Bad input for the live server and the decoders: one valid message of every type (`VALID`), nasty values, and
deterministic garbage generators (random bytes, wrong types, NaN / inf, huge arrays, wrong versions, truncations,
deep nesting, oversize), plus valid hands at the edges of the protocol's domain. Used by the "garbage at the live
server" scenario and by the decoder fuzz tests (tests/test_faults_scenarios.py builds its hypothesis strategies
on these values)."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

from teleproto.messages import (
    MESSAGE_TYPES,
    CameraFrameMsg,
    ControlReply,
    ControlRequest,
    HapticCommand,
    Heartbeat,
    Message,
    OperatorHand,
    PolicyAction,
    ProtocolError,
    RecordReply,
    RecordRequest,
    RobotStateMsg,
    SceneReply,
    SceneRequest,
    ServerStatus,
    TwinSetpoint,
)
from teleserver.robot.robot import HOME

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


def pack(m: Any) -> bytes:
    return msgpack.packb(m, use_bin_type=True)


def garbage(rng: np.random.Generator, cls: type[Message], n: int) -> list[bytes]:
    """`n` deterministic bad (and a few odd-but-valid) payloads for `cls`, like the fuzzer's."""
    good = VALID[cls].to_wire()
    out: list[bytes] = []
    pick = lambda seq: seq[int(rng.integers(len(seq)))]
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


def claimed_id(cls: type[Message], payload: bytes, fallback: str = "fuzz-1") -> str:
    """The client id a payload claims when it decodes as `cls` (so that it goes out on the key naming that id, as
    its sender would send it), else `fallback`."""
    try:
        return cls.decode(payload).client_id  # type: ignore[attr-defined]
    except ProtocolError:
        return fallback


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
