"""Wire messages: frozen dataclasses that encode to / decode from msgpack maps (docs/protocol.md is the spec).

Every payload is one msgpack map: the envelope `v` (SCHEMA_VERSION), `type` (the class's TYPE tag), `seq` (the
sender's uint64 per-stream counter, see Sequencer) and `t_ns` (the sender's time.time_ns() at creation, int64),
then the message's fields under their dataclass names. Arrays travel as (nested) msgpack arrays of numbers and
come back as read-only float64 numpy arrays; unknown extra map entries are ignored (forward compatibility).

Validation lives in one place, the field specs (`_Spec` subclasses) attached to each dataclass field. It runs in
`__post_init__`, so a message that exists is valid: senders fail when they build a bad message, and `decode` is
"unpack, check the envelope, construct". Errors are ProtocolError subclasses naming the message type and field.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, NoReturn, TypeVar

import msgpack
import numpy as np

from teleproto.keys import MAX_NAME_LEN, NAME_PATTERN, parse_key
from teleproto.layout import FINGERS, HAND_JOINT_NAMES, N_FINGERS, N_HAND, N_JOINTS  # noqa: F401  (re-exported)

SCHEMA_VERSION = 2  # 2: every message that acts travels on a key naming its sender (keys.PER_CLIENT)
# What an older client is told (VersionMismatch's text, also in the replies a server sends it).
UPGRADE_HINT = ("version 2 sends every message that acts on a key naming its sender (tele/<robot>/operator/hand/"
                "<client_id>, control/request/<client_id>, ...): upgrade the client (docs/protocol.md)")
MAX_BYTES = 64 * 1024  # every non-camera message
CAMERA_MAX_BYTES = 8 * 1024 * 1024
MAX_POSITION_M = 10.0  # |coordinate| bound for positions: anything further is a unit or frame bug
MAX_ACTION_CHUNK = 200
UINT64_MAX = 2**64 - 1
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1

FRAMES = ("openxr", "robot")
ROLES = ("operator", "policy", "viewer", "recorder", "other")
SOURCES = ("operator", "policy", "hold")
# What moved a tick's set-point (TwinSetpoint.driver): the operator's hand, the policy's chunk, a handover blend
# between the two, or nothing (held still: clutch released, a stale hand, a hold, a policy fault).
DRIVERS = ("operator", "policy", "handover", "still")
ACTIONS = ("engage", "disengage", "set_source", "hold", "release_hold")
RECORD_ACTIONS = ("start", "stop", "label", "status")
LABELS = ("success", "failure", "unknown")
HAPTICS_SWITCH = ("on", "off")  # the server's glove feedback switch
SCENE_ACTIONS = ("reset", "status")
TASK_EVENTS = ("grasp", "lift", "release", "drop", "broke")
TASK_VARIANTS = ("pick_place", "fragile", "heavy")  # the simulated task's variants (teleserver.sim.task)
JPEG_SOI = b"\xff\xd8"


# --------------------------------------------------------------------------------------------------- errors
class ProtocolError(ValueError):
    """A payload (or message being built) violates the protocol. `msg_type` / `field` say where, when known."""

    def __init__(self, detail: str, *, msg_type: str | None = None, field: str | None = None) -> None:
        self.detail, self.msg_type, self.field = detail, msg_type, field
        where = ".".join(p for p in (msg_type, field) if p)
        super().__init__(f"{where}: {detail}" if where else detail)


class MalformedMessage(ProtocolError):
    """Not msgpack, not a map, a missing field, a wrong type (bool vs number included) or a wrong array shape."""


class VersionMismatch(ProtocolError):
    """The envelope's `v` is not SCHEMA_VERSION."""


class WrongType(ProtocolError):
    """The envelope's `type` is not the one expected (or no message type is known for it / for the key)."""


class OversizedMessage(ProtocolError):
    """The payload exceeds its type's size limit (checked before unpacking)."""


class NonFiniteValue(ProtocolError):
    """A NaN or an infinity in a numeric field."""


class OutOfRange(ProtocolError):
    """A well-typed value outside its domain: numeric range, quaternion norm, enum value, name, text length."""


def _fail(exc: type[ProtocolError], tag: str | None, name: str | None, detail: str) -> NoReturn:
    raise exc(detail, msg_type=tag, field=name)


def _tname(value: object) -> str:
    return type(value).__name__


def _is_number(x: object) -> bool:
    # bool is an int subclass in Python (and msgpack has a distinct bool type): never accept it as a number.
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _is_int(x: object) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


# ---------------------------------------------------------------------------------------------- field specs
class _Spec:
    """How one field is validated / normalized (`check`, used for constructor and wire values alike) and
    written (`to_wire`). `optional` fields accept None (msgpack nil) and may be absent from the map."""

    optional: bool = False

    def check(self, tag: str, name: str, value: Any) -> Any:
        raise NotImplementedError

    def to_wire(self, value: Any) -> Any:
        return value


