"""The wire protocol: round trips, every error class from concrete bad payloads, keys, sequencing, a fuzz loop."""

from __future__ import annotations

import math
import re
import threading
import warnings
from pathlib import Path

import msgpack
import numpy as np
import pytest

from teleproto import (
    CAMERA_MAX_BYTES,
    MAX_BYTES,
    MESSAGE_TYPES,
    RecordReply,
    RecordRequest,
    SceneReply,
    SceneRequest,
    SCHEMA_VERSION,
    CameraFrameMsg,
    ControlReply,
    ControlRequest,
    HapticCommand,
    Heartbeat,
    KeyInfo,
    Keys,
    MalformedMessage,
    Message,
    NonFiniteValue,
    OperatorHand,
    OutOfRange,
    OversizedMessage,
    PolicyAction,
    ProtocolError,
    RobotStateMsg,
    SequenceTracker,
    Sequencer,
    ServerStatus,
    TwinSetpoint,
    VersionMismatch,
    WrongType,
    decode_any,
    message_class,
    parse_key,
    peek_version,
    sender,
    peek_type,
)
from teleserver.robot.robot import HOME, N_JOINTS

JPEG = b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4 + b"\xff\xd9"  # SOI ... EOI: enough for the protocol's check


def samples() -> list[Message]:
    """One valid message of every type (fixed seq / t_ns so payloads are reproducible)."""
    env = {"seq": 7, "t_ns": 1_700_000_000_123_456_789}
    q = HOME + 0.01
    return [
        OperatorHand(client_id="quest-1", operator_id="alice", engaged=True, frame="openxr",
                     wrist_position=[0.1, 1.2, -0.3], wrist_quaternion=[0.0, 0.0, 0.0, 1.0],
                     flexion=[0.0, 0.25, 0.5, 0.75, 1.0], thumb_abduction=0.5, **env),
        Heartbeat(client_id="quest-1", role="operator", **env),
        TwinSetpoint(q=q, source="operator", tick=12345, flange_position=[0.4, 0.0, 0.4],
                     flange_quaternion=[0.0, 1.0, 0.0, 0.0], **env),
        RobotStateMsg(q=q, dq=np.linspace(-1, 1, N_JOINTS), motor_values=[0, 10, 200, 300, 400, 500],
                      fingertip_forces=[0.0, 0.5, 1.0, 1.5, 2.0], state_t_ns=1_700_000_000_000_000_000,
                      contact_forces=[0.1, 0.2, 0.3, 0.4, 0.5], **env),
        RobotStateMsg(q=q, dq=np.zeros(N_JOINTS), motor_values=np.zeros(6), fingertip_forces=np.zeros(5),
                      state_t_ns=5, **env),
        HapticCommand(forces=[0.0, 1.0, 2.0, 0.5, 0.0], duty=[0.0, 0.6, 0.9, 0.4, 0.0], state_t_ns=99, **env),
        CameraFrameMsg(camera="front", width=640, height=480, jpeg=JPEG, capture_t_ns=123, **env),
        PolicyAction(actions=np.tile(q, (50, 1)), dt_s=1 / 15, obs_t_ns=1_700_000_000_000_000_000,
                     client_id="act-policy", **env),
        ControlRequest(client_id="quest-1", operator_id="alice", action="engage", **env),
        ControlRequest(client_id="act-policy", operator_id="", action="set_source", source="policy", **env),
        ControlReply(ok=True, action="engage", source="operator", holder="quest-1", reason="engaged", **env),
        ControlReply(ok=False, action="hold", source="policy", holder=None, reason="not the holder", **env),
        ServerStatus(source="operator", holder="quest-1", rates_hz={"ik": 120.0, "operator_hand": 71.9},
                     latencies_ms={"hand_to_setpoint": 3.2, "clock_skewed": -0.4},
                     counters={"dropped": 3, "lost": 0}, message="ok", **env),
        RecordRequest(client_id="viewer-1", action="stop", label="success", operator_id="alice", notes="clean", **env),
        RecordRequest(client_id="viewer-1", action="start", **env),
        RecordReply(ok=True, action="start", recording=True, episode_id="ep-0001", path="/data/ep.mcap",
                    counters={"written": 12, "dropped": 0}, reason="recording", **env),
        RecordReply(ok=False, action="stop", recording=False, episode_id=None, path="", counters={},
                    reason="not recording", **env),
        SceneRequest(client_id="operator-1", action="reset", seed=1000, **env),
        SceneRequest(client_id="operator-1", action="status", **env),
        SceneReply(ok=True, action="status", reason="episode in progress", seed=1000, episode=3,
                   block=np.array([0.45, -0.05, 0.3, 0.02]), elapsed_s=4.5, success=False,
                   result="the block was never lifted", events={"grasp": 120}, **env),
    ]


