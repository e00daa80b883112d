"""Modbus RTU master over a serial port (RS485): framing, CRC, typed errors. No threads of its own.

Frames: slave id, function code, payload, CRC16 (poly 0xA001 reflected, init 0xFFFF, low byte first on the wire).
Functions: 0x03 read holding registers, 0x06 write single register, 0x10 write multiple registers. Register
values are 16-bit, big-endian on the wire; write accepts -32768..65535 (negative values as int16, e.g. the
Inspire hand's -1 "leave this DoF alone").

`ModbusClient` runs one transaction at a time (a lock), so several threads may share it; each transaction
flushes stale input first (a late reply to a timed-out request must not be taken for the next reply).
The port is anything with `read(n)`, `write(b)` and `reset_input_buffer()` (a `serial.Serial`); its `read`
must return within a short time (the port's own timeout, ~10 ms): the client loops until its own deadline.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

READ_HOLDING_REGISTERS = 0x03
WRITE_SINGLE_REGISTER = 0x06
WRITE_MULTIPLE_REGISTERS = 0x10
MAX_READ_REGISTERS = 125  # Modbus spec: 250 data bytes in a reply
MAX_WRITE_REGISTERS = 123  # Modbus spec: 246 data bytes in a request

EXCEPTION_NAMES = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "slave device failure",
    5: "acknowledge",
    6: "slave device busy",
    8: "memory parity error",
    10: "gateway path unavailable",
    11: "gateway target failed to respond",
}


class SerialLike(Protocol):
    def read(self, size: int = 1) -> bytes: ...

    def write(self, data: bytes) -> int | None: ...

    def reset_input_buffer(self) -> None: ...


class ModbusError(IOError):
    """A Modbus transaction failed (base of the specific errors)."""


class CrcError(ModbusError):
    """The reply's CRC does not match its content (line noise, a collision on the bus)."""


class ModbusTimeout(ModbusError):
    """No reply, or a short one, within the timeout."""


class ModbusException(ModbusError):
    """The device answered with a Modbus exception (function | 0x80, exception code)."""

    def __init__(self, function: int, code: int) -> None:
        self.function = function
        self.code = code
        super().__init__(f"device exception {code} ({EXCEPTION_NAMES.get(code, 'unknown')}) "
                         f"for function 0x{function:02X}")