def _check_range(tag: str, name: str, values: np.ndarray, lo: float | None, hi: float | None,
                 lo_open: bool = False) -> None:
    """NonFiniteValue for NaN/inf, OutOfRange outside [lo, hi] (or (lo, hi] with lo_open)."""
    flat = values.reshape(-1)
    at = (lambda i: "") if values.ndim == 0 else (lambda i: f" at flat index {i}")
    if not np.isfinite(flat).all():
        i = int(np.flatnonzero(~np.isfinite(flat))[0])
        _fail(NonFiniteValue, tag, name, f"non-finite value {flat[i]}{at(i)}")
    bad = np.zeros(flat.shape, dtype=bool)
    if lo is not None:
        bad |= flat <= lo if lo_open else flat < lo
    if hi is not None:
        bad |= flat > hi
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        interval = f"{'(' if lo_open else '['}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
        _fail(OutOfRange, tag, name, f"value {flat[i]}{at(i)} outside {interval}")


@dataclass(frozen=True)
class _Int(_Spec):
    lo: int = INT64_MIN
    hi: int = INT64_MAX
    optional: bool = False

    def check(self, tag: str, name: str, value: Any) -> int | None:
        if value is None and self.optional:
            return None
        if not _is_int(value):
            _fail(MalformedMessage, tag, name, f"expected an integer, got {_tname(value)}")
        if not self.lo <= int(value) <= self.hi:
            _fail(OutOfRange, tag, name, f"{int(value)} outside [{self.lo}, {self.hi}]")
        return int(value)


@dataclass(frozen=True)
class _Float(_Spec):
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False

    def check(self, tag: str, name: str, value: Any) -> float:
        if not _is_number(value):
            _fail(MalformedMessage, tag, name, f"expected a number, got {_tname(value)}")
        try:
            x = float(value)  # ints are accepted (JS/C# encoders may send 1 for 1.0)
        except OverflowError:
            _fail(NonFiniteValue, tag, name, "integer too large for a float64")
        _check_range(tag, name, np.array(x), self.lo, self.hi, self.lo_open)
        return x


@dataclass(frozen=True)
class _Bool(_Spec):
    def check(self, tag: str, name: str, value: Any) -> bool:
        if not isinstance(value, (bool, np.bool_)):
            _fail(MalformedMessage, tag, name, f"expected a bool, got {_tname(value)}")
        return bool(value)


@dataclass(frozen=True)
class _Str(_Spec):
    """A string: a key-chunk name (`name=True`), one of `choices`, or free text of at most `max_len`."""

    max_len: int = 128
    name: bool = False
    choices: tuple[str, ...] | None = None
    optional: bool = False

    def check(self, tag: str, name: str, value: Any) -> str | None:
        if value is None and self.optional:
            return None
        if not isinstance(value, str):
            _fail(MalformedMessage, tag, name, f"expected a string, got {_tname(value)}")
        if self.choices is not None and value not in self.choices:
            _fail(OutOfRange, tag, name, f"{value!r} is not one of {self.choices}")
        if self.name and NAME_PATTERN.fullmatch(value) is None:
            _fail(OutOfRange, tag, name, f"{value!r} must be 1..{MAX_NAME_LEN} characters from [A-Za-z0-9_-]")
        if len(value) > self.max_len:
            _fail(OutOfRange, tag, name, f"longer than {self.max_len} characters")
        return str(value)


_NAME = _Str(max_len=MAX_NAME_LEN, name=True)


def _choice(options: tuple[str, ...], optional: bool = False) -> _Str:
    return _Str(choices=options, optional=optional)


@dataclass(frozen=True)
class _Array(_Spec):
    """A float64 array of `shape`; a dim given as (lo, hi) is variable within those bounds (first dim only)."""

    shape: tuple[int | tuple[int, int], ...]
    lo: float | None = None
    hi: float | None = None
    optional: bool = False

    def _dim_ok(self, depth: int, n: int) -> bool:
        d = self.shape[depth]
        return n == d if isinstance(d, int) else d[0] <= n <= d[1]

    def _shape_text(self) -> str:
        return "(" + ", ".join(str(d) if isinstance(d, int) else f"{d[0]}..{d[1]}" for d in self.shape) + ")"

    def check(self, tag: str, name: str, value: Any) -> np.ndarray | None:
        if value is None and self.optional:
            return None
        arr = self._to_array(tag, name, value)
        _check_range(tag, name, arr, self.lo, self.hi)
        arr.setflags(write=False)
        return arr

    def _to_array(self, tag: str, name: str, value: Any) -> np.ndarray:
        def bad_shape(got: object) -> NoReturn:
            _fail(MalformedMessage, tag, name, f"expected an array of shape {self._shape_text()}, got {got}")

        if isinstance(value, np.ndarray):
            if value.dtype.kind not in "iuf":  # no bool / complex / object arrays
                _fail(MalformedMessage, tag, name, f"expected numbers, got a {value.dtype} array")
            if value.ndim != len(self.shape) or not all(self._dim_ok(i, n) for i, n in enumerate(value.shape)):
                bad_shape(f"shape {value.shape}")
            return value.astype(np.float64)  # always a copy: the message owns its data
        # Nested lists (the wire form): walk them, checking each length and each leaf's type.
        flat: list[Any] = []

        def walk(v: Any, depth: int) -> None:
            if depth == len(self.shape):
                if not _is_number(v):
                    _fail(MalformedMessage, tag, name, f"expected numbers, got a {_tname(v)}")
                flat.append(v)
                return
            if isinstance(v, np.ndarray):
                v = v.tolist() if v.dtype.kind in "iuf" else [None]  # [None] fails the leaf check above
            if not isinstance(v, (list, tuple)):
                bad_shape(_tname(v) if depth == 0 else f"a {_tname(v)} at depth {depth}")
            if not self._dim_ok(depth, len(v)):
                bad_shape(f"length {len(v)} at depth {depth}")
            for item in v:
                walk(item, depth + 1)

        walk(value, 0)
        dims = (len(value),) + tuple(d for d in self.shape[1:] if isinstance(d, int))
        try:
            return np.array(flat, dtype=np.float64).reshape(dims)
        except OverflowError:
            _fail(NonFiniteValue, tag, name, "integer too large for a float64")

    def to_wire(self, value: np.ndarray) -> list[Any]:
        return value.tolist()