SAMPLES = samples()
IDS = [f"{m.TYPE}-{i}" for i, m in enumerate(SAMPLES)]
HAND = SAMPLES[0]


def wire(msg: Message, **changes: object) -> bytes:
    """msg's map with entries replaced (a value of ... deletes the entry), packed without any validation."""
    m = msg.to_wire()
    for k, v in changes.items():
        if v is ...:
            m.pop(k)
        else:
            m[k] = v
    return msgpack.packb(m, use_bin_type=True)


# ------------------------------------------------------------------------------------------------ round trips
@pytest.mark.parametrize("msg", SAMPLES, ids=IDS)
def test_round_trip(msg: Message) -> None:
    payload = msg.encode()
    out = type(msg).decode(payload)
    assert out == msg and out is not msg
    assert decode_any(msg.TYPE, payload) == msg
    assert decode_any(None, memoryview(payload)) == msg
    assert type(msg).decode(bytearray(payload)) == msg
    assert peek_type(payload) == msg.TYPE
    assert len(payload) <= msg.MAX_BYTES
    for name, value in vars(out).items():
        if isinstance(value, np.ndarray):
            assert value.dtype == np.float64 and not value.flags.writeable, name


def test_envelope_and_wire_form() -> None:
    m = msgpack.unpackb(HAND.encode())
    assert list(m)[:4] == ["v", "type", "seq", "t_ns"]
    assert m["v"] == SCHEMA_VERSION == 2 and m["type"] == "operator_hand" and m["seq"] == 7
    assert m["wrist_position"] == [0.1, 1.2, -0.3]  # arrays are msgpack arrays of floats, not raw bytes
    cam = msgpack.unpackb(SAMPLES[6].encode())
    assert isinstance(cam["jpeg"], bytes)  # bin
    assert set(MESSAGE_TYPES) == {m.TYPE for m in SAMPLES}


def test_defaults_and_normalization() -> None:
    hb = Heartbeat(client_id="viewer", role="viewer")
    assert hb.seq == 0 and abs(hb.t_ns - __import__("time").time_ns()) < 10**10
    h = OperatorHand(client_id="c", operator_id="o", engaged=False, frame="robot", wrist_position=np.zeros(3),
                     wrist_quaternion=[0, 0, 0, 1.5], flexion=np.zeros(5, dtype=np.float32), thumb_abduction=1)
    assert np.allclose(h.wrist_quaternion, [0, 0, 0, 1]) and h.thumb_abduction == 1.0
    assert OperatorHand.decode(h.encode()) == h  # normalized once, then reproduced bit for bit
    with pytest.raises(ValueError):
        h.flexion[0] = 1.0  # arrays are read-only, like the dataclass


def test_ints_accepted_for_floats_on_the_wire() -> None:
    """Other encoders (JS, C#) may send 1 for 1.0 or float32: accepted."""
    payload = wire(HAND, wrist_position=[0, 1, 0], thumb_abduction=1)
    assert OperatorHand.decode(payload).wrist_position.tolist() == [0.0, 1.0, 0.0]
    f32 = msgpack.packb({**HAND.to_wire(), "thumb_abduction": 0.5}, use_single_float=True)
    assert OperatorHand.decode(f32).thumb_abduction == 0.5