def crc16(data: bytes) -> int:
    """Modbus CRC16 of `data` (send it low byte first)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def with_crc(frame: bytes) -> bytes:
    return frame + crc16(frame).to_bytes(2, "little")


def check_crc(frame: bytes) -> bool:
    return len(frame) >= 3 and crc16(frame[:-2]) == int.from_bytes(frame[-2:], "little")


def to_int16(value: int) -> int:
    """Unsigned register value 0..65535 -> signed int16."""
    return value - 0x10000 if value >= 0x8000 else value


def _u16(value: int) -> int:
    v = int(value)
    if not -0x8000 <= v <= 0xFFFF:
        raise ValueError(f"register value {value} does not fit 16 bits (-32768..65535)")
    return v & 0xFFFF


def _check_address(address: int, count: int, limit: int) -> None:
    if not 1 <= count <= limit:
        raise ValueError(f"register count {count} not in 1..{limit}")
    if not (0 <= address and address + count <= 0x10000):
        raise ValueError(f"register range {address}..{address + count - 1} outside 0..65535")


@dataclass
class ModbusStats:
    """Transaction counters (cumulative since the client was made)."""

    transactions: int = 0  # attempted
    ok: int = 0
    crc_errors: int = 0
    timeouts: int = 0
    exceptions: int = 0  # device exception replies
    other_errors: int = 0  # malformed replies, port errors


class ModbusClient:
    """Modbus RTU master on `port`; `timeout_s` bounds the wait for each reply [s]. Thread-safe."""

    def __init__(self, port: SerialLike, timeout_s: float = 0.05) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self.port = port
        self.timeout_s = timeout_s
        self.stats = ModbusStats()
        self._lock = threading.Lock()

    def read_holding_registers(self, slave: int, address: int, count: int) -> list[int]:
        """`count` registers from `address` (function 0x03), as unsigned 16-bit values."""
        _check_address(address, count, MAX_READ_REGISTERS)
        request = bytes([slave, READ_HOLDING_REGISTERS]) + address.to_bytes(2, "big") + count.to_bytes(2, "big")

        def check(reply: bytes) -> None:
            if reply[2] != 2 * count:
                raise ModbusError(f"reply byte count {reply[2]}, expected {2 * count}")

        data = self._transact(slave, READ_HOLDING_REGISTERS, request, 5 + 2 * count, check)[3:-2]
        return [int.from_bytes(data[i:i + 2], "big") for i in range(0, len(data), 2)]

    def write_register(self, slave: int, address: int, value: int) -> None:
        """One register (function 0x06); the device echoes the request."""
        _check_address(address, 1, 1)
        request = bytes([slave, WRITE_SINGLE_REGISTER]) + address.to_bytes(2, "big") + _u16(value).to_bytes(2, "big")

        def check(reply: bytes) -> None:
            if reply[:6] != request:
                raise ModbusError(f"write echo {reply[:6].hex()} differs from request {request.hex()}")

        self._transact(slave, WRITE_SINGLE_REGISTER, request, 8, check)

    def write_registers(self, slave: int, address: int, values: Sequence[int]) -> None:
        """Consecutive registers from `address` (function 0x10)."""
        n = len(values)
        _check_address(address, n, MAX_WRITE_REGISTERS)
        payload = b"".join(_u16(v).to_bytes(2, "big") for v in values)
        head = address.to_bytes(2, "big") + n.to_bytes(2, "big")
        request = bytes([slave, WRITE_MULTIPLE_REGISTERS]) + head + bytes([2 * n]) + payload

        def check(reply: bytes) -> None:
            if reply[2:6] != head:
                raise ModbusError(f"write reply {reply[2:6].hex()} differs from request {head.hex()}")

        self._transact(slave, WRITE_MULTIPLE_REGISTERS, request, 8, check)

    # -- internals --------------------------------------------------------------------------------------------
    def _transact(self, slave: int, function: int, request: bytes, reply_len: int,
                  check: Callable[[bytes], None]) -> bytes:
        """Send `request` (CRC added), return the CRC-checked reply of `reply_len` bytes after `check(reply)`."""
        with self._lock:
            self.stats.transactions += 1
            try:
                self.port.reset_input_buffer()
                self.port.write(with_crc(request))
                deadline = time.monotonic() + self.timeout_s
                # Every reply is at least 5 bytes, an exception reply exactly 5: read those, then the rest.
                head = self._read_exact(5, deadline)
                if head[0] != slave:
                    raise ModbusError(f"reply from slave {head[0]}, expected {slave}")
                if head[1] == function | 0x80:
                    if not check_crc(head):
                        raise CrcError(f"bad CRC in exception reply {head.hex()}")
                    raise ModbusException(function, head[2])
                if head[1] != function:
                    raise ModbusError(f"reply function 0x{head[1]:02X}, expected 0x{function:02X}")
                reply = head + self._read_exact(reply_len - 5, deadline)
                if not check_crc(reply):
                    raise CrcError(f"bad CRC in reply {reply.hex()}")
                check(reply)
            except ModbusError as e:
                raise self._count(e)
            except (OSError, ValueError) as e:  # the port failed (SerialException is an IOError)
                raise self._count(ModbusError(f"serial port error: {e!r}")) from e
            self.stats.ok += 1
            return reply

    def _read_exact(self, n: int, deadline: float) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.port.read(n - len(buf))
            if chunk:
                buf += chunk
            elif time.monotonic() >= deadline:
                what = "no reply" if not buf else f"short reply ({len(buf)} of {n} bytes: {buf.hex()})"
                raise ModbusTimeout(f"{what} within {self.timeout_s * 1e3:.0f} ms")
        return buf

    def _count(self, e: ModbusError) -> ModbusError:
        if isinstance(e, CrcError):
            self.stats.crc_errors += 1
        elif isinstance(e, ModbusTimeout):
            self.stats.timeouts += 1
        elif isinstance(e, ModbusException):
            self.stats.exceptions += 1
        else:
            self.stats.other_errors += 1
        return e


__all__ = [
    "CrcError", "MAX_READ_REGISTERS", "MAX_WRITE_REGISTERS", "ModbusClient", "ModbusError", "ModbusException",
    "ModbusStats", "ModbusTimeout", "SerialLike", "check_crc", "crc16", "to_int16", "with_crc",
]
