"""teleclient's status line: the age of the last ServerStatus in every line, and a silent server's control state
shown as unknown rather than as current. Time comes from a fake clock (no sleeping, no wall clock), except in the
one end-to-end check, which waits on what teleclient prints."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from teleserver import timing

from clients.client import SILENT_PERIODS, ClientConfig, TeleClient, describe_control
from teleproto.keys import Keys
from teleproto.messages import ServerStatus


def status(source: str = "operator", holder: str | None = "operator-1", seq: int = 0) -> ServerStatus:
    return ServerStatus(source=source, holder=holder, rates_hz={}, latencies_ms={}, counters={}, message="", seq=seq)


class FakeClock(timing.FakeClock):
    """teleserver.timing.FakeClock at t seconds, with a settable `t` and calls giving seconds (the tests' view)."""

    def __init__(self, t: float = 100.0) -> None:
        super().__init__(start_ns=round(t * 1e9))

    @property
    def t(self) -> float:
        return self.monotonic_ns() / 1e9

    @t.setter
    def t(self, value: float) -> None:
        self.advance_ns(round(value * 1e9) - self.monotonic_ns())

    def __call__(self) -> float:
        return self.t


class FakeSample:
    """What the status callback reads of a zenoh.Sample: payload.to_bytes()."""

    def __init__(self, data: bytes) -> None:
        self.payload = self
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


def wait_for(cond, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


class NoHand:
    def sample(self, t: float):
        return None

    def close(self) -> None:
        pass


def test_a_fresh_status_is_shown_with_its_age():
    assert describe_control(status(), 10.0, 10.4) == "control=operator/operator-1 (status 0.4 s old)"
    assert describe_control(status("hold", None), 10.0, 10.0) == "control=hold/nobody (status 0.0 s old)"
    # up to SILENT_PERIODS periods (3 s at the server's default 1 Hz) it is still the server's current state
    assert describe_control(status(), 10.0, 13.0).startswith("control=operator/operator-1 (status 3.0 s old)")


def test_no_status_yet_claims_no_control_state():
    line = describe_control(None, 0.0, 50.0)
    assert line.startswith("control=?") and "no status" in line


def test_a_silent_server_is_said_so_and_its_last_state_is_not_presented_as_current():
    line = describe_control(status(), 10.0, 18.2)
    assert line.startswith("control=? (last known operator/operator-1)"), line
    assert "control=operator/" not in line
    assert "server silent for 8.2 s" in line
    assert f"{SILENT_PERIODS} status periods (3 s)" in line
    assert "holds the robot" in line


def test_the_silence_threshold_follows_the_status_period():
    assert describe_control(status(), 0.0, 0.3, period_s=0.1).startswith("control=operator/")
    assert describe_control(status(), 0.0, 0.31, period_s=0.1).startswith("control=? (last known")
    assert describe_control(status(), 0.0, 29.0, period_s=10.0).startswith("control=operator/")
    for bad in (0.0, 0.05, 11.0, float("nan")):
        with pytest.raises(ValueError, match="status_period_s"):
            ClientConfig(status_period_s=bad)


def test_the_client_stamps_statuses_on_its_clock_and_every_line_shows_the_age(capsys):
    clock = FakeClock(100.0)
    c = TeleClient(ClientConfig(), NoHand(), clock=clock)
    c._print(0.0, clock())
    assert "control=? (no status from the server yet)" in capsys.readouterr().out

    c._on_status(FakeSample(status(seq=1).encode()))
    clock.t += 0.4
    c._print(0.4, clock())
    assert " control=operator/operator-1 (status 0.4 s old) " in capsys.readouterr().out

    clock.t += 8.0  # the server died: no status for 8.4 s
    c._print(8.4, clock())
    out = capsys.readouterr().out
    assert " control=? (last known operator/operator-1) server silent for 8.4 s" in out, out
    assert "control=operator/" not in out

    c._on_status(FakeSample(status("hold", None, seq=2).encode()))  # back
    back = c.stats.status_rx
    assert back[0] == clock.t
    clock.t += 0.1
    c._print(8.5, clock())
    assert " control=hold/nobody (status 0.1 s old) " in capsys.readouterr().out

    c._on_status(FakeSample(b"\x93\x01\x02\x03"))  # undecodable: counted, the last good status and its time kept
    assert c.stats.rejected == 1 and c.stats.status_rx is back


@pytest.mark.realtime
def test_end_to_end_a_stopped_status_stream_turns_the_line_silent(capsys):
    """A real Zenoh session stands in for the server: statuses at 10 Hz, then none (the server died)."""
    from teleproto.session import client_default, open_session, server_default

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = open_session(server_default(port))
    keys = Keys()
    pub = server.declare_publisher(keys.status)
    publishing = threading.Event()
    publishing.set()
    done = threading.Event()

    def publish() -> None:
        seq = 0
        while not done.is_set():
            if publishing.is_set():
                pub.put(status(seq=seq).encode())
                seq += 1
            done.wait(0.1)

    pub_thread = threading.Thread(target=publish, daemon=True)
    pub_thread.start()
    c = TeleClient(ClientConfig(engage=False, print_hz=10, status_period_s=0.1, transport=client_default(port)),
                   NoHand())
    stop = threading.Event()
    th = threading.Thread(target=c.run, args=(stop,), daemon=True)
    th.start()
    out: list[str] = []

    def printed(text: str) -> bool:
        out.append(capsys.readouterr().out)
        return text in "".join(out)

    try:
        wait_for(lambda: printed("control=operator/operator-1 (status "), timeout_s=15, what=f"a fresh line {out}")
        publishing.clear()  # the server dies
        out.clear()
        wait_for(lambda: printed("control=? (last known operator/operator-1) server silent for"), timeout_s=10,
                 what=f"a silent line {out}")
    finally:
        stop.set()
        done.set()
        th.join(10)
        pub_thread.join(5)
        pub.undeclare()
        server.close()
    assert not th.is_alive()


def test_an_unanswered_control_request_does_not_stall_the_hand_stream():
    """A lossy link loses a control query's reply: the request waits out its timeout on a worker thread while the
    hands and heartbeats keep flowing (they used to stop for the 2 s timeout, and the server held on silence)."""
    from clients.sources.scripted import ScriptedConfig, ScriptedSource
    from teleproto.session import client_default, open_session, server_default

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = open_session(server_default(port))
    keys = Keys()
    hands: list[float] = []
    queries: list[float] = []
    held = []  # the queries, never answered (a reply lost on the way)
    sub = server.declare_subscriber(keys.operator_hand_any, lambda s: hands.append(time.monotonic()))
    qbl = server.declare_queryable(keys.control_any, lambda q: (queries.append(time.monotonic()), held.append(q)))
    c = TeleClient(ClientConfig(print_hz=0, transport=client_default(port)), ScriptedSource(ScriptedConfig()))
    stop = threading.Event()
    th = threading.Thread(target=c.run, args=(stop,), daemon=True)
    th.start()
    try:
        wait_for(lambda: queries, timeout_s=30, what="the engage query")
        t_query = queries[0]
        # Hands sent while that query waits for its answer (the client gives up after 2 s): 20 of them must come.
        wait_for(lambda: sum(t_query < t < t_query + 1.8 for t in hands) >= 20 or time.monotonic() > t_query + 1.8,
                 timeout_s=30, what="hands while the query is unanswered")
        assert sum(t_query < t < t_query + 1.8 for t in hands) >= 20, "the hand stream stalled behind the request"
        assert not c.engaged_control
    finally:
        stop.set()
        th.join(10)
        qbl.undeclare()
        sub.undeclare()
        server.close()
    assert not th.is_alive()