def test_extra_fields_ignored_and_optional_fields_may_be_absent() -> None:
    assert OperatorHand.decode(wire(HAND, future_field={"x": [1, 2]}, another=b"\x00")) == HAND
    state = SAMPLES[4]
    assert state.contact_forces is None
    assert RobotStateMsg.decode(wire(state, contact_forces=...)) == state
    assert ControlRequest.decode(wire(SAMPLES[8], source=...)) == SAMPLES[8]


# ----------------------------------------------------------------------------------------------------- errors
BAD_PAYLOADS = {
    "empty": (b"", MalformedMessage),
    "truncated": (HAND.encode()[:-5], MalformedMessage),
    "garbage": (bytes.fromhex("c1c1c1c1deadbeef"), MalformedMessage),
    "json": (b'{"v": 1, "type": "operator_hand"}', MalformedMessage),
    "list": (msgpack.packb(list(HAND.to_wire().values())), MalformedMessage),
    "trailing bytes": (HAND.encode() + b"\x00", MalformedMessage),
    "int map key": (msgpack.packb({1: 2}), MalformedMessage),
    "bad utf-8": (b"\x81\xa1v\xa2\xff\xfe", MalformedMessage),
    "timestamp ext": (msgpack.packb({"v": msgpack.Timestamp(1, 0)}), MalformedMessage),
    "empty ext": (b"\x81\xa1v\xd4\x05\x00", MalformedMessage),
    "deep nesting": (b"\x91" * 5000, MalformedMessage),
    "missing field": (wire(HAND, flexion=...), MalformedMessage),
    "missing v": (wire(HAND, v=...), MalformedMessage),
    "string v": (wire(HAND, v="1"), MalformedMessage),
    "bool v": (wire(HAND, v=True), MalformedMessage),
    "wrong version": (wire(HAND, v=3), VersionMismatch),
    "version 1": (wire(HAND, v=1), VersionMismatch),
    "wrong type tag": (wire(HAND, type="heartbeat"), WrongType),
    "missing type": (wire(HAND, type=...), MalformedMessage),
    "negative seq": (wire(HAND, seq=-1), OutOfRange),
    "bool seq": (wire(HAND, seq=True), MalformedMessage),
    "float t_ns": (wire(HAND, t_ns=1.5), MalformedMessage),
    "flexion 1.5": (wire(HAND, flexion=[0, 0, 1.5, 0, 0]), OutOfRange),
    "negative abduction": (wire(HAND, thumb_abduction=-0.1), OutOfRange),
    "position 11 m": (wire(HAND, wrist_position=[0, 11.0, 0]), OutOfRange),
    "quaternion norm 3": (wire(HAND, wrist_quaternion=[0, 0, 0, 3.0]), OutOfRange),
    "zero quaternion": (wire(HAND, wrist_quaternion=[0, 0, 0, 0]), OutOfRange),
    "huge quaternion": (wire(HAND, wrist_quaternion=[1e308, 1e308, 0, 0]), OutOfRange),
    "bool for float": (wire(HAND, thumb_abduction=True), MalformedMessage),
    "bool in array": (wire(HAND, flexion=[0.0, True, 0.0, 0.0, 0.0]), MalformedMessage),
    "int for bool": (wire(HAND, engaged=1), MalformedMessage),
    "string in array": (wire(HAND, flexion=[0.0, "0", 0.0, 0.0, 0.0]), MalformedMessage),
    "nested array": (wire(HAND, flexion=[[0.0]] * 5), MalformedMessage),
    "scalar for array": (wire(HAND, flexion=0.5), MalformedMessage),
    "4 flexions": (wire(HAND, flexion=[0.0] * 4), MalformedMessage),
    "bytes for array": (wire(HAND, flexion=np.zeros(5).tobytes()), MalformedMessage),
    "unknown frame": (wire(HAND, frame="unity"), OutOfRange),
    "client id with slash": (wire(HAND, client_id="a/b"), OutOfRange),
    "client id bytes": (wire(HAND, client_id=b"quest"), MalformedMessage),
    "oversized": (wire(HAND, padding="x" * MAX_BYTES), OversizedMessage),
}


