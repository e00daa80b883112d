"""The fault scenarios (scenarios/faults.py) as tests, and the decoder fuzzing.

The scenarios, their harness and the garbage generators live in the package (`scenarios.faults`,
`.harness`, `.garbage`) so that benchmarks/faults.py runs them from a plain install; this file only parametrizes
over `SUITE` (every scenario marked suite=True) and adds the tests that need pytest or hypothesis. Each scenario
waits on conditions with timeouts, never on a fixed sleep, so it passes on a loaded 2-core machine as it is.
"""

from __future__ import annotations

import math
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from teleserver.faults.garbage import CLASSES, NASTY, NASTY_FLOATS, OUT_OF_RANGE, VALID, pack
from scenarios.faults import SUITE
from teleproto.keys import Keys
from teleproto.messages import (
    MESSAGE_TYPES,
    CameraFrameMsg,
    ControlRequest,
    HapticCommand,
    Heartbeat,
    Message,
    OperatorHand,
    PolicyAction,
    ProtocolError,
    RobotStateMsg,
    TwinSetpoint,
    decode_any,
    message_class,
    peek_type,
)

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------------------ scenarios
@pytest.mark.realtime
@pytest.mark.parametrize("name", list(SUITE))
def test_fault_scenario(name):
    m = SUITE[name].run()
    # the failures and notes in full (pytest's repr of the Metrics cuts a long failure off mid-sentence)
    assert m.passed, "\n".join(["failures:", *m.failures, "notes:", str(m.notes), repr(m)])


def test_the_report_needs_neither_pytest_nor_the_tests():
    """benchmarks/faults.py imports the scenarios from the package: no pytest, nothing from tests/."""
    out = subprocess.run([sys.executable, "-X", "importtime", str(ROOT / "benchmarks" / "faults.py"), "--list"],
                         check=False, capture_output=True, text=True, timeout=120, cwd="/")
    assert out.returncode == 0, out.stderr[-2000:]
    assert "tcp + udp multilink" in out.stdout
    modules = {line.rsplit("|", 1)[-1].strip() for line in out.stderr.splitlines() if line.startswith("import time:")}
    assert "scenarios.faults" in modules
    assert not {m for m in modules if m.split(".")[0] in ("pytest", "_pytest", "hypothesis", "conftest")
                or m.startswith("test_")}, sorted(modules)


def test_tcp_proxy_segment_loss_is_lost_for_tcp_and_retransmitted():
    """`segloss=P`: the kernel drops P of the segments arriving at the proxy (a socket filter), so the sender's
    TCP retransmits them; the byte stream arrives whole and in order."""
    from teleserver.faults.tcp_proxy import TcpLink, TcpProxy, parse_tcp_link

    assert parse_tcp_link("segloss=20%") == TcpLink(segment_loss=0.2)
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    got = bytearray()

    def sink() -> None:
        c, _ = srv.accept()
        with c:
            while data := c.recv(65536):
                got.extend(data)

    t = threading.Thread(target=sink, daemon=True)
    t.start()
    with TcpProxy(srv.getsockname()[1], up=TcpLink(segment_loss=0.3)) as px:
        s = socket.create_connection(("127.0.0.1", px.port), timeout=10)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        payload = b"".join(struct.pack(">I", i) for i in range(400))
        for i in range(0, len(payload), 4):
            s.sendall(payload[i:i + 4])
            time.sleep(0.001)
        end = time.monotonic() + 20
        while len(got) < len(payload) and time.monotonic() < end:
            time.sleep(0.01)
        retrans = struct.unpack_from("I", s.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, 104), 100)[0]
        s.close()
    srv.close()
    assert bytes(got) == payload
    assert retrans > 0  # tcpi_total_retrans: the client's kernel resent what the filter dropped


# ------------------------------------------------------------------------------------------------ fuzzing
scalars = st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(),
                    st.text(max_size=70), st.binary(max_size=70), st.sampled_from(NASTY))
values = st.recursive(scalars, lambda ch: st.lists(ch, max_size=6) | st.dictionaries(st.text(max_size=8), ch,
                                                                                       max_size=5), max_leaves=25)


@st.composite
def mutated(draw: Any, cls: type[Message]) -> bytes:
    """A valid message's map with 1-3 mutations: a field replaced / removed / set to NaN, inf or a huge array,
    a wrong version or type tag, an extra field."""
    m = VALID[cls].to_wire()
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(sorted(m)))
        op = draw(st.sampled_from(["replace", "delete", "nonfinite", "range", "huge", "version", "type", "extra",
                                   "nested"]))
        flat = m.get(key)
        if isinstance(flat, list) and flat and isinstance(flat[0], list):
            flat = flat[0]
        if op in ("nonfinite", "range") and isinstance(flat, list) and flat:
            pool = NASTY_FLOATS if op == "nonfinite" else OUT_OF_RANGE
            flat[draw(st.integers(0, len(flat) - 1))] = draw(st.sampled_from(pool))
        elif op == "range" and isinstance(m.get(key), (int, float, str)) and not isinstance(m.get(key), bool):
            m[key] = draw(st.sampled_from(OUT_OF_RANGE + ["x" * 5000, "bad/name", "*"]))
        elif op == "replace":
            m[key] = draw(values)
        elif op == "delete":
            m.pop(key, None)
        elif op == "nonfinite":
            m[key] = draw(st.sampled_from(NASTY_FLOATS))
        elif op == "huge":
            m[key] = [draw(st.sampled_from([0.0, 1.0, math.nan]))] * draw(st.sampled_from([4096, 4097, 9000]))
        elif op == "version":
            m["v"] = draw(st.one_of(st.integers(-(2**63), 2**64 - 1), values))
        elif op == "type":
            m["type"] = draw(st.one_of(st.sampled_from(sorted(MESSAGE_TYPES)), st.text(max_size=20), values))
        elif op == "extra":
            m[draw(st.text(max_size=10))] = draw(values)
        else:  # a nested array where a flat one belongs (or deeper)
            m[key] = [m.get(key)] * draw(st.integers(1, 4))
    return pack(m)


