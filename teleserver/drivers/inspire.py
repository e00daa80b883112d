"""The Inspire RH56 hand (6 DoF) over RS485 / Modbus RTU, with all serial I/O on its own thread.

Register map (shared/reference/hardware.md): 6 values per block in the hand's register order (pinky, ring,
middle, index, thumb bend, thumb rotation = `inspire_hand.REGISTER_ORDER`); the ERROR and STATUS blocks are one
byte per DoF, two DoF per register (DoF 2k in the low byte of register k). This module converts everything to our
order (`inspire_hand.ACTUATED`: thumb yaw, thumb pitch, index, middle, ring, pinky) and to radians:
value = round(1000 (q_max - q) / (q_max - q_min)), 1000 = open, 0 = closed.

Threads: `connect` / `disconnect` block (call them from a worker thread); `set_target` and `read` are thread-safe
and never wait for the serial port. The I/O thread, each cycle at `poll_hz`: writes the newest ANGLE_SET target
(when there is a new one, or the last write failed), reads ANGLE_ACT and FORCE_ACT, then one of CURRENT / ERROR /
STATUS in turn (a register read takes ~6 ms: all five every cycle would not fit 40 Hz). A failed transaction is
counted and retried on the next cycle; after `max_consecutive_failures` in a row the hand reports unhealthy.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, replace
from typing import Callable, TypeVar

import numpy as np

from teleserver.drivers.base import DriverError, TargetError
from teleserver.drivers.modbus_rtu import ModbusClient, ModbusError, SerialLike, to_int16
from teleserver.robot import inspire_hand
from teleserver.timing import SYSTEM_CLOCK, Clock, Pacer

log = logging.getLogger(__name__)
T = TypeVar("T")

# Register addresses (16-bit registers).
CLEAR_ERROR = 1004
ANGLE_SET = 1486
FORCE_SET = 1498
SPEED_SET = 1522
ANGLE_ACT = 1546
FORCE_ACT = 1582
CURRENT = 1594
ERROR = 1606  # 6 bytes in 3 registers
STATUS = 1612  # 6 bytes in 3 registers

N_DOF = len(inspire_hand.ACTUATED)
# (q_min, q_max) [rad] of each actuated DoF, ACTUATED order.
Q_RANGES = np.array([inspire_hand.THUMB_YAW_RANGE, inspire_hand.THUMB_PITCH_RANGE]
                    + [inspire_hand.FINGER_PROXIMAL_RANGE] * 4, dtype=float)
_REG = list(inspire_hand.REGISTER_ORDER)  # register i holds ACTUATED[_REG[i]]

ERROR_BITS = ("stall", "over-temperature", "over-current", "motor fault", "communication")  # bit 0..4
STATUS_NAMES = {0: "releasing", 1: "grasping", 2: "at position", 3: "force reached", 5: "current limit",
                6: "stall", 7: "fault"}


def q_to_values(hand_q: np.ndarray) -> np.ndarray:
    """(6,) rad, ACTUATED order -> (6,) int angle values 0..1000 (1000 = open), ACTUATED order."""
    lo, hi = Q_RANGES.T
    return np.clip(np.round(1000.0 * (hi - np.asarray(hand_q, float)) / (hi - lo)), 0, 1000).astype(int)


def values_to_q(values: np.ndarray) -> np.ndarray:
    """(6,) angle values 0..1000, ACTUATED order -> (6,) rad."""
    lo, hi = Q_RANGES.T
    return hi - np.clip(np.asarray(values, float), 0, 1000) / 1000.0 * (hi - lo)


def to_register_order(actuated: np.ndarray) -> list[int]:
    """ACTUATED-order values -> the 6 register values (register i = ACTUATED[REGISTER_ORDER[i]])."""
    return [int(actuated[j]) for j in _REG]


def from_register_order(registers: list[int] | np.ndarray) -> np.ndarray:
    out = np.zeros(N_DOF)
    out[_REG] = np.asarray(registers, dtype=float)
    return out


def unpack_bytes(registers: list[int]) -> list[int]:
    """3 registers -> 6 bytes, DoF 2k in the low byte of register k (register order)."""
    return [b for r in registers for b in (r & 0xFF, (r >> 8) & 0xFF)]


def decode_errors(byte: int) -> tuple[str, ...]:
    return tuple(name for bit, name in enumerate(ERROR_BITS) if byte >> bit & 1) + (
        (f"unknown bits 0x{byte & ~0x1F:02X}",) if byte & ~0x1F else ())


def decode_status(byte: int) -> str:
    return STATUS_NAMES.get(byte, f"unknown ({byte})")


@dataclass(frozen=True)
class InspireConfig:
    port: str = "/dev/ttyUSB0"
    baudrate: int = 115200
    hand_id: int = 1  # Modbus slave id
    timeout_s: float = 0.05  # reply timeout per transaction
    speed: int = 1000  # SPEED_SET for all DoF, 0..1000 (1000 ~ full stroke in 0.8 s)
    force_threshold: int = 500  # FORCE_SET for all DoF, 0..1000: the stop-force threshold
    poll_hz: float = 40.0
    clear_errors_on_connect: bool = True
    max_consecutive_failures: int = 10  # then healthy=False until a transaction succeeds again

    def __post_init__(self) -> None:
        if not 1 <= self.hand_id <= 247:
            raise ValueError(f"hand_id must be a Modbus slave id 1..247, got {self.hand_id}")
        for name in ("speed", "force_threshold"):
            if not 0 <= getattr(self, name) <= 1000:
                raise ValueError(f"{name} must be in 0..1000, got {getattr(self, name)}")
        if not 0 < self.timeout_s <= 1.0:
            raise ValueError(f"timeout_s must be in (0, 1], got {self.timeout_s}")
        if not 1 <= self.poll_hz <= 500:
            raise ValueError(f"poll_hz must be in [1, 500], got {self.poll_hz}")
        if self.max_consecutive_failures < 1:
            raise ValueError("max_consecutive_failures must be >= 1")


@dataclass(frozen=True)
class HandComms:
    """Serial link counters, cumulative since connect."""

    transactions: int = 0
    ok: int = 0
    crc_errors: int = 0
    timeouts: int = 0
    exceptions: int = 0  # Modbus exception replies
    other_errors: int = 0
    consecutive_failures: int = 0
    cycles: int = 0
    overruns: int = 0  # cycles that took longer than 1 / poll_hz
    last_error: str = ""


@dataclass(frozen=True)
class HandReading:
    """The newest feedback; every per-DoF array is in ACTUATED order (thumb yaw, thumb pitch, index .. pinky)."""

    q: np.ndarray  # (6,) rad, from ANGLE_ACT
    dq: np.ndarray  # (6,) rad/s, finite difference of successive ANGLE_ACT reads (quantised: 1.5 mrad steps)
    angle_values: np.ndarray  # (6,) ANGLE_ACT raw 0..1000
    motor_values: np.ndarray  # (6,) FORCE_ACT, signed int16 (the calibration profiles' input)
    currents_ma: np.ndarray  # (6,) CURRENT [mA]
    errors: tuple[tuple[str, ...], ...]  # (6,) decoded ERROR bits per DoF; () = none
    status: tuple[str, ...]  # (6,) decoded STATUS per DoF
    timestamp_ns: int  # wall clock (the hand's clock; time.time_ns by default) when ANGLE_ACT / FORCE_ACT were read
    comms: HandComms
    healthy: bool
    reason: str = ""  # why not healthy

    @property
    def has_errors(self) -> bool:
        return any(self.errors)

    def error_summary(self) -> str:
        return ", ".join(f"{inspire_hand.ACTUATED[i]}: {'+'.join(e)}" for i, e in enumerate(self.errors) if e)


PortFactory = Callable[[InspireConfig], SerialLike]


def open_serial(config: InspireConfig) -> SerialLike:
    """The real port: 115200 8N1; a short read timeout, the Modbus client keeps its own deadline."""
    import serial

    return serial.Serial(config.port, config.baudrate, bytesize=8, parity="N", stopbits=1,
                         timeout=min(0.01, config.timeout_s), write_timeout=1.0)


class InspireHand:
    """The hand part: `set_target(hand_q)` / `read()`; see the module docstring for threads and timing.
    `clock`: the time source of the I/O thread's pacing and of the readings' timestamps (a FakeClock in tests)."""

    def __init__(self, config: InspireConfig | None = None, port_factory: PortFactory | None = None,
                 clock: Clock = SYSTEM_CLOCK) -> None:
        self.config = config or InspireConfig()
        self.clock = clock
        self._port_factory = port_factory or open_serial
        self._port: SerialLike | None = None
        self._client: ModbusClient | None = None
        self._lock = threading.Lock()  # guards _target/_pending and _reading; never held during serial I/O
        self._lifecycle = threading.Lock()
        self._target: list[int] | None = None  # register order, newest
        self._pending = False  # _target not yet written successfully
        self._reading: HandReading | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # Link counters: written by the I/O thread only (and connect, before it starts).
        self._consecutive_failures = self._internal_errors = self._cycles = self._overruns = 0
        self._last_error = ""

    # -- lifecycle --------------------------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def connect(self) -> None:
        """Open the port, set SPEED_SET / FORCE_SET (and clear errors), read once, start the I/O thread.

        Blocks for a few transactions; raises DriverError when the hand does not answer. Sends no ANGLE_SET:
        the hand stays where it is until the first `set_target`.
        """
        with self._lifecycle:
            if self.is_connected:
                return
            cfg = self.config
            try:
                self._port = self._port_factory(cfg)
            except Exception as e:
                raise DriverError(f"cannot open the hand's serial port {cfg.port!r}: {e}") from e
            self._client = ModbusClient(self._port, cfg.timeout_s)
            self._consecutive_failures = self._internal_errors = self._cycles = self._overruns = 0
            self._last_error = ""
            self._target, self._pending, self._reading = None, False, None
            try:
                c, hid = self._client, cfg.hand_id
                c.write_registers(hid, SPEED_SET, [cfg.speed] * N_DOF)
                c.write_registers(hid, FORCE_SET, [cfg.force_threshold] * N_DOF)
                if cfg.clear_errors_on_connect:
                    c.write_register(hid, CLEAR_ERROR, 1)
                extra = {k: self._read_block(k) for k in ("current", "error", "status")}
                self._reading = self._new_reading(*self._read_motion(), extra, None)
            except ModbusError as e:
                self._close_port()
                raise DriverError(f"Inspire hand id {cfg.hand_id} on {cfg.port!r} did not answer: {e}") from e
            stop = self._stop = threading.Event()
            self._thread = threading.Thread(target=self._io_loop, args=(stop,), name="inspire-io", daemon=True)
            self._thread.start()

    def disconnect(self) -> None:
        with self._lifecycle:
            self._stop.set()
            if self._thread is not None:
                self._thread.join(timeout=2.0)
                stuck = self._thread.is_alive()
                self._thread = None
                if stuck:
                    raise DriverError("Inspire I/O thread did not stop within 2 s")
            self._close_port()

    def __enter__(self) -> "InspireHand":
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    # -- the part API (thread-safe, non-blocking) --------------------------------------------------------------
    def set_target(self, hand_q: np.ndarray) -> np.ndarray:
        """Store the newest target (6,) rad, ACTUATED order; returns the angle values (ACTUATED order) to be sent.

        Out-of-range angles are clipped to the hand's range (value 0..1000); wrong shape or non-finite raise
        TargetError.
        """
        q = np.asarray(hand_q, dtype=float)
        if q.shape != (N_DOF,) or not np.all(np.isfinite(q)):
            raise TargetError(f"hand target must be 6 finite angles [rad] ({', '.join(inspire_hand.ACTUATED)}), "
                              f"got {q!r}")
        values = q_to_values(q)
        with self._lock:
            self._target = to_register_order(values)
            self._pending = True
        return values

    def read(self) -> HandReading:
        """The newest reading (raises DriverError before connect)."""
        with self._lock:
            r = self._reading
        if r is None:
            raise DriverError("Inspire hand is not connected")
        return r

    def health(self) -> str:
        """One line for the server status: 'ok', the comms problem, or the hand's error bits."""
        try:
            r = self.read()
        except DriverError as e:
            return str(e)
        c = r.comms
        link = f"{c.transactions} transactions, {c.crc_errors} crc, {c.timeouts} timeouts, {c.exceptions} exceptions"
        if not self.is_connected:
            return f"stopped ({link})"
        if not r.healthy:
            return f"unhealthy: {r.reason} ({link})"
        return f"errors: {r.error_summary()} ({link})" if r.has_errors else f"ok ({link})"

    # -- the I/O thread ---------------------------------------------------------------------------------------
    def _io_loop(self, stop: threading.Event) -> None:
        pacer = Pacer(self.config.poll_hz, self.clock, max_behind_periods=0.0)  # never burst to catch up
        slow = ("current", "error", "status")
        turn = 0
        while not stop.is_set():
            target = self._pending_target()
            if target is not None:
                self._attempt(lambda: self._write_target(target))
            motion = self._attempt(self._read_motion)
            block = self._attempt(lambda: self._read_block(slow[turn]))
            extra = {slow[turn]: block} if block is not None else {}
            turn = (turn + 1) % len(slow)
            self._cycles += 1
            with self._lock:
                prev = self._reading
                if motion is not None:
                    self._reading = self._new_reading(*motion, extra, prev)
                elif prev is not None:  # keep the last values (and their timestamp): only the counters move on
                    self._reading = replace(prev, comms=self._snapshot_comms(), **self._health())
            tick = pacer.wait(stop)
            if tick is not None and tick.resynced:  # the cycle overran its period: resynchronised
                self._overruns += 1

    def _attempt(self, transaction: Callable[[], T]) -> T | None:
        """Run one transaction; a failure is counted (never raised) and the caller retries next cycle."""
        try:
            result = transaction()
        except ModbusError as e:
            self._failed(e)
            return None
        except Exception as e:  # a bug must not kill the I/O thread: count it like a failed transaction
            log.exception("Inspire I/O transaction failed unexpectedly")
            self._internal_errors += 1
            self._failed(e)
            return None
        self._consecutive_failures = 0
        return result

    def _failed(self, e: Exception) -> None:
        self._consecutive_failures += 1
        self._last_error = f"{type(e).__name__}: {e}"
        if self._consecutive_failures == self.config.max_consecutive_failures:
            log.warning("Inspire hand unhealthy after %d failed transactions: %s", self._consecutive_failures,
                        self._last_error)

    def _pending_target(self) -> list[int] | None:
        with self._lock:
            return self._target if self._pending else None

    def _write_target(self, target: list[int]) -> None:
        self._client.write_registers(self.config.hand_id, ANGLE_SET, target)
        with self._lock:
            if self._target is target:  # a newer target arrived meanwhile: keep that one pending
                self._pending = False

    def _read_motion(self) -> tuple[list[int], list[int], int]:
        hid = self.config.hand_id
        angles = self._client.read_holding_registers(hid, ANGLE_ACT, N_DOF)
        t_ns = self.clock.time_ns()
        forces = self._client.read_holding_registers(hid, FORCE_ACT, N_DOF)
        return angles, forces, t_ns

    def _read_block(self, which: str) -> list[int]:
        hid = self.config.hand_id
        if which == "current":
            return self._client.read_holding_registers(hid, CURRENT, N_DOF)
        return unpack_bytes(self._client.read_holding_registers(hid, ERROR if which == "error" else STATUS, 3))

    def _new_reading(self, angles: list[int], forces: list[int], t_ns: int, extra: dict[str, list[int]],
                     prev: HandReading | None) -> HandReading:
        values = from_register_order(angles)
        q = values_to_q(values)
        dq = np.zeros(N_DOF)
        if prev is not None and t_ns > prev.timestamp_ns:
            dq = (q - prev.q) / ((t_ns - prev.timestamp_ns) * 1e-9)
        currents = prev.currents_ma if prev is not None else np.zeros(N_DOF)
        if "current" in extra:
            currents = from_register_order([to_int16(v) for v in extra["current"]])
        errors = prev.errors if prev is not None else ((),) * N_DOF
        if "error" in extra:
            errors = tuple(decode_errors(int(b)) for b in from_register_order(extra["error"]))
        status = prev.status if prev is not None else ("unknown",) * N_DOF
        if "status" in extra:
            status = tuple(decode_status(int(b)) for b in from_register_order(extra["status"]))
        motor = from_register_order([to_int16(v) for v in forces])
        return HandReading(q=q, dq=dq, angle_values=values, motor_values=motor, currents_ma=currents, errors=errors,
                           status=status, timestamp_ns=t_ns, comms=self._snapshot_comms(), **self._health())

    def _snapshot_comms(self) -> HandComms:
        s = self._client.stats
        return HandComms(transactions=s.transactions, ok=s.ok, crc_errors=s.crc_errors, timeouts=s.timeouts,
                         exceptions=s.exceptions, other_errors=s.other_errors + self._internal_errors,
                         consecutive_failures=self._consecutive_failures, cycles=self._cycles,
                         overruns=self._overruns, last_error=self._last_error)

    def _health(self) -> dict:
        n = self._consecutive_failures
        if n >= self.config.max_consecutive_failures:
            return {"healthy": False, "reason": f"{n} failed transactions in a row; last: {self._last_error}"}
        return {"healthy": True, "reason": ""}

    def _close_port(self) -> None:
        port, self._port, self._client = self._port, None, None
        close = getattr(port, "close", None)
        if close is not None:
            try:
                close()
            except Exception:
                log.exception("closing the hand's serial port failed")


__all__ = [
    "ANGLE_ACT", "ANGLE_SET", "CLEAR_ERROR", "CURRENT", "ERROR", "ERROR_BITS", "FORCE_ACT", "FORCE_SET",
    "HandComms", "HandReading", "InspireConfig", "InspireHand", "Q_RANGES", "SPEED_SET", "STATUS", "STATUS_NAMES",
    "decode_errors", "decode_status", "from_register_order", "q_to_values", "to_register_order", "unpack_bytes",
    "values_to_q",
]
