"""A simulated Inspire RH56 on a pseudo-terminal: the real serial stack (pyserial, termios) on the driver's side.

The device thread reads the pty master, frames Modbus RTU requests (CRC-checked; a bad CRC or another slave id
is ignored, like a real slave), implements the register map of shared/reference/hardware.md and answers. Faults
for tests: `corrupt_replies` (that many replies get a wrong CRC), `silent` (no replies), `exception_code` (answer
every request with that Modbus exception), `stall_reply(address, seconds)` (the next reply to a request at that
address comes that much later: a hand busy for a moment, or a machine stalled under load). ANGLE_ACT follows
ANGLE_SET at once (-1 leaves a DoF alone); CLEAR_ERROR = 1 zeroes the error bytes. Every request is logged in
`requests` as (function, address, values).
"""

from __future__ import annotations

import os
import select
import threading
import tty

import serial

from teleserver.drivers import inspire as reg
from teleserver.drivers.modbus_rtu import check_crc, with_crc

READABLE = {
    reg.ANGLE_SET: 6, reg.FORCE_SET: 6, reg.SPEED_SET: 6, reg.ANGLE_ACT: 6, reg.FORCE_ACT: 6, reg.CURRENT: 6,
    reg.ERROR: 3, reg.STATUS: 3, reg.CLEAR_ERROR: 1,
}
WRITABLE = {reg.ANGLE_SET: 6, reg.FORCE_SET: 6, reg.SPEED_SET: 6, reg.CLEAR_ERROR: 1}


def _inside(table: dict[int, int], address: int, count: int) -> bool:
    return any(base <= address and address + count <= base + n for base, n in table.items())


class FakeInspireDevice:
    def __init__(self, hand_id: int = 1) -> None:
        self.hand_id = hand_id
        self.registers = [0] * 65536
        for i in range(6):
            self.registers[reg.ANGLE_SET + i] = self.registers[reg.ANGLE_ACT + i] = 1000  # open
        self.requests: list[tuple[int, int, list[int]]] = []
        self.corrupt_replies = 0
        self.silent = False
        self.exception_code = 0
        self._stall: tuple[int, float] | None = None  # (address, seconds): see stall_reply
        self.stalled_replies = 0  # replies sent late by stall_reply
        self.lock = threading.Lock()
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no line discipline: bytes pass unchanged
        self.port_path = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fake-inspire", daemon=True)
        self._thread.start()

    # -- test helpers (register order: pinky, ring, middle, index, thumb bend, thumb rotation) --------------------
    def open_port(self, config: object = None) -> serial.Serial:
        """A port factory for InspireHand: the real pyserial on the pty's slave side."""
        return serial.Serial(self.port_path, 115200, timeout=0.005)

    def block(self, address: int, n: int = 6) -> list[int]:
        with self.lock:
            return self.registers[address:address + n]

    def set_block(self, address: int, values: list[int]) -> None:
        with self.lock:
            for i, v in enumerate(values):
                self.registers[address + i] = int(v) & 0xFFFF

    def set_bytes(self, address: int, six: list[int]) -> None:
        """ERROR / STATUS: byte 2k in the low half of register k."""
        self.set_block(address, [six[2 * k] | six[2 * k + 1] << 8 for k in range(3)])

    def writes_to(self, address: int) -> list[list[int]]:
        with self.lock:
            return [v for fc, a, v in self.requests if fc in (0x06, 0x10) and a == address]

    def stall_reply(self, address: int, seconds: float) -> None:
        """The next reply to a request at `address` is sent `seconds` late (once; the request itself is applied
        at once, as a real hand applies a write before its answer is on the wire)."""
        with self.lock:
            self._stall = (address, seconds)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        os.close(self._master)
        os.close(self._slave)

    # -- the device -----------------------------------------------------------------------------------------------
    def _run(self) -> None:
        buf = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.01)
            if not ready:
                buf = b""  # a silent gap ends a frame (RTU framing)
                continue
            try:
                buf += os.read(self._master, 4096)
            except OSError:
                return
            while True:
                n = self._frame_length(buf)
                if n is None or len(buf) < n:
                    break
                frame, buf = buf[:n], buf[n:]
                if not check_crc(frame) or frame[0] != self.hand_id:
                    buf = b""  # garbage: resynchronise at the next gap
                    break
                reply = self._handle(frame)
                if reply is not None:
                    stall = self._take_stall(int.from_bytes(frame[2:4], "big"))
                    if stall:
                        self._stop.wait(stall)
                        with self.lock:
                            self.stalled_replies += 1
                    os.write(self._master, reply)

    def _take_stall(self, address: int) -> float:
        with self.lock:
            if self._stall is None or self._stall[0] != address:
                return 0.0
            seconds, self._stall = self._stall[1], None
            return seconds

    @staticmethod
    def _frame_length(buf: bytes) -> int | None:
        if len(buf) < 2:
            return None
        if buf[1] in (0x03, 0x06):
            return 8
        if buf[1] == 0x10:
            return 9 + buf[6] if len(buf) >= 7 else None
        return len(buf)  # unknown function: take it all (the CRC check then decides)

    def _handle(self, frame: bytes) -> bytes | None:
        fc = frame[1]
        address = int.from_bytes(frame[2:4], "big")
        with self.lock:
            if fc == 0x03:
                count = int.from_bytes(frame[4:6], "big")
                self.requests.append((fc, address, [count]))
            elif fc == 0x06:
                self.requests.append((fc, address, [int.from_bytes(frame[4:6], "big")]))
            else:
                count = int.from_bytes(frame[4:6], "big")
                data = frame[7:-2]
                values = [int.from_bytes(data[i:i + 2], "big") for i in range(0, 2 * count, 2)]
                self.requests.append((fc, address, values))
            if self.silent:
                return None
            reply = self._answer(fc, address, frame)
            if self.corrupt_replies > 0:
                self.corrupt_replies -= 1
                reply = reply[:-1] + bytes([reply[-1] ^ 0xFF])
            return reply

    def _answer(self, fc: int, address: int, frame: bytes) -> bytes:
        sid = bytes([self.hand_id])
        if self.exception_code:
            return with_crc(sid + bytes([fc | 0x80, self.exception_code]))
        if fc == 0x03:
            count = int.from_bytes(frame[4:6], "big")
            if not _inside(READABLE, address, count):
                return with_crc(sid + bytes([0x83, 2]))
            data = b"".join(v.to_bytes(2, "big") for v in self.registers[address:address + count])
            return with_crc(sid + bytes([0x03, len(data)]) + data)
        values = self.requests[-1][2]
        if not _inside(WRITABLE, address, len(values)):
            return with_crc(sid + bytes([fc | 0x80, 2]))
        for i, v in enumerate(values):
            a = address + i
            if a - reg.ANGLE_SET in range(6) and v == 0xFFFF:
                continue  # -1: leave this DoF alone
            self.registers[a] = v
            if a - reg.ANGLE_SET in range(6):
                self.registers[reg.ANGLE_ACT + a - reg.ANGLE_SET] = v
            if a == reg.CLEAR_ERROR and v == 1:
                for k in range(3):
                    self.registers[reg.ERROR + k] = 0
        return with_crc(frame[:6])
