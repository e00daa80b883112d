"""A latest-value slot in shared memory: one writer process, any number of readers, no lock, no thread.

The control process and the simulator process exchange their newest target, state and camera frames this way:
a reader never waits for the writer (a writer preempted half-way through a write cannot stall the 120 Hz tick, as a
lock held across processes could) and a reader that is late just gets the newest value.

Layout (little-endian) of a slot of capacity C bytes, in an anonymous memory file (`os.memfd_create`) handed to the
child as a file descriptor (nothing to name, nothing left behind when both processes are gone):

    offset 0:   u64 published version v (0: nothing written yet); the value lives in buffer v % 2
    buffer b:   u64 version at the start, u32 length, u32 reserved, C bytes of data, u64 version at the end

The writer fills the buffer that is *not* published (version v + 1), start stamp first, end stamp last, then
publishes v + 1. A reader reads v, copies buffer v % 2, and accepts the copy only if the end stamp and the start
stamp, read again after the copy, both equal v (two writes later the writer refills that very buffer, and its
first store is the new start stamp: a seqlock). A torn copy is
retried a few times, then the reader keeps what it had. x86-64 keeps stores in order; on weakly ordered CPUs the
stamps make a torn read unlikely but not impossible, which is why what travels here is validated again on read.
"""

from __future__ import annotations

import mmap
import os
import struct
import tempfile

_HEAD = struct.Struct("<Q")
_BUF_HEAD = struct.Struct("<QII")
_TAIL = struct.Struct("<Q")


class SlotError(RuntimeError):
    """A value does not fit the slot, or the memory file cannot be made or mapped."""


def _memory_file(size: int) -> int:
    """A file descriptor of `size` zeroed bytes in memory (memfd; a deleted temporary file where there is none)."""
    try:
        fd = os.memfd_create("teleserver-slot", os.MFD_CLOEXEC)  # type: ignore[attr-defined]
    except (AttributeError, OSError):
        tmp = tempfile.TemporaryFile()
        fd = os.dup(tmp.fileno())
        tmp.close()
    os.ftruncate(fd, size)
    return fd


class SharedSlot:
    """One latest-value slot of `capacity` bytes. Make it in the parent (`SharedSlot.create`), hand `fd` to the
    child (`subprocess.Popen(pass_fds=...)`), attach there with `SharedSlot.attach(fd, capacity)`.

    `write` must be called by one thread of one process only; `read` from anywhere. Both take microseconds."""

    RETRIES = 4

    def __init__(self, fd: int, capacity: int) -> None:
        if capacity <= 0:
            raise SlotError(f"capacity must be > 0 bytes, got {capacity}")
        self.fd = fd
        self.capacity = capacity
        self._buf_size = _BUF_HEAD.size + capacity + _TAIL.size
        self.size = _HEAD.size + 2 * self._buf_size
        try:
            self._map = mmap.mmap(fd, self.size)
        except (OSError, ValueError) as e:
            raise SlotError(f"cannot map the shared slot (fd {fd}, {self.size} bytes): {e}") from e
        self._version = 0  # the writer's last published version
        self._last: tuple[int, bytes] | None = None  # the reader's last good copy
        self.torn_reads = 0  # copies rejected (retried); for tests and the status

    @classmethod
    def create(cls, capacity: int) -> "SharedSlot":
        fd = _memory_file(_HEAD.size + 2 * (_BUF_HEAD.size + capacity + _TAIL.size))
        return cls(fd, capacity)

    @classmethod
    def attach(cls, fd: int, capacity: int) -> "SharedSlot":
        slot = cls(fd, capacity)
        slot._version = slot.version  # a writer that restarts on the same slot goes on numbering
        return slot

    def _offset(self, version: int) -> int:
        return _HEAD.size + (version % 2) * self._buf_size

    @property
    def version(self) -> int:
        """The published version (0: nothing written yet)."""
        return _HEAD.unpack_from(self._map, 0)[0]

    def write(self, data: bytes) -> int:
        """Publish `data` (at most `capacity` bytes); returns its version."""
        n = len(data)
        if n > self.capacity:
            raise SlotError(f"{n} bytes do not fit a slot of {self.capacity} bytes")
        v = self._version + 1
        off = self._offset(v)
        m = self._map
        _BUF_HEAD.pack_into(m, off, v, n, 0)
        m[off + _BUF_HEAD.size:off + _BUF_HEAD.size + n] = data
        _TAIL.pack_into(m, off + _BUF_HEAD.size + self.capacity, v)
        _HEAD.pack_into(m, 0, v)
        self._version = v
        return v

    def read(self) -> tuple[int, bytes] | None:
        """(version, data) of the newest value, or None if nothing was ever written. After torn copies on every
        retry (the writer lapping a stalled reader), the last good copy."""
        m = self._map
        for _ in range(self.RETRIES):
            v = _HEAD.unpack_from(m, 0)[0]
            if v == 0:
                return self._last
            if self._last is not None and self._last[0] == v:
                return self._last  # nothing new: no copy
            off = self._offset(v)
            start, n, _ = _BUF_HEAD.unpack_from(m, off)
            if start == v and n <= self.capacity:
                data = bytes(m[off + _BUF_HEAD.size:off + _BUF_HEAD.size + n])
                end = _TAIL.unpack_from(m, off + _BUF_HEAD.size + self.capacity)[0]
                again = _BUF_HEAD.unpack_from(m, off)[0]  # a write of v + 2 into this buffer starts with its stamp
                if end == v and again == v:
                    self._last = (v, data)
                    return self._last
            self.torn_reads += 1
        return self._last

    def close(self, close_fd: bool = True) -> None:
        try:
            self._map.close()
        except (BufferError, ValueError):
            pass
        if close_fd and self.fd >= 0:
            try:
                os.close(self.fd)
            except OSError:
                pass
            self.fd = -1


__all__ = ["SharedSlot", "SlotError"]