@pytest.mark.parametrize("payload, error", BAD_PAYLOADS.values(), ids=BAD_PAYLOADS.keys())
def test_bad_payloads(payload: bytes, error: type[ProtocolError]) -> None:
    with pytest.raises(error) as info:
        OperatorHand.decode(payload)
    assert info.value.msg_type == "operator_hand" and str(info.value).startswith("operator_hand")
    assert isinstance(info.value, ValueError) and type(info.value) is error  # exact class, not just a parent


@pytest.mark.parametrize("name", ["wrist_position", "wrist_quaternion", "flexion"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_in_every_operator_hand_array(name: str, bad: float) -> None:
    values = HAND.to_wire()[name]
    values[1] = bad
    with pytest.raises(NonFiniteValue, match=f"operator_hand.{name}:") as info:
        OperatorHand.decode(wire(HAND, **{name: values}))
    assert info.value.field == name


def test_non_finite_scalar() -> None:
    with pytest.raises(NonFiniteValue, match="operator_hand.thumb_abduction"):
        OperatorHand.decode(wire(HAND, thumb_abduction=math.nan))
    with pytest.raises(NonFiniteValue, match="policy_action.dt_s"):
        PolicyAction.decode(wire(SAMPLES[7], dt_s=math.inf))


def test_other_types_errors() -> None:
    setpoint, state, haptic, cam, action = SAMPLES[2], SAMPLES[3], SAMPLES[5], SAMPLES[6], SAMPLES[7]
    cases = [
        (TwinSetpoint, wire(setpoint, q=[0.0] * 12), MalformedMessage, "q"),
        (TwinSetpoint, wire(setpoint, tick=-1), OutOfRange, "tick"),
        (TwinSetpoint, wire(setpoint, source="policy2"), OutOfRange, "source"),
        (RobotStateMsg, wire(state, fingertip_forces=[0, -0.1, 0, 0, 0]), OutOfRange, "fingertip_forces"),
        (RobotStateMsg, wire(state, contact_forces=[0, 0, math.nan, 0, 0]), NonFiniteValue, "contact_forces"),
        (RobotStateMsg, wire(state, motor_values=[0.0] * 5), MalformedMessage, "motor_values"),
        (HapticCommand, wire(haptic, duty=[0, 0, 1.01, 0, 0]), OutOfRange, "duty"),
        (HapticCommand, wire(haptic, forces=[0, 0, -1, 0, 0]), OutOfRange, "forces"),
        (CameraFrameMsg, wire(cam, jpeg=b"\x89PNG\r\n\x1a\n"), MalformedMessage, "jpeg"),
        (CameraFrameMsg, wire(cam, jpeg="\xff\xd8"), MalformedMessage, "jpeg"),
        (CameraFrameMsg, wire(cam, width=0), OutOfRange, "width"),
        (PolicyAction, wire(action, actions=[]), MalformedMessage, "actions"),
        (PolicyAction, wire(action, actions=[[0.0] * 13] * 201), MalformedMessage, "actions"),
        (PolicyAction, wire(action, actions=[[0.0] * 13, [0.0] * 12]), MalformedMessage, "actions"),
        (PolicyAction, wire(action, actions=[0.0] * 13), MalformedMessage, "actions"),
        (PolicyAction, wire(action, dt_s=0.0), OutOfRange, "dt_s"),
        (ControlRequest, wire(SAMPLES[8], action="take_over"), OutOfRange, "action"),
        (ControlRequest, wire(SAMPLES[9], source=None), MalformedMessage, "source"),
        (ControlReply, wire(SAMPLES[10], ok="yes"), MalformedMessage, "ok"),
        (ServerStatus, wire(SAMPLES[12], counters={"lost": -1}), OutOfRange, "counters['lost']"),
        (ServerStatus, wire(SAMPLES[12], rates_hz={"ik": True}), MalformedMessage, "rates_hz['ik']"),
        (ServerStatus, wire(SAMPLES[12], rates_hz=[1.0]), MalformedMessage, "rates_hz"),
        (ServerStatus, wire(SAMPLES[12], latencies_ms={b"ik": 1.0}), MalformedMessage, "latencies_ms"),
        (RecordRequest, wire(SAMPLES[-7], label="great"), OutOfRange, "label"),
        (RecordRequest, wire(SAMPLES[-7], action="pause"), OutOfRange, "action"),
        (RecordRequest, wire(SAMPLES[-7], task="a/b"), OutOfRange, "task"),
        (RecordReply, wire(SAMPLES[-5], counters={"written": -1}), OutOfRange, "counters['written']"),
        (SceneRequest, wire(SAMPLES[-3], action="teleport"), OutOfRange, "action"),
        (SceneRequest, wire(SAMPLES[-3], seed=-1), OutOfRange, "seed"),
        (SceneRequest, wire(SAMPLES[-3], seed=1.5), MalformedMessage, "seed"),
        (SceneReply, wire(SAMPLES[-1], block=[0.4, 0.0, math.nan, 0.02]), NonFiniteValue, "block"),
        (SceneReply, wire(SAMPLES[-1], events={"grasp": -3}), OutOfRange, "events['grasp']"),
        (SceneReply, wire(SAMPLES[-1], events={"wave": 3}), OutOfRange, "events"),
    ]
    for cls, payload, error, name in cases:
        with pytest.raises(error) as info:
            cls.decode(payload)
        assert type(info.value) is error and info.value.field == name, (cls.TYPE, name, info.value)


def test_per_type_size_limits() -> None:
    big = JPEG + bytes(1024 * 1024)
    cam = CameraFrameMsg(camera="wrist", width=640, height=480, jpeg=big, capture_t_ns=0)
    assert CameraFrameMsg.decode(cam.encode()) == cam  # 1 MiB is fine for a camera frame ...
    with pytest.raises(OversizedMessage):
        decode_any(None, wire(SAMPLES[1], pad=bytes(MAX_BYTES)))  # ... but not for anything else
    with pytest.raises(OversizedMessage):  # refused before unpacking: this is not even msgpack
        CameraFrameMsg.decode(b"\x00" * (CAMERA_MAX_BYTES + 1))
    with pytest.raises(OversizedMessage):  # and senders cannot produce one
        CameraFrameMsg(camera="wrist", width=1, height=1, jpeg=JPEG + bytes(CAMERA_MAX_BYTES), capture_t_ns=0).encode()


def test_constructors_validate_so_senders_fail_early() -> None:
    good = dict(client_id="c", operator_id="o", engaged=True, frame="openxr", wrist_position=[0, 0, 0],
                wrist_quaternion=[0, 0, 0, 1], flexion=[0] * 5, thumb_abduction=0.0)
    for change, error in [({"flexion": [0, 0, 1.5, 0, 0]}, OutOfRange), ({"wrist_position": [0, math.nan, 0]},
                          NonFiniteValue), ({"flexion": np.zeros(5, dtype=bool)}, MalformedMessage),
                          ({"thumb_abduction": np.bool_(True)}, MalformedMessage), ({"engaged": 1}, MalformedMessage),
                          ({"wrist_position": np.zeros((3, 1))}, MalformedMessage), ({"client_id": ""}, OutOfRange),
                          ({"client_id": "x" * 65}, OutOfRange), ({"frame": "unity"}, OutOfRange)]:
        with pytest.raises(error):
            OperatorHand(**{**good, **change})
    with pytest.raises(MalformedMessage):
        ControlRequest(client_id="c", operator_id="o", action="set_source")
    with pytest.raises(MalformedMessage):
        PolicyAction(actions=np.zeros((2, 12)), dt_s=0.1, obs_t_ns=0, client_id="p")
    assert OperatorHand(**{**good, "seq": np.uint64(5)}).seq == 5  # numpy ints are fine


def test_decode_any_and_peek() -> None:
    keys = Keys()
    hand, cam, request = SAMPLES[0], SAMPLES[6], SAMPLES[8]
    assert decode_any(keys.operator_hand(hand.client_id), hand.encode()) == hand
    assert decode_any(keys.camera("front"), cam.encode()) == cam
    assert decode_any(keys.control(request.client_id), request.encode()) == request
    assert message_class(keys.heartbeat("x")) is Heartbeat
    with pytest.raises(WrongType):
        decode_any(keys.robot_state, hand.encode())
    with pytest.raises(WrongType):
        decode_any("no/such/key", hand.encode())
    with pytest.raises(WrongType):
        decode_any(None, wire(hand, type="teleport"))
    with pytest.raises(VersionMismatch):
        decode_any(None, wire(hand, v=0))
    with pytest.raises(VersionMismatch, match="upgrade the client"):  # an old client is told what changed
        decode_any(None, wire(hand, v=1))
    assert peek_version(wire(hand, v=1)) == 1 and peek_version(b"junk") is None
    old = msgpack.unpackb(ControlReply(ok=False, action="", source="hold", holder=None, reason="upgrade",
                                       t_ns=1).encode_as_version(1))
    assert old["v"] == 1 and old["reason"] == "upgrade"
    with pytest.raises(MalformedMessage):
        peek_type(msgpack.packb({"v": 1}))
    with pytest.raises(MalformedMessage):
        Heartbeat.decode("not bytes")  # type: ignore[arg-type]

    class ZBytesLike:  # zenoh.ZBytes: payloads with to_bytes() are accepted
        def to_bytes(self) -> bytes:
            return hand.encode()

    assert decode_any(keys.operator_hand("x"), ZBytesLike()) == hand  # type: ignore[arg-type]
    assert decode_any(None, ZBytesLike()) == hand  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------------------- keys
def test_keys() -> None:
    k = Keys()
    assert k.robot == "xarm7" and k.prefix == "tele/xarm7"
    assert k.operator_hand("quest-1") == "tele/xarm7/operator/hand/quest-1"
    assert k.operator_hand_any == "tele/xarm7/operator/hand/*"
    assert k.served(k.operator_hand_any) == "tele/xarm7/operator/hand/**"  # also the bare version-1 key
    assert k.heartbeat("quest-1") == "tele/xarm7/heartbeat/quest-1" and k.heartbeat_any == "tele/xarm7/heartbeat/*"
    assert k.setpoint == "tele/xarm7/twin/setpoint" and k.robot_state == "tele/xarm7/robot/state"
    assert k.haptics == "tele/xarm7/glove/haptics" and k.policy_action("p") == "tele/xarm7/policy/action/p"
    assert k.camera("front") == "tele/xarm7/camera/front" and k.camera_any == "tele/xarm7/camera/*"
    assert k.control("quest-1") == "tele/xarm7/control/request/quest-1" and k.status == "tele/xarm7/server/status"
    assert k.recorder("a") == "tele/xarm7/recorder/request/a" and k.control_any == "tele/xarm7/control/request/*"
    assert k.scene_reset("a") == "tele/xarm7/scene/reset/a" and k.scene_status("a") == "tele/xarm7/scene/status/a"
    with pytest.raises(ValueError, match="per-client"):
        k.served(k.status)
    assert k.liveliness("operator", "quest-1") == "tele/xarm7/alive/operator/quest-1"
    assert k.liveliness_any == "tele/xarm7/alive/**" and k.all == "tele/xarm7/**"
    assert Keys("lab_2").setpoint == "tele/lab_2/twin/setpoint"


@pytest.mark.parametrize("bad", ["a/b", "*", "**", "", "a b", "$*", "x#", "é", "x" * 65, None, 3])
def test_key_names_validated(bad: object) -> None:
    with pytest.raises(ValueError):
        Keys(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        Keys().heartbeat(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        Keys().camera(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        Keys().liveliness("operator", bad)  # type: ignore[arg-type]
    for per_client in (Keys().operator_hand, Keys().policy_action, Keys().control, Keys().recorder,
                       Keys().scene_reset, Keys().scene_status):
        with pytest.raises(ValueError):
            per_client(bad)


def test_parse_key() -> None:
    k = Keys("r1")
    data_keys = [k.operator_hand("c"), k.heartbeat("c"), k.setpoint, k.robot_state, k.haptics, k.camera("front"),
                 k.policy_action("c"), k.control("c"), k.status]
    streams = {parse_key(key).stream for key in data_keys}  # type: ignore[union-attr]
    assert streams <= set(MESSAGE_TYPES) and len(streams) == len(data_keys)
    assert parse_key(k.heartbeat("quest")) == KeyInfo("r1", "heartbeat", ("quest",))
    assert parse_key(k.operator_hand("quest")) == KeyInfo("r1", "operator_hand", ("quest",))
    assert parse_key(k.scene_status("quest")) == KeyInfo("r1", "scene_request", ("quest",))
    assert parse_key("tele/r1/operator/hand") == KeyInfo("r1", "operator_hand")  # version 1: names no sender
    assert sender(k.operator_hand("quest"), "operator_hand") == "quest"
    assert sender(k.control("quest"), "control_request") == "quest"
    for nobody in ("tele/r1/operator/hand", k.operator_hand_any, k.control("quest"), "tele/r1/operator/hand/a/b"):
        assert sender(nobody, "operator_hand") is None, nobody
    assert parse_key(k.camera("wrist")) == KeyInfo("r1", "camera_frame", ("wrist",))
    assert parse_key(k.liveliness("viewer", "v1")) == KeyInfo("r1", "liveliness", ("viewer", "v1"))
    for bad in [k.heartbeat_any, k.liveliness_any, "tele/r1", "tele/r1/operator", "other/r1/robot/state",
                "tele/r1/robot/state/extra", "tele/r1/unknown/thing", ""]:
        assert parse_key(bad) is None, bad


# ------------------------------------------------------------------------------------------------- sequencing
def test_sequencer() -> None:
    s = Sequencer()
    assert [s.next() for _ in range(3)] == [0, 1, 2]
    wrap = Sequencer(2**64 - 1)
    assert wrap.next() == 2**64 - 1 and wrap.next() == 0
    shared, got = Sequencer(), []
    threads = [threading.Thread(target=lambda: got.extend(shared.next() for _ in range(1000))) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(got) == list(range(4000))


def test_sequence_tracker_loss_duplicates_reordering() -> None:
    t = SequenceTracker()
    accepted = [t.observe(s) for s in [10, 11, 12, 15, 16, 16, 14, 14, 20, 13, 21, 5]]
    assert accepted == [True, True, True, True, True, False, False, False, True, False, True, False]
    # 13, 14 skipped at 15 (then both arrived late), 17..19 skipped at 20; 5 is from before the first seen seq
    assert t.counters() == {"received": 12, "accepted": 7, "lost": 3, "jumps": 0, "duplicates": 2, "reordered": 3,
                            "restarts": 0}
    assert t.last_seq == 21


def test_sequence_tracker_restarts() -> None:
    t = SequenceTracker(window=100)
    for s in range(500, 510):
        t.observe(s)
    assert t.observe(0)  # far behind the window: the sender started over
    assert t.restarts == 1 and t.last_seq == 0 and t.lost == 0
    t = SequenceTracker()
    assert t.observe(50, t_ns=1_000) and not t.observe(49, t_ns=900)  # older timestamp: a late message
    assert t.observe(0, t_ns=2_000) and t.restarts == 1 and t.reordered == 1  # newer timestamp: a restart
    t.reset()
    assert t.observe(7) and t.accepted == 3


# ------------------------------------------------------------------------------------------------------- fuzz
def _random_object(rng: np.random.Generator, depth: int = 0) -> object:
    kind = int(rng.integers(0, 11 if depth < 3 else 8))
    if kind == 0:
        return None
    if kind == 1:
        return bool(rng.integers(2))
    if kind == 2:
        return int(rng.integers(-(2**63), 2**63 - 1))
    if kind == 3:
        return float(rng.choice([rng.normal() * 10.0 ** int(rng.integers(-3, 4)), math.nan, math.inf, -0.0, 1e308]))
    if kind == 4:
        return "".join(chr(c) for c in rng.integers(32, 0x2FF, rng.integers(0, 12)))
    if kind == 5:
        return rng.bytes(int(rng.integers(0, 20)))
    if kind == 6:
        return [float(x) for x in rng.normal(size=int(rng.choice([0, 3, 4, 5, 6, 12, 13, 14])))]
    if kind == 7:
        return str(rng.choice(["operator", "policy", "hold", "openxr", "engage", "set_source", "front"]))
    if kind == 8:
        return [_random_object(rng, depth + 1) for _ in range(rng.integers(0, 5))]
    if kind == 9:
        return [[float(x) for x in row] for row in rng.normal(size=(int(rng.integers(0, 4)), 13))]
    return {str(_random_object(rng, depth + 1)): _random_object(rng, depth + 1) for _ in range(rng.integers(0, 4))}


def _fuzz_payloads(rng: np.random.Generator, n: int) -> list[bytes]:
    out = []
    for i in range(n):
        base = SAMPLES[i % len(SAMPLES)]
        mode = i % 4
        if mode == 0:  # random bytes
            out.append(rng.bytes(int(rng.integers(0, 64))))
        elif mode == 1:  # a random msgpack object
            out.append(msgpack.packb(_random_object(rng), use_bin_type=True))
        elif mode == 2:  # a valid message with one field replaced or dropped
            name = str(rng.choice(list(base.to_wire())))
            out.append(wire(base, **{name: ... if rng.random() < 0.2 else _random_object(rng)}))
        else:  # a valid payload with flipped bytes
            b = bytearray(base.encode()[:2000])
            for j in rng.integers(0, len(b), 3):
                b[j] = int(rng.integers(256))
            out.append(bytes(b))
    return out


def test_fuzz_decoders_raise_only_protocol_errors() -> None:
    rng = np.random.default_rng(20240611)
    decoders = [cls.decode for cls in MESSAGE_TYPES.values()] + [lambda p: decode_any(None, p), peek_type]
    decoded = 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numpy overflow warning would be a bug too
        for payload in _fuzz_payloads(rng, 2000):
            for decode in decoders:
                try:
                    decode(payload)
                    decoded += 1
                except ProtocolError:
                    pass  # any other exception fails the test
    assert decoded > 0  # some mutations are harmless: the loop really reaches the success path


# ------------------------------------------------------------------------------------------------------- docs
def test_docs_example_matches_the_encoder() -> None:
    """docs/protocol.md's byte-level example is what the encoder produces for the message it describes."""
    text = (Path(__file__).parents[1] / "docs" / "protocol.md").read_text()
    block = re.search(r"<!-- example-hex -->\s*```\n(.*?)```", text, re.S)
    assert block, "the hex example block is missing from docs/protocol.md"
    payload = bytes.fromhex(block.group(1))
    example = OperatorHand(client_id="quest-1", operator_id="alice", engaged=True, frame="openxr",
                           wrist_position=[0.25, 1.5, -0.5], wrist_quaternion=[0.0, 0.0, 0.0, 1.0],
                           flexion=[0.0, 0.25, 0.5, 0.75, 1.0], thumb_abduction=0.5, seq=42,
                           t_ns=1_700_000_000_000_000_000)
    assert payload == example.encode()


def test_sequence_tracker_serial_number_arithmetic_across_the_wrap():
    t = SequenceTracker()
    for s in (2**64 - 3, 2**64 - 2, 2**64 - 1, 0, 1):  # 0 follows 2^64 - 1
        assert t.observe(s)
    assert t.lost == 0 and t.last_seq == 1
    assert not t.observe(2**64 - 2)  # 3 behind, across the wrap: a late one
    assert t.reordered == 0 and t.duplicates == 1  # it was seen already
    t = SequenceTracker()
    assert t.observe(5) and not t.observe(2**64 - 1)  # a forged 2^64 - 1 after 5 is 6 behind, not far ahead
    assert t.observe(6) and t.observe(7)
    assert t.observe(5 + 2**62) and t.jumps == 1 and t.lost == 0  # far ahead: one jump, not 2^62 losses
    assert t.observe(8) and t.restarts == 1  # the real sender again, far behind the forged seq: a restart
    for f in ("received", "accepted", "lost", "jumps", "duplicates", "reordered", "restarts"):
        assert 0 <= getattr(t, f) < 2**64