@dataclass(frozen=True)
class _Quaternion(_Array):
    """A (4,) quaternion with norm in [0.5, 2], normalized to unit length (component order is the field's)."""

    shape: tuple[int | tuple[int, int], ...] = (4,)

    def check(self, tag: str, name: str, value: Any) -> np.ndarray:
        q = super().check(tag, name, value)
        assert q is not None
        n = math.hypot(*q)  # no overflow warning for huge components
        if not 0.5 <= n <= 2.0:
            _fail(OutOfRange, tag, name, f"quaternion norm {n:.6g} outside [0.5, 2]")
        if abs(n - 1.0) > 1e-12:  # skip already-unit ones so a decode reproduces the sender's values bit for bit
            q = q / n
            q.setflags(write=False)
        return q


@dataclass(frozen=True)
class _Bytes(_Spec):
    prefix: bytes = b""
    what: str = "bytes"

    def check(self, tag: str, name: str, value: Any) -> bytes:
        if not isinstance(value, (bytes, bytearray, memoryview)):
            _fail(MalformedMessage, tag, name, f"expected binary data, got {_tname(value)}")
        data = bytes(value)
        if not data.startswith(self.prefix):
            _fail(MalformedMessage, tag, name, f"not {self.what} (must start with {self.prefix.hex(' ')})")
        return data


@dataclass(frozen=True)
class _Table(_Spec):
    """A map from short string names to numbers (validated by `values`)."""

    values: _Spec
    max_entries: int = 256
    optional: bool = False

    def check(self, tag: str, name: str, value: Any) -> dict[str, Any] | None:
        if value is None and self.optional:
            return None
        if not isinstance(value, dict):
            _fail(MalformedMessage, tag, name, f"expected a map, got {_tname(value)}")
        if len(value) > self.max_entries:
            _fail(OutOfRange, tag, name, f"more than {self.max_entries} entries")
        out = {}
        for k, v in value.items():
            if not isinstance(k, str) or not 0 < len(k) <= MAX_NAME_LEN:
                _fail(MalformedMessage, tag, name, f"keys must be strings of 1..{MAX_NAME_LEN} characters, got {k!r}")
            out[k] = self.values.check(tag, f"{name}[{k!r}]", v)
        return out

    def to_wire(self, value: dict[str, Any]) -> dict[str, Any]:
        return {k: self.values.to_wire(v) for k, v in value.items()}


def _f(spec: _Spec, **kw: Any) -> Any:
    """A dataclass field carrying its wire spec."""
    return field(metadata={"spec": spec}, **kw)


# ------------------------------------------------------------------------------------------- base and codec
M = TypeVar("M", bound="Message")
MESSAGE_TYPES: dict[str, type[Message]] = {}


