"""Modbus RTU framing and the Inspire hand driver, against a simulated hand on a pseudo-terminal.

No test here bounds a wall-clock time: the client's reply timeout is checked on an injected clock, the hand's I/O
thread is observed through its cycle and failure counters, and "never blocks" is shown with a port held stuck.
"""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

from fakes import wait_until as _wait_until

import numpy as np
import pytest

from fakes.inspire_device import FakeInspireDevice
from teleserver.drivers import inspire as ih
from teleserver.drivers import modbus_rtu
from teleserver.drivers.base import DriverError, TargetError
from teleserver.drivers.modbus_rtu import (
    CrcError, ModbusClient, ModbusError, ModbusException, ModbusTimeout, crc16, to_int16, with_crc,
)


def wait_until(pred, timeout=30.0, what="condition"):
    _wait_until(pred, timeout, what)


class FakeClock:
    """time.monotonic for the Modbus client: moves only when the test (or a ScriptedPort read) moves it."""

    def __init__(self) -> None:
        self.t = 1000.0

    def monotonic(self) -> float:
        return self.t


class ScriptedPort:
    """An in-memory port: records writes, answers each with the next scripted reply (bytes or None = silence).
    With a FakeClock, an empty read advances it by 1 ms (a serial read's own short timeout) instead of sleeping."""

    def __init__(self, *replies, clock: FakeClock | None = None):
        self.replies = list(replies)
        self.written = []
        self.pending = b""
        self.flushes = 0
        self.clock = clock
        self.empty_reads = 0

    def write(self, data):
        self.written.append(bytes(data))
        reply = self.replies.pop(0) if self.replies else None
        self.pending += reply or b""

    def read(self, n):
        out, self.pending = self.pending[:n], self.pending[n:]
        if not out:
            self.empty_reads += 1
            if self.clock is not None:
                self.clock.t += 0.001
            else:
                time.sleep(0.001)
        return out

    def reset_input_buffer(self):
        self.flushes += 1
        self.pending = b""


# -- framing -----------------------------------------------------------------------------------------------------
def test_crc16_reference_vector():
    assert crc16(bytes.fromhex("01030000000A")) == 0xCDC5  # the spec's example: sent as C5 CD
    assert with_crc(bytes.fromhex("01030000000A"))[-2:] == bytes.fromhex("C5CD")


def test_request_frames_are_byte_exact():
    port = ScriptedPort(with_crc(bytes.fromhex("010304000AFFFB")),  # read reply: 10, -5
                        with_crc(bytes.fromhex("010603EC0001")),  # echo of the single write
                        with_crc(bytes.fromhex("011005CE0002")))  # write-multiple reply
    c = ModbusClient(port, timeout_s=0.05)
    assert c.read_holding_registers(1, 1546, 2) == [10, 0xFFFB]
    c.write_register(1, 1004, 1)
    c.write_registers(1, 1486, [-1, 1000])
    assert port.written == [
        with_crc(bytes.fromhex("010306 0A 0002".replace(" ", ""))),
        with_crc(bytes.fromhex("010603EC0001")),
        with_crc(bytes.fromhex("011005CE00020 4FFFF03E8".replace(" ", ""))),
    ]
    assert port.flushes == 3  # stale input dropped before every request
    assert to_int16(0xFFFB) == -5 and to_int16(0x7FFF) == 32767
    assert c.stats.ok == 3 and c.stats.transactions == 3


@pytest.mark.parametrize("reply, error, counter", [
    (with_crc(bytes.fromhex("018302")), ModbusException, "exceptions"),
    (bytes.fromhex("01030400010002") + b"\x00\x00", CrcError, "crc_errors"),
    (None, ModbusTimeout, "timeouts"),
    (with_crc(bytes.fromhex("0103"))[:3], ModbusTimeout, "timeouts"),  # short reply
    (with_crc(bytes.fromhex("020304"+"0001"+"0002")), ModbusError, "other_errors"),  # another slave
    (with_crc(bytes.fromhex("010302"+"0001"+"0002"))[:9], ModbusError, "other_errors"),  # wrong byte count
])
def test_bad_replies_raise_typed_errors_and_count(reply, error, counter, monkeypatch):
    clock = FakeClock()  # the client's deadline on an injected clock: 20 ms = 20 empty 1 ms reads, whatever the load
    monkeypatch.setattr(modbus_rtu, "time", SimpleNamespace(monotonic=clock.monotonic))
    port = ScriptedPort(reply, clock=clock)
    c = ModbusClient(port, timeout_s=0.02)
    with pytest.raises(error) as e:
        c.read_holding_registers(1, 1546, 2)
    assert port.empty_reads <= 21  # gave up at its deadline (a client without one would spin here for ever)
    assert clock.t - 1000.0 <= 0.021
    assert getattr(c.stats, counter) == 1 and c.stats.ok == 0
    if error is ModbusException:
        assert e.value.code == 2 and e.value.function == 0x03 and "illegal data address" in str(e.value)