def raw_payloads(cls: type[Message]) -> st.SearchStrategy[Any]:
    good = VALID[cls].encode()
    return st.one_of(
        st.binary(max_size=512),
        values.map(pack),
        mutated(cls), mutated(cls), mutated(cls), mutated(cls), mutated(cls),  # weighted: the interesting ones
        st.integers(0, len(good) - 1).map(lambda k: good[:k]),  # truncated
        st.binary(min_size=1, max_size=8).map(lambda b: good + b),  # trailing bytes
        st.integers(1, 20000).map(lambda d: b"\x91" * d + b"\xc0"),  # deep nesting
        st.just(b"\xc4\xff" + b"\x00" * 255),  # a bare bin
        st.just(b"\x81\xa1v\xd4\x01\x02"),  # an extension type
        st.just(b"\x81\xa1v\xa2\xff\xfe"),  # invalid UTF-8
        st.just(b"\x00" * (cls.MAX_BYTES + 1)),  # oversized
        st.sampled_from([None, 5, "text", 1.5, bytearray(b"\x80"), memoryview(good)]),  # not bytes at all
    )


def check_decoder(decode: Any, payload: Any, cls: type[Message] | None) -> None:
    """decode(payload) either raises a ProtocolError subclass or returns a valid message of `cls` that
    survives an encode / decode round trip. Anything else is a bug."""
    try:
        msg = decode(payload)
    except ProtocolError:
        return
    assert isinstance(msg, Message) and (cls is None or type(msg) is cls), msg
    again = type(msg).decode(msg.encode())
    assert pack(again.to_wire()) == pack(msg.to_wire())  # not ==: see the RobotStateMsg.__eq__ finding below


FUZZ = settings(max_examples=250, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.TYPE)
def test_fuzz_every_decoder_raises_only_protocol_errors(cls):
    keys = Keys()
    key = {OperatorHand: keys.operator_hand("op-1"), Heartbeat: keys.heartbeat("op-1"), TwinSetpoint: keys.setpoint,
           RobotStateMsg: keys.robot_state, HapticCommand: keys.haptics, CameraFrameMsg: keys.camera("front"),
           PolicyAction: keys.policy_action("op-1"), ControlRequest: keys.control("op-1")}.get(cls, cls.TYPE)

    @FUZZ
    @given(raw_payloads(cls))
    def run(payload: Any) -> None:
        check_decoder(cls.decode, payload, cls)
        check_decoder(lambda p: decode_any(key, p), payload, cls)
        check_decoder(lambda p: decode_any(None, p), payload, None)
        try:
            assert isinstance(peek_type(payload), str)
        except ProtocolError:
            pass

    run()


def test_robot_state_with_objects_compares_equal():
    m = VALID[RobotStateMsg]
    assert RobotStateMsg.decode(m.encode()) == m


@FUZZ
@given(st.text(max_size=80))
def test_fuzz_message_class_lookup(name):
    try:
        assert issubclass(message_class(name), Message)
    except ProtocolError:
        pass


def test_a_forged_far_ahead_seq_is_handled_without_an_exception():
    from teleproto.messages import UINT64_MAX, SequenceTracker

    t = SequenceTracker()
    assert t.observe(5, 1)
    assert t.observe(10**12, 2)  # raised MemoryError once
    assert t.observe(10**12 + 1, 3)
    assert t.observe(2, 4)  # the real sender again (newer t_ns): a restart
    assert t.observe(2**64 - 1, 5) and t.observe(3, 6) and t.observe(2**64 - 1, 7)
    assert t.lost <= UINT64_MAX  # the status' counters are uint64: a larger one makes ServerStatus unbuildable


def test_the_docs_lossy_link_profile_is_the_scenarios():
    """docs/faults.md's lossy-link files are what the scenario runs (a user copies them from there): the same lines,
    comments and indentation aside, with the docs' placeholders."""
    from scenarios.harness import lossy_link_client_config, lossy_link_server_config

    doc = (Path(__file__).resolve().parents[1] / "docs" / "faults.md").read_text()

    def block_after(marker: str) -> list[str]:
        lines = doc[doc.index(marker):].split("\n\n", 2)[1].splitlines()
        return [ln.strip() for ln in lines]

    def lines(config: str) -> list[str]:
        return [ln.strip() for ln in config.strip().splitlines() if not ln.strip().startswith("//")]

    assert block_after("Operator (`teleclient --zenoh-config client.json5`") == lines(
        lossy_link_client_config("SERVER:7447", "SERVER:7448"))
    assert block_after("`scenarios.harness.lossy_link_server_config`):") == lines(
        lossy_link_server_config(7447, 7448, host="0.0.0.0"))
