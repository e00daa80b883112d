"""The shared-memory latest-value slot (teleserver.ipc.slot): what one side writes the other reads, newest first, a
torn copy is never accepted, and it works across processes through an inherited file descriptor."""

import os
import struct
import subprocess
import sys
import textwrap

import pytest

from teleserver.ipc.slot import SharedSlot, SlotError


def test_write_then_read_newest_value_and_versions():
    s = SharedSlot.create(64)
    try:
        assert s.read() is None and s.version == 0
        assert s.write(b"one") == 1
        assert s.write(b"two!") == 2
        assert s.read() == (2, b"two!")
        assert s.read() == (2, b"two!")  # nothing new: the same copy
        assert s.write(b"") == 3 and s.read() == (3, b"")
        with pytest.raises(SlotError, match="do not fit"):
            s.write(b"x" * 65)
        assert s.read() == (3, b"")  # a refused write publishes nothing
    finally:
        s.close()


def test_a_reader_attached_later_sees_the_value_and_a_second_writer_goes_on_numbering():
    s = SharedSlot.create(16)
    try:
        s.write(b"a")
        s.write(b"b")
        other = SharedSlot.attach(os.dup(s.fd), 16)
        assert other.read() == (2, b"b")
        assert other.write(b"c") == 3  # a restarted writer on the same slot never reuses a version
        assert s.read() == (3, b"c")
        other.close()
    finally:
        s.close()


def _offset(slot: SharedSlot, version: int) -> int:
    return 8 + (version % 2) * (16 + slot.capacity + 8)


@pytest.mark.parametrize("tear", ["start_stamp", "end_stamp"])
def test_a_torn_copy_is_rejected_and_the_last_good_one_kept(tear):
    """A writer preempted half-way: the published buffer's stamps disagree with the version. The reader retries,
    counts the torn copies and returns what it had, never the half-written bytes."""
    s = SharedSlot.create(8)
    try:
        s.write(b"good")
        assert s.read() == (1, b"good")
        s.write(b"next")
        off = _offset(s, 2)
        if tear == "start_stamp":  # a write of version 4 has begun in this very buffer
            struct.pack_into("<Q", s._map, off, 4)
        else:  # the data is being copied: the end stamp is still the old one
            struct.pack_into("<Q", s._map, off + 16 + s.capacity, 0)
        s._map[off + 16:off + 20] = b"HALF"
        assert s.read() == (1, b"good")
        assert s.torn_reads == SharedSlot.RETRIES
        s.write(b"done")  # the next whole write is read again
        assert s.read() == (3, b"done")
    finally:
        s.close()


def test_bad_capacity_and_bad_descriptor_are_clear_errors():
    with pytest.raises(SlotError, match="capacity"):
        SharedSlot.create(0)
    r, w = os.pipe()
    try:
        with pytest.raises(SlotError, match="cannot map"):
            SharedSlot.attach(r, 64)
    finally:
        os.close(r)
        os.close(w)


def test_across_processes_every_read_is_a_whole_value():
    """A child writes 20 000 values as fast as it can, each a version-tagged pattern; this side reads all the
    while: every value it accepts is whole (its bytes all agree with its tag) and versions never go back."""
    s = SharedSlot.create(4096)
    child = textwrap.dedent(f"""
        import sys
        from teleserver.ipc.slot import SharedSlot
        s = SharedSlot.attach({s.fd}, 4096)
        for i in range(1, 20001):
            s.write(bytes([i % 251]) * (1000 + i % 3000))
        print("done", flush=True)
    """)
    try:
        proc = subprocess.Popen([sys.executable, "-c", child], pass_fds=[s.fd], stdout=subprocess.PIPE, text=True)
        last, seen = 0, 0
        while True:
            running = proc.poll() is None
            got = s.read()  # after the poll: once the child has exited, this read sees its last write
            if got is not None:
                v, data = got
                assert v >= last
                if v != last:
                    seen += 1
                    assert len(data) == 1000 + v % 3000 and data == bytes([v % 251]) * len(data), v
                last = v
            if not running:
                break
        assert proc.wait(60) == 0 and proc.stdout.read().strip() == "done"
        assert last == 20000 and seen >= 2
    finally:
        s.close()