def test_request_limits_are_checked_before_sending():
    port = ScriptedPort()
    c = ModbusClient(port)
    for bad in (lambda: c.read_holding_registers(1, 0, 126), lambda: c.read_holding_registers(1, 65535, 2),
                lambda: c.write_register(1, 0, 70000), lambda: c.write_registers(1, 0, [])):
        with pytest.raises(ValueError):
            bad()
    assert port.written == []


def test_one_transaction_at_a_time():
    class SlowPort(ScriptedPort):
        def __init__(self):
            super().__init__()
            self.active = 0
            self.overlap = False

        def write(self, data):
            self.active += 1
            self.overlap |= self.active > 1
            time.sleep(0.0005)
            self.active -= 1
            self.pending += with_crc(bytes.fromhex("0103020007"))

    port = SlowPort()
    c = ModbusClient(port)
    threads = [threading.Thread(target=lambda: [c.read_holding_registers(1, 0, 1) for _ in range(10)])
               for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not port.overlap and c.stats.ok == 40


# -- joint <-> register mapping ---------------------------------------------------------------------------------
def test_joint_value_mapping_and_register_order():
    q = np.array([0.0, 0.3, 1.47, 0.0, 0.735, 1.47])  # yaw open, pitch half, index closed, middle open, ring half..
    v = ih.q_to_values(q)
    np.testing.assert_array_equal(v, [1000, 500, 0, 1000, 500, 0])
    assert ih.to_register_order(v) == [0, 500, 1000, 0, 500, 1000]  # pinky, ring, middle, index, bend, rotation
    np.testing.assert_allclose(ih.values_to_q(ih.from_register_order([0, 500, 1000, 0, 500, 1000])), q)
    np.testing.assert_array_equal(ih.q_to_values(np.array([-1.0, 9, 9, -1, 2, 2])), [1000, 0, 0, 1000, 0, 0])
    assert ih.decode_errors(0b10101) == ("stall", "over-current", "communication")
    assert ih.decode_status(3) == "force reached" and ih.decode_status(4).startswith("unknown")


# -- the hand over a pseudo-terminal ------------------------------------------------------------------------------
@pytest.fixture
def device():
    d = FakeInspireDevice()
    yield d
    d.close()


LINK_TIMEOUT_S = 0.25  # the reply timeout: far above the fake's sub-millisecond answers, so that a process stalled
# by a loaded machine rarely times a transaction out; the tests that need failures make them (silent, stall_reply)


def make_hand(device, port_factory=None, **kw):
    kw.setdefault("timeout_s", LINK_TIMEOUT_S)
    cfg = ih.InspireConfig(port=device.port_path, poll_hz=200, **kw)
    return ih.InspireHand(cfg, port_factory=port_factory or device.open_port)


def failures(c: ih.HandComms) -> int:
    return c.crc_errors + c.timeouts + c.exceptions + c.other_errors


def quiet_window(hand, device, cycles: int = 20) -> int:
    """Wait for `cycles` I/O cycles in a row without a failed transaction and without an ANGLE_SET write; return
    the number of ANGLE_SET writes. A driver that rewrote an unchanged target would never give such a window
    (this times out); a failed transaction (a stalled machine) only makes it wait for the next window."""
    def window() -> bool:
        c0, n0 = hand.read().comms, len(device.writes_to(ih.ANGLE_SET))
        wait_until(lambda: hand.read().comms.cycles >= c0.cycles + cycles, what=f"{cycles} I/O cycles")
        return failures(hand.read().comms) == failures(c0) and len(device.writes_to(ih.ANGLE_SET)) == n0

    wait_until(window, what="a window of I/O cycles without failures and without an ANGLE_SET write")
    return len(device.writes_to(ih.ANGLE_SET))


@pytest.fixture
def hand(device):
    h = make_hand(device)
    h.connect()
    yield h
    h.disconnect()


def test_connect_configures_speed_force_and_clears_errors(device):
    device.set_bytes(ih.ERROR, [1, 0, 0, 0, 0, 0])
    with make_hand(device, speed=800, force_threshold=300) as h:
        assert device.writes_to(ih.SPEED_SET) == [[800] * 6]
        assert device.writes_to(ih.FORCE_SET) == [[300] * 6]
        assert device.writes_to(ih.CLEAR_ERROR) == [[1]]
        assert device.writes_to(ih.ANGLE_SET) == []  # the hand stays put until the first target
        assert not h.read().has_errors
        writes = [a for fc, a, _ in device.requests if fc != 0x03]
        assert writes[:3] == [ih.SPEED_SET, ih.FORCE_SET, ih.CLEAR_ERROR]


def test_target_lands_in_angle_set_pinky_first(hand, device):
    hand.set_target(np.array([0.0, 0.3, 1.47, 0.0, 0.735, 1.47]))
    wait_until(lambda: device.writes_to(ih.ANGLE_SET), what="ANGLE_SET write")
    assert device.block(ih.ANGLE_SET) == [0, 500, 1000, 0, 500, 1000]
    wait_until(lambda: abs(hand.read().q[2] - 1.47) < 1e-9, what="ANGLE_ACT read back")
    np.testing.assert_allclose(hand.read().q, [0.0, 0.3, 1.47, 0.0, 0.735, 1.47], atol=1e-12)
    # An unchanged target is not rewritten. (It is written again only when a write's answer did not come in
    # time, which a stalled machine can cause: see the next test. Each extra write needs a failed transaction.)
    n = quiet_window(hand, device)
    assert 1 <= n <= 1 + failures(hand.read().comms)
    assert all(w == [0, 500, 1000, 0, 500, 1000] for w in device.writes_to(ih.ANGLE_SET))


def test_a_write_answered_too_late_is_sent_again_then_not_rewritten(hand, device):
    """The hand applies the write, but its answer comes after the reply timeout (what a machine stalled under load
    does to the driver's I/O thread): the driver cannot know the write landed and sends it again on the next cycle
    (harmless: the same absolute target); once a write is answered, the target is not rewritten."""
    device.stall_reply(ih.ANGLE_SET, 2 * LINK_TIMEOUT_S)
    hand.set_target(np.full(6, 0.4))
    want = ih.to_register_order(ih.q_to_values(np.full(6, 0.4)))
    wait_until(lambda: len(device.writes_to(ih.ANGLE_SET)) >= 2, what="the write sent again")
    assert device.stalled_replies == 1 and hand.read().comms.timeouts >= 1
    n = quiet_window(hand, device)
    assert 2 <= n <= 1 + failures(hand.read().comms)
    assert all(w == want for w in device.writes_to(ih.ANGLE_SET)) and device.block(ih.ANGLE_SET) == want
    wait_until(lambda: hand.read().healthy, what="healthy after the late answer")


def test_readings_decode_signed_forces_currents_errors_status(hand, device):
    device.set_block(ih.FORCE_ACT, [11, 22, -33, 44, 300, -1])  # register order
    device.set_block(ih.CURRENT, [100, 200, 300, 400, 500, 600])
    device.set_bytes(ih.ERROR, [0, 0, 0, 0b101, 0, 0b10])  # index: stall + over-current; thumb yaw: over-temp
    device.set_bytes(ih.STATUS, [2, 2, 1, 6, 3, 7])
    wait_until(lambda: hand.read().errors[2] and hand.read().status[0] == "fault" and hand.read().currents_ma[0],
               what="error/status/current blocks")
    r = hand.read()
    np.testing.assert_array_equal(r.motor_values, [-1, 300, 44, -33, 22, 11])  # ACTUATED: yaw, pitch, index ..
    np.testing.assert_array_equal(r.currents_ma, [600, 500, 400, 300, 200, 100])
    assert r.errors[2] == ("stall", "over-current") and r.errors[0] == ("over-temperature",)
    assert r.errors[1] == r.errors[3] == r.errors[4] == r.errors[5] == ()
    assert r.status == ("fault", "force reached", "stall", "grasping", "at position", "at position")
    assert "index_proximal_joint: stall+over-current" in hand.health()
    assert r.healthy


def test_bad_crc_is_counted_and_the_driver_keeps_running(hand, device):
    before = hand.read().comms
    device.corrupt_replies = 3
    wait_until(lambda: hand.read().comms.crc_errors >= before.crc_errors + 3, what="crc errors")
    t = hand.read().timestamp_ns
    wait_until(lambda: hand.read().timestamp_ns > t, what="fresh readings after the bad replies")
    assert hand.read().healthy and hand.is_connected
    assert "CrcError" in hand.read().comms.last_error


def test_silence_makes_the_hand_unhealthy_then_recovers_and_retries_the_target(hand, device):
    device.silent = True
    wait_until(lambda: not hand.read().healthy, what="unhealthy")
    r = hand.read()
    assert r.comms.timeouts >= 10 and r.comms.consecutive_failures >= 10
    assert "ModbusTimeout" in r.reason and hand.health().startswith("unhealthy")
    hand.set_target(np.full(6, 0.2))  # never waits for the dead link (shown with a stuck port in the next test)
    n_writes = len(device.writes_to(ih.ANGLE_SET))
    device.silent = False
    wait_until(lambda: hand.read().healthy, what="healthy again")
    wait_until(lambda: device.block(ih.ANGLE_SET) == ih.to_register_order(ih.q_to_values(np.full(6, 0.2))),
               what="the pending target written after recovery")
    assert len(device.writes_to(ih.ANGLE_SET)) > n_writes  # retried: the silent attempts got no answer
    assert hand.is_connected


class StuckPort:
    """The device's port, with reads that block while `free` is clear: the I/O thread stuck inside a transaction
    for as long as the test wants (a hung USB adapter), independent of any timeout."""

    def __init__(self, port) -> None:
        self.port = port
        self.free = threading.Event()
        self.free.set()
        self.stuck = threading.Event()  # a read is blocked now

    def read(self, n: int = 1) -> bytes:
        if not self.free.is_set():
            self.stuck.set()
            self.free.wait()
        return self.port.read(n)

    def __getattr__(self, name: str):
        return getattr(self.port, name)


def test_set_target_and_read_never_wait_for_the_serial_port(device):
    ports: list[StuckPort] = []
    h = make_hand(device, port_factory=lambda cfg: ports.append(StuckPort(device.open_port())) or ports[-1])
    h.connect()
    port = ports[0]
    try:
        port.free.clear()
        wait_until(port.stuck.is_set, what="the I/O thread stuck in a read")
        calls = threading.Thread(target=lambda: (h.set_target(np.full(6, 0.3)), h.read(), h.health()), daemon=True)
        calls.start()
        calls.join(20.0)  # a generous bound: the port stays stuck until after the check
        assert not calls.is_alive(), "set_target / read / health waited for the stuck serial port"
        assert not port.free.is_set()  # (still stuck: they returned while the port was busy)
    finally:
        port.free.set()
    want = ih.to_register_order(ih.q_to_values(np.full(6, 0.3)))
    wait_until(lambda: device.block(ih.ANGLE_SET) == want, what="the target written once the port is free")
    h.disconnect()


def test_device_exceptions_are_counted(hand, device):
    device.exception_code = 4
    wait_until(lambda: hand.read().comms.exceptions >= 3, what="exceptions")
    device.exception_code = 0
    assert "slave device failure" in hand.read().comms.last_error


def test_bad_targets_raise_and_send_nothing(hand, device):
    for bad in (np.zeros(5), np.array([0, 0, np.nan, 0, 0, 0])):
        with pytest.raises(TargetError):
            hand.set_target(bad)
    c0 = hand.read().comms.cycles
    wait_until(lambda: hand.read().comms.cycles >= c0 + 3, what="three I/O cycles")  # each would have written it
    assert device.writes_to(ih.ANGLE_SET) == []


def test_connect_to_a_silent_hand_fails_clearly(device):
    device.silent = True
    h = make_hand(device)
    with pytest.raises(DriverError, match="did not answer"):
        h.connect()
    assert not h.is_connected
    with pytest.raises(DriverError):
        h.read()


def test_config_is_validated():
    for bad in (dict(hand_id=0), dict(speed=1001), dict(force_threshold=-1), dict(poll_hz=0), dict(timeout_s=0)):
        with pytest.raises(ValueError):
            ih.InspireConfig(**bad)