@dataclass(frozen=True, eq=False, kw_only=True)
class Message:
    """Envelope and codec shared by all messages. Subclasses set TYPE (and MAX_BYTES) via class keywords.

    seq: the sender's per-stream uint64 counter (Sequencer); t_ns: the sender's time.time_ns() at creation.
    """

    TYPE: ClassVar[str] = ""
    MAX_BYTES: ClassVar[int] = MAX_BYTES

    seq: int = _f(_Int(0, UINT64_MAX), default=0)
    t_ns: int = _f(_Int(), default_factory=time.time_ns)

    def __init_subclass__(cls, tag: str = "", max_bytes: int = MAX_BYTES, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        if tag:
            cls.TYPE, cls.MAX_BYTES = tag, max_bytes
            MESSAGE_TYPES[tag] = cls

    def __post_init__(self) -> None:
        for name, spec in _specs(type(self)):
            object.__setattr__(self, name, spec.check(self.TYPE, name, getattr(self, name)))
        self._check()

    def _check(self) -> None:
        """Cross-field rules (override); single fields are checked by their specs."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_same(getattr(self, n), getattr(other, n)) for n, _ in _specs(type(self)))

    __hash__ = None  # type: ignore[assignment]  (holds arrays)

    def to_wire(self) -> dict[str, Any]:
        """The msgpack map (envelope first)."""
        m: dict[str, Any] = {"v": SCHEMA_VERSION, "type": self.TYPE}
        for name, spec in _specs(type(self)):
            value = getattr(self, name)
            m[name] = None if value is None else spec.to_wire(value)
        return m

    def encode(self) -> bytes:
        data: bytes = msgpack.packb(self.to_wire(), use_bin_type=True)
        _check_size(data, self.MAX_BYTES, self.TYPE)
        return data

    def encode_as_version(self, v: int) -> bytes:
        """The same map stamped with schema version `v` (1 <= v <= SCHEMA_VERSION): only for a server's reply to
        an older client, telling it why it is refused in a form it can decode (replies did not change)."""
        if not (_is_int(v) and 1 <= v <= SCHEMA_VERSION):
            raise ValueError(f"version must be in 1..{SCHEMA_VERSION}, got {v!r}")
        data: bytes = msgpack.packb(self.to_wire() | {"v": v}, use_bin_type=True)
        _check_size(data, self.MAX_BYTES, self.TYPE)
        return data

    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
        m = _unpack(payload, cls.MAX_BYTES, cls.TYPE)
        _check_envelope(m, cls.TYPE)
        return cls.from_wire(m)

    @classmethod
    def from_wire(cls: type[M], m: dict[Any, Any]) -> M:
        """Build from an unpacked map whose envelope was checked: missing fields fail, extra ones are ignored."""
        kwargs = {}
        for name, spec in _specs(cls):
            if name not in m and not spec.optional:
                _fail(MalformedMessage, cls.TYPE, name, "missing field")
            kwargs[name] = m.get(name)
        return cls(**kwargs)


@functools.cache
def _specs(cls: type[Message]) -> tuple[tuple[str, _Spec], ...]:
    return tuple((f.name, f.metadata["spec"]) for f in fields(cls))


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and np.array_equal(a, b)
    if isinstance(a, dict) or isinstance(b, dict):  # tables may hold arrays (RobotStateMsg.objects)
        return (isinstance(a, dict) and isinstance(b, dict) and a.keys() == b.keys()
                and all(_same(a[k], b[k]) for k in a))
    return bool(a == b)


def _reject_ext(code: int, data: bytes) -> NoReturn:
    raise ValueError(f"msgpack extension types are not used (got ext {code})")


def _as_buffer(payload: Any, tag: str | None) -> bytes | bytearray | memoryview:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        if not callable(getattr(payload, "to_bytes", None)):  # zenoh.ZBytes has to_bytes()
            _fail(MalformedMessage, tag, None, f"payload must be bytes, got {_tname(payload)}")
        payload = payload.to_bytes()
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            _fail(MalformedMessage, tag, None, f"payload.to_bytes() gave {_tname(payload)}")
    return payload


def _check_size(payload: bytes | bytearray | memoryview, max_bytes: int, tag: str | None) -> None:
    size = payload.nbytes if isinstance(payload, memoryview) else len(payload)
    if size > max_bytes:
        _fail(OversizedMessage, tag, None, f"{size} bytes exceeds the {max_bytes}-byte limit")


def _unpack(payload: Any, max_bytes: int, tag: str | None) -> dict[Any, Any]:
    payload = _as_buffer(payload, tag)
    _check_size(payload, max_bytes, tag)  # before unpacking: spend no work on a payload we would refuse anyway
    try:
        m = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True, ext_hook=_reject_ext,
                            max_str_len=max_bytes, max_bin_len=max_bytes, max_array_len=4096, max_map_len=512,
                            max_ext_len=0)
    except Exception as e:  # msgpack raises ValueError subclasses, UnicodeDecodeError, StackError, TypeError
        _fail(MalformedMessage, tag, None, f"not a valid msgpack payload ({_tname(e)}: {e})")
    if not isinstance(m, dict):
        _fail(MalformedMessage, tag, None, f"payload must be a msgpack map, got {_tname(m)}")
    return m


def _check_envelope(m: dict[Any, Any], expected: str | None) -> str:
    v, t = m.get("v"), m.get("type")
    if not _is_int(v):
        _fail(MalformedMessage, expected, "v", f"expected an integer schema version, got {_tname(v)}")
    if v != SCHEMA_VERSION:
        hint = f"; {UPGRADE_HINT}" if v < SCHEMA_VERSION else ""
        _fail(VersionMismatch, expected, "v", f"schema version {v}, this side speaks {SCHEMA_VERSION}{hint}")
    if not isinstance(t, str):
        _fail(MalformedMessage, expected, "type", f"expected a string type tag, got {_tname(t)}")
    if expected is not None and t != expected:
        _fail(WrongType, expected, "type", f"got a {t!r} message")
    return t


def peek_version(payload: Any) -> int | None:
    """The envelope's `v` of a payload, if it is a msgpack map with an integer `v` (nothing else validated)."""
    try:
        v = _unpack(payload, MAX_BYTES, None).get("v")
    except ProtocolError:
        return None
    return v if _is_int(v) else None


def peek_type(payload: bytes | bytearray | memoryview) -> str:
    """The `type` tag of a payload (size-checked against the largest limit; the rest is not validated)."""
    t = _unpack(payload, CAMERA_MAX_BYTES, None).get("type")
    if not isinstance(t, str):
        _fail(MalformedMessage, None, "type", f"expected a string type tag, got {_tname(t)}")
    return t


def message_class(key_or_type: str) -> type[Message]:
    """The class for a type tag or a concrete protocol key (the control key gives ControlRequest)."""
    key_or_type = str(key_or_type)  # also takes a zenoh.KeyExpr
    cls = MESSAGE_TYPES.get(key_or_type)
    if cls is None and (info := parse_key(key_or_type)) is not None:
        cls = MESSAGE_TYPES.get(info.stream)
    if cls is None:
        _fail(WrongType, None, None, f"no message type for {key_or_type!r}")
    return cls


def decode_any(key_or_type: str | None, payload: bytes | bytearray | memoryview) -> Message:
    """Decode by type tag or concrete key (size limit checked before unpacking), or with None by the payload's
    own tag (then the pre-unpack check uses the largest limit and the type's own limit is applied after).
    `payload` may also be anything with `to_bytes()` (zenoh.ZBytes)."""
    if key_or_type is not None:
        return message_class(key_or_type).decode(payload)
    payload = _as_buffer(payload, None)
    m = _unpack(payload, CAMERA_MAX_BYTES, None)
    tag = _check_envelope(m, None)
    cls = MESSAGE_TYPES.get(tag)
    if cls is None:
        _fail(WrongType, None, "type", f"unknown message type {tag!r}")
    _check_size(payload, cls.MAX_BYTES, cls.TYPE)
    return cls.from_wire(m)


# ------------------------------------------------------------------------------------------------ messages
_UNIT = {"lo": 0.0, "hi": 1.0}
_POS = {"lo": -MAX_POSITION_M, "hi": MAX_POSITION_M}
_JOINTS = _Array((N_JOINTS,))
_FORCES = _Array((N_FINGERS,), lo=0.0)
_STAMP = _Int()  # int64 ns


@dataclass(frozen=True, eq=False)
class OperatorHand(Message, tag="operator_hand"):
    """The operator's right wrist pose and finger state (headset / glove shim -> server, at the headset rate).

    frame "openxr": the XR reference space, right-handed, +X right, +Y up, -Z forward, metres.
    frame "robot": the robot base frame, +x forward, +y left, +z up, metres.
    wrist_position (3,) m; |each coordinate| <= 10 m.
    wrist_quaternion (4,) in (x, y, z, w) order (the OpenXR / WebXR order, in either frame); norm within
    [0.5, 2], stored normalized.
    flexion (5,) in [0, 1], FINGERS order (thumb, index, middle, ring, pinky): 0 extended, 1 fully flexed.
    thumb_abduction in [0, 1]: 0 thumb alongside the index, 1 fully spread.
    engaged: the clutch is held (the twin follows only while engaged).
    """

    client_id: str = _f(_NAME)
    operator_id: str = _f(_Str())
    engaged: bool = _f(_Bool())
    frame: str = _f(_choice(FRAMES))
    wrist_position: np.ndarray = _f(_Array((3,), **_POS))
    wrist_quaternion: np.ndarray = _f(_Quaternion())
    flexion: np.ndarray = _f(_Array((N_FINGERS,), **_UNIT))
    thumb_abduction: float = _f(_Float(**_UNIT))


@dataclass(frozen=True, eq=False)
class Heartbeat(Message, tag="heartbeat"):
    """Client -> server at 10 Hz on heartbeat/<client_id>: presence, and (via t_ns) clock offset / latency."""

    client_id: str = _f(_NAME)
    role: str = _f(_choice(ROLES))


@dataclass(frozen=True, eq=False)
class TwinSetpoint(Message, tag="twin_setpoint"):
    """Server -> driver / viewers at 120 Hz: the twin's joint target and where that puts the flange.

    q (13,) rad in JOINT_NAMES order (joint1..joint7, thumb yaw, thumb pitch, index, middle, ring, pinky).
    source: who drives the twin ("operator", "policy", "hold"). tick: the twin's control tick, >= 0.
    flange_position (3,) m and flange_quaternion (4,) in (w, x, y, z) order (MuJoCo's), robot base frame.
    driver: what moved this tick's set-point (one of DRIVERS); the source says who holds the drive, the driver
    whether they moved it (an operator holding control with the clutch released is source "operator", driver
    "still"). None: a sender that does not report it (before this field).
    """

    q: np.ndarray = _f(_JOINTS)
    source: str = _f(_choice(SOURCES))
    tick: int = _f(_Int(0, UINT64_MAX))
    flange_position: np.ndarray = _f(_Array((3,), **_POS))
    flange_quaternion: np.ndarray = _f(_Quaternion())
    driver: str | None = _f(_choice(DRIVERS, optional=True), default=None)


@dataclass(frozen=True, eq=False)
class RobotStateMsg(Message, tag="robot_state"):
    """Server -> clients at 30 Hz: the driver's feedback (see teleserver.drivers.base.RobotState).

    q (13,) rad and dq (13,) rad/s in JOINT_NAMES order; motor_values (6,) the hand's raw force readings in
    HAND_JOINT_NAMES order; fingertip_forces (5,) N >= 0 in FINGERS order; state_t_ns: when the driver sampled
    it (ns, the driver's clock); contact_forces (5,) N >= 0, the simulator's ground truth, None on hardware.
    objects: the simulator's object poses (e.g. "block", "basket"): name -> (7,) = position x, y, z [m] in the
    robot base frame, then quaternion w, x, y, z; None on hardware.
    """

    q: np.ndarray = _f(_JOINTS)
    dq: np.ndarray = _f(_JOINTS)
    motor_values: np.ndarray = _f(_Array((N_HAND,)))
    fingertip_forces: np.ndarray = _f(_FORCES)
    state_t_ns: int = _f(_STAMP)
    contact_forces: np.ndarray | None = _f(_Array((N_FINGERS,), lo=0.0, optional=True), default=None)
    objects: dict[str, np.ndarray] | None = _f(_Table(_Array((7,), **_POS), max_entries=32, optional=True),
                                               default=None)


@dataclass(frozen=True, eq=False)
class HapticCommand(Message, tag="haptic_command"):
    """Server -> glove shim at 30 Hz: forces (5,) N >= 0 and brake duty (5,) in [0, 1], FINGERS order.

    state_t_ns echoes the RobotStateMsg.state_t_ns these forces come from (end-to-end latency).
    """

    forces: np.ndarray = _f(_FORCES)
    duty: np.ndarray = _f(_Array((N_FINGERS,), **_UNIT))
    state_t_ns: int = _f(_STAMP)


@dataclass(frozen=True, eq=False)
class CameraFrameMsg(Message, tag="camera_frame", max_bytes=CAMERA_MAX_BYTES):
    """Server -> viewers / recorder at 30 Hz on camera/<name>: one JPEG image (msgpack bin, starts FF D8).

    width / height in pixels (1..16384); capture_t_ns: when the scene was captured (ns, RobotState's clock).
    """

    camera: str = _f(_NAME)
    width: int = _f(_Int(1, 16384))
    height: int = _f(_Int(1, 16384))
    jpeg: bytes = _f(_Bytes(JPEG_SOI, "a JPEG image"))
    capture_t_ns: int = _f(_STAMP)


@dataclass(frozen=True, eq=False)
class PolicyAction(Message, tag="policy_action"):
    """Policy worker -> server: a chunk of k (1..200) future 13-vector targets, rad, JOINT_NAMES order.

    actions[i] is meant for obs_t_ns + i * dt_s (dt_s > 0 s between actions); obs_t_ns is the timestamp of the
    observation the chunk answers (its RobotStateMsg.state_t_ns).
    """

    actions: np.ndarray = _f(_Array(((1, MAX_ACTION_CHUNK), N_JOINTS)))
    dt_s: float = _f(_Float(lo=0.0, lo_open=True))
    obs_t_ns: int = _f(_STAMP)
    client_id: str = _f(_NAME)


@dataclass(frozen=True, eq=False)
class ControlRequest(Message, tag="control_request"):
    """Client -> server as a Zenoh query on the control key; the server replies with a ControlReply.

    action: "engage" | "disengage" | "set_source" | "hold" | "release_hold"; source (one of SOURCES) is
    required for "set_source" and ignored otherwise.
    """

    client_id: str = _f(_NAME)
    operator_id: str = _f(_Str())
    action: str = _f(_choice(ACTIONS))
    source: str | None = _f(_choice(SOURCES, optional=True), default=None)

    def _check(self) -> None:
        if self.action == "set_source" and self.source is None:
            _fail(MalformedMessage, self.TYPE, "source", "required when action is 'set_source'")


@dataclass(frozen=True, eq=False)
class ControlReply(Message, tag="control_reply"):
    """The server's answer to a ControlRequest: ok, the request's action (echoed; free text, since it may
    answer an undecodable request), the source and control holder (client id or None) after it, and why."""

    ok: bool = _f(_Bool())
    action: str = _f(_Str(max_len=MAX_NAME_LEN))
    source: str = _f(_choice(SOURCES))
    holder: str | None = _f(_Str(max_len=MAX_NAME_LEN, name=True, optional=True))
    reason: str = _f(_Str(max_len=1024))


@dataclass(frozen=True, eq=False)
class RecordRequest(Message, tag="record_request"):
    """Client -> server as a Zenoh query on the recorder key; the server replies with a RecordReply.

    action "start": open a new episode (fails while one is recording); "stop": close it, with an optional
    label; "label": set the label / notes of the current (or, when stopped, the last) episode; "status": ask.
    label: "success" | "failure" | "unknown" (None: leave as is). operator_id / notes: free text, recorded.
    task: a short name of the task being demonstrated (a key-safe name).
    operator_group: the operator's skill group ("beginner" | "intermediate" | "expert" or free text), recorded in
    the episode's metadata; optional (absent / None: ""). haptics: "on" | "off" sets the server's glove feedback
    switch before the action (off: the forces are still measured and recorded, the published duty is 0);
    optional (absent / None: leave it).
    """

    client_id: str = _f(_NAME)
    action: str = _f(_choice(RECORD_ACTIONS))
    label: str | None = _f(_choice(LABELS, optional=True), default=None)
    operator_id: str = _f(_Str(), default="")
    notes: str = _f(_Str(max_len=4096), default="")
    task: str = _f(_NAME, default="pick_place")
    operator_group: str | None = _f(_Str(max_len=64, optional=True), default=None)
    haptics: str | None = _f(_choice(HAPTICS_SWITCH, optional=True), default=None)


@dataclass(frozen=True, eq=False)
class RecordReply(Message, tag="record_reply"):
    """The server's answer to a RecordRequest: ok, the action (echoed, free text), whether an episode is being
    recorded now, the episode id and file path concerned (None / "" if none), counters of the episode so far
    (messages written, dropped), and why."""

    ok: bool = _f(_Bool())
    action: str = _f(_Str(max_len=MAX_NAME_LEN))
    recording: bool = _f(_Bool())
    episode_id: str | None = _f(_Str(max_len=MAX_NAME_LEN, name=True, optional=True))
    path: str = _f(_Str(max_len=4096))
    counters: dict[str, int] = _f(_Table(_Int(0, UINT64_MAX)))
    reason: str = _f(_Str(max_len=1024))


@dataclass(frozen=True, eq=False)
class SceneRequest(Message, tag="scene_request"):
    """Client -> server as a Zenoh query on the scene key (simulated robots only); the server replies with a
    SceneReply.

    action "reset" (on the scene/reset key): hold control, put the robot back at HOME and a new block at the pose
    and size drawn from `seed` (None: the next seed after the current one), reset the twin there (a teleport, not a
    motion) and start scoring a new episode of the pick-and-place task; refused while another client holds control
    or an episode is being recorded. "status" (either key): the episode's score so far.
    """

    client_id: str = _f(_NAME)
    action: str = _f(_choice(SCENE_ACTIONS))
    seed: int | None = _f(_Int(0, 2**63 - 1, optional=True), default=None)
    task: str | None = _f(_choice(TASK_VARIANTS, optional=True), default=None)  # reset: the variant (None: as is)


@dataclass(frozen=True, eq=False)
class SceneReply(Message, tag="scene_reply"):
    """The server's answer to a SceneRequest: ok and why; the episode's seed, its number (resets since the server
    started: tells two episodes of one seed apart) and block (x, y [m, robot base frame], yaw [rad], half edge [m]); elapsed_s of simulated time since the reset; the task check evaluated now
    (success, and result: why not, or "block in the basket, released, at rest"); events: task event -> the
    50 Hz control step (since the reset) it first happened at (TASK_EVENTS: grasp, lift, release, drop, broke;
    absent: not yet)."""

    ok: bool = _f(_Bool())
    action: str = _f(_Str(max_len=MAX_NAME_LEN))
    reason: str = _f(_Str(max_len=1024))
    seed: int = _f(_Int(0, 2**63 - 1), default=0)
    episode: int = _f(_Int(0, INT64_MAX), default=0)
    block: np.ndarray = _f(_Array((4,), lo=-MAX_POSITION_M, hi=MAX_POSITION_M), default_factory=lambda: np.zeros(4))
    elapsed_s: float = _f(_Float(lo=0.0), default=0.0)
    success: bool = _f(_Bool(), default=False)
    result: str = _f(_Str(max_len=1024), default="")
    events: dict[str, int] = _f(_Table(_Int(0, INT64_MAX), max_entries=len(TASK_EVENTS)), default_factory=dict)
    task: str = _f(_choice(TASK_VARIANTS), default="pick_place")
    # the episode's drawn threshold [N]: break_force_n (fragile), slip_force_n (heavy); peak_force_n: the robot's
    # largest summed normal force on the block so far
    forces_n: dict[str, float] = _f(_Table(_Float(lo=0.0), max_entries=4), default_factory=dict)

    def _check(self) -> None:
        unknown = sorted(set(self.events) - set(TASK_EVENTS))
        if unknown:
            _fail(OutOfRange, self.TYPE, "events", f"unknown task events {unknown}; known: {TASK_EVENTS}")


@dataclass(frozen=True, eq=False)
class ServerStatus(Message, tag="server_status"):
    """Server -> clients at 1 Hz: current source and holder, and named measurements (<= 256 each, names of
    1..64 characters): rates_hz (>= 0), latencies_ms (may be negative across unsynchronized clocks), counters
    (uint64), plus a human-readable message."""

    source: str = _f(_choice(SOURCES))
    holder: str | None = _f(_Str(max_len=MAX_NAME_LEN, name=True, optional=True))
    rates_hz: dict[str, float] = _f(_Table(_Float(lo=0.0)))
    latencies_ms: dict[str, float] = _f(_Table(_Float()))
    counters: dict[str, int] = _f(_Table(_Int(0, UINT64_MAX)))
    message: str = _f(_Str(max_len=4096))


# -------------------------------------------------------------------------------------------- sequencing
class Sequencer:
    """A sender's per-stream sequence numbers: 0, 1, 2, ... (uint64, wrapping). Thread-safe."""

    def __init__(self, start: int = 0) -> None:
        self._next = start & UINT64_MAX
        self._lock = threading.Lock()

    def next(self) -> int:
        with self._lock:
            seq, self._next = self._next, (self._next + 1) & UINT64_MAX
            return seq


class SequenceTracker:
    """A receiver's bookkeeping for one sender's stream (keep one per sender key / client id).

    Sequence numbers are uint64 and wrap; "newer" is serial-number arithmetic (RFC 1982) modulo 2^64: b is newer
    than a when 0 < (b - a) mod 2^64 < 2^63, older when (b - a) mod 2^64 > 2^63 (2^63 itself: older). So 0 follows
    2^64 - 1, and a forged 2^64 - 1 after seq 5 is 6 behind, not far ahead.

    `observe(seq)` returns True when seq is newer than the last accepted one (use the message), False for a
    duplicate or a late (reordered) one (drop it: a newer state was already applied). Counters (each saturates at
    2^64 - 1): received, accepted, lost (seqs skipped by a jump of less than `window` and not (yet) seen: late
    arrivals within `window` are taken back off), jumps (a jump ahead of `window` or more: counted once, not as
    that many losses, so a forged seq cannot inflate `lost`), duplicates, reordered, restarts. A sender restart
    (its seq starting over) is detected when a seq goes back by `window` or more, or at once when `t_ns` is passed
    and is newer than the last accepted message's.
    """

    def __init__(self, window: int = 1024) -> None:
        if not 1 <= window < 2**32:
            raise ValueError("window must be in [1, 2^32)")
        self.window = window
        self._mask_all = (1 << window) - 1
        self.received = self.accepted = self.lost = self.jumps = self.duplicates = self.reordered = 0
        self.restarts = 0
        self.last_seq: int | None = None
        self._last_t_ns: int | None = None
        self._floor = 0  # first seq of the current epoch: nothing older than it was expected
        self._seen = 0  # bit i set: seq (last_seq - i) was received

    def reset(self) -> None:
        """Forget the stream position (e.g. the sender's liveliness token went away); counters are kept."""
        self.last_seq = self._last_t_ns = None

    def _accept(self, seq: int, t_ns: int | None, seen: int) -> bool:
        self.last_seq, self._last_t_ns, self._seen = seq, t_ns, seen & self._mask_all
        self.accepted = _sat(self.accepted + 1)
        return True

    def observe(self, seq: int, t_ns: int | None = None) -> bool:
        seq &= UINT64_MAX
        self.received = _sat(self.received + 1)
        last = self.last_seq
        if last is None:
            self._floor = seq
            return self._accept(seq, t_ns, 1)
        ahead = (seq - last) & UINT64_MAX
        if ahead == 0:
            self.duplicates = _sat(self.duplicates + 1)
            return False
        if ahead < 2**63:  # newer
            if ahead < self.window:
                self.lost = _sat(self.lost + ahead - 1)
                return self._accept(seq, t_ns, (self._seen << ahead) | 1)
            # A jump past the window (a long outage or a forged seq): one event, and a bitmap of one bit (a
            # forged far-ahead seq must not allocate a huge one).
            self.jumps = _sat(self.jumps + 1)
            self._floor = seq
            return self._accept(seq, t_ns, 1)
        age = 2**64 - ahead  # older by this many
        restarted = t_ns is not None and self._last_t_ns is not None and t_ns > self._last_t_ns
        if restarted or age >= self.window:
            self.restarts = _sat(self.restarts + 1)
            self._floor = seq
            return self._accept(seq, t_ns, 1)
        bit = 1 << age
        if self._seen & bit:
            self.duplicates = _sat(self.duplicates + 1)
        else:
            self._seen |= bit
            self.reordered = _sat(self.reordered + 1)
            if seq_newer_or_equal(seq, self._floor) and self.lost > 0:  # it was counted lost when the gap appeared
                self.lost -= 1
        return False

    def counters(self) -> dict[str, int]:
        return {"received": self.received, "accepted": self.accepted, "lost": self.lost, "jumps": self.jumps,
                "duplicates": self.duplicates, "reordered": self.reordered, "restarts": self.restarts}


def seq_newer_or_equal(b: int, a: int) -> bool:
    """Serial-number order of uint64 sequence numbers: b == a or b is newer than a (see SequenceTracker)."""
    return ((b - a) & UINT64_MAX) < 2**63


def _sat(n: int) -> int:
    """A counter saturated at the uint64 range (the status table's type)."""
    return n if n <= UINT64_MAX else UINT64_MAX

__all__ = [
    "ACTIONS", "CAMERA_MAX_BYTES", "DRIVERS", "FRAMES", "MAX_ACTION_CHUNK", "MAX_BYTES", "MAX_POSITION_M", "MESSAGE_TYPES",
    "ROLES", "SCHEMA_VERSION", "SOURCES",
    "ProtocolError", "MalformedMessage", "VersionMismatch", "WrongType", "OversizedMessage", "NonFiniteValue",
    "OutOfRange",
    "Message", "OperatorHand", "Heartbeat", "TwinSetpoint", "RobotStateMsg", "HapticCommand", "CameraFrameMsg",
    "PolicyAction", "ControlRequest", "ControlReply", "RecordRequest", "RecordReply", "ServerStatus",
    "RECORD_ACTIONS", "LABELS", "HAPTICS_SWITCH",
    "decode_any", "message_class", "peek_type", "peek_version", "UPGRADE_HINT", "Sequencer", "SequenceTracker",
    "seq_newer_or_equal",
]
