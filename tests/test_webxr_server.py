"""The WebXR shim's server and source over real TLS on loopback, with a Python WebSocket client in the page's
place: static files, the token, bad messages, replacement, latest-value camera, drops and stalls, clock offset.

The source's age rules (max_age_s, release_s) run on an injected monotonic clock that the tests move: what a
sample is at an age does not depend on when the test gets the CPU. The clock offset is checked against the bound
the measured round trip gives (half of it), not a fixed number of ms."""

from __future__ import annotations

import json
import math
import ssl
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus

import clients.sources.webxr as webxr_source
from clients.sources.webxr import WebXRSource, WebXRSourceConfig
from clients.webxr import synthetic
from clients.webxr.server import WebXRServerConfig
from clients.webxr.smoothing import SmoothingConfig
from wss_client import WSSClient

pytestmark = pytest.mark.realtime

WRIST = [0.02, 1.1, -0.35]
NO_SMOOTHING = SmoothingConfig(position_tau_s=0, rotation_tau_s=0, fingers_tau_s=0)


WAIT_S = 30.0  # generous: a loaded machine only makes a pass slower


def wait_for(cond, timeout_s: float = WAIT_S, what: str = "condition"):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if value := cond():
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


class SourceClock:
    """The WebXR source module's `time`, with a monotonic clock that moves only when the test moves it (the rest
    is the real `time`)."""

    def __init__(self) -> None:
        self.t = 1000.0

    def monotonic(self) -> float:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += seconds

    def __getattr__(self, name: str):
        return getattr(time, name)


@pytest.fixture
def clock(monkeypatch) -> SourceClock:
    c = SourceClock()
    monkeypatch.setattr(webxr_source, "time", c)
    return c


@pytest.fixture
def source(tmp_path, clock):
    s = WebXRSource(WebXRSourceConfig(server=WebXRServerConfig(port=0, cert_dir=str(tmp_path / "cert")),
                                      smoothing=NO_SMOOTHING, max_age_s=0.3, release_s=0.4))
    try:
        yield s
    finally:
        s.close()


def _tls(source) -> ssl.SSLContext:
    """Trust exactly the shim's self-signed certificate (and check it covers 127.0.0.1)."""
    return ssl.create_default_context(cafile=str(source.server.cert.cert))


def _ws(source, token: str | None = None):
    tok = source.server.token if token is None else token
    return WSSClient(f"wss://127.0.0.1:{source.server.port}/ws?token={tok}", _tls(source), open_timeout=WAIT_S)


def _frame(seq: int, t_ms: float | None = None, shape=None, position=WRIST, left=None) -> str:
    j = synthetic.hand_joints(shape or synthetic.open_hand(), position)
    left_input = None if left is None else {"kind": "hand", "joints": synthetic.hand_joints(
        left, [-0.25, 1.0, -0.3], left=True).reshape(-1).tolist()}
    return json.dumps({"v": 1, "type": "frame", "seq": seq, "t_ms": t_ms or time.time_ns() / 1e6,
                       "right": {"kind": "hand", "joints": j.reshape(-1).tolist()}, "left": left_input})


def test_serves_the_page_over_https_and_nothing_else(source):
    ctx = _tls(source)
    base = f"https://127.0.0.1:{source.server.port}"
    with urllib.request.urlopen(base + "/", context=ctx, timeout=WAIT_S) as r:
        assert r.status == 200 and "text/html" in r.headers["Content-Type"]
        assert b'<script type="module" src="app.js">' in r.read()
    for name in ("app.js", "frame.js", "sim-xr.js", "render.js", "link.js", "math3d.js"):
        with urllib.request.urlopen(f"{base}/{name}", context=ctx, timeout=WAIT_S) as r:
            assert r.headers["Content-Type"].startswith("text/javascript")  # ES modules need a JS MIME type
    for bad in ("/../../pyproject.toml", "/%2e%2e/%2e%2e/pyproject.toml", "/nothing.js", "/ws-not"):
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(base + bad, context=ctx, timeout=WAIT_S)
        assert e.value.code == 404, bad
    with pytest.raises(urllib.error.URLError, match="CERTIFICATE_VERIFY_FAILED"):  # not trusted: TLS refuses
        urllib.request.urlopen(base + "/", context=ssl.create_default_context(), timeout=WAIT_S)


def test_websocket_needs_the_token(source):
    with pytest.raises(InvalidStatus) as e:
        _ws(source, token="wrong")
    assert e.value.response.status_code == 403
    assert source.server.counters.get("refused.token") == 1
    assert source.stats.connects == 0


def test_frames_become_samples_and_bad_messages_are_counted_and_dropped(source):
    with _ws(source) as ws:
        wait_for(lambda: source.connected, what="connected")
        for bad in ("nonsense", json.dumps({"v": 9, "type": "frame"}), json.dumps({"v": 1, "type": "x"}),
                    _frame(1).replace('"joints": [', '"joints": [1, ', 1)):
            ws.send(bad)
        ws.send(b"\x00\x01")
        ws.send(_frame(2, shape=synthetic.fist()))
        s = wait_for(lambda: source.sample(0), what="a sample")
        c = source.server.counters.snapshot()
        assert c["rejected"] == 5 and c["rejected.NotJson"] == 1 and c["rejected.Version"] == 1
        assert c["rejected.BadType"] == 1 and c["rejected.BadShape"] == 1 and c["rejected.Binary"] == 1
        assert s.frame == "openxr" and not s.engaged  # nobody pinched yet
        np.testing.assert_allclose(s.wrist_position, WRIST, atol=1e-9)
        np.testing.assert_allclose(s.flexion, 1, atol=0.05)
        # The server talks back: status and pings arrive, the connection is still up.
        kinds = set()
        end = time.monotonic() + WAIT_S
        while {"status", "ping"} - kinds and time.monotonic() < end:
            kinds.add(json.loads(ws.recv(timeout=WAIT_S))["type"])
        assert {"status", "ping"} <= kinds


def test_left_pinch_engages_and_a_drop_disengages_then_silences(source, clock):
    with _ws(source) as ws:
        wait_for(lambda: source.connected, what="connected")
        seq = 0
        for left, seconds in ((synthetic.open_hand(), 0.2), (synthetic.pinch(), 0.9), (synthetic.open_hand(), 0.1)):
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                seq += 1
                ws.send(_frame(seq, left=left))
                time.sleep(1 / 72)
        assert wait_for(lambda: (s := source.sample(0)) is not None and s.engaged, what="engaged")
        ws.close()  # a clean close; an abrupt drop is the next test
    wait_for(lambda: not source.connected, what="disconnect seen")
    s = source.sample(0)
    assert s is not None and not s.engaged  # disengaged at once ...
    clock.advance(0.39)
    assert (s := source.sample(0)) is not None and not s.engaged  # ... for release_s ...
    clock.advance(0.02)
    assert source.sample(0) is None  # ... then silent


def test_abrupt_drop_and_stall(source, clock):
    ws = _ws(source)
    wait_for(lambda: source.connected, what="connected")
    ws.send(_frame(1))
    wait_for(lambda: source.sample(0), what="sample")
    ws.drop()  # the TCP connection dies under the WebSocket (no close frame)
    wait_for(lambda: not source.connected, timeout_s=2 * WAIT_S, what="drop seen")
    assert "dropped" in source.stats.last_disconnect or source.stats.last_disconnect.startswith("closed")
    # A stalled page (connected, no frames): fresh up to max_age_s, then not engaged, silent after release_s.
    with _ws(source) as ws2:
        wait_for(lambda: source.stats.connects == 2, what="reconnected")
        ws2.send(_frame(1))
        s = wait_for(lambda: source.sample(0), what="sample")
        clock.advance(0.3)
        assert source.sample(0) is s  # still fresh at max_age_s
        clock.advance(0.39)
        assert (late := source.sample(0)) is not None and not late.engaged
        clock.advance(0.02)
        assert source.sample(0) is None
    ws.close()  # the dead client's loop thread


def test_a_newer_page_replaces_the_older_one(source):
    old = _ws(source)
    wait_for(lambda: source.stats.connects == 1, what="first")
    with _ws(source):
        wait_for(lambda: source.stats.connects == 2, what="second")
        with pytest.raises(ConnectionClosed) as e:
            while True:
                old.recv(timeout=WAIT_S)
        assert e.value.rcvd.code == 4000
        assert source.connected  # the newer one drives
    old.close()


def test_camera_is_latest_value(source):
    with _ws(source) as ws:
        wait_for(lambda: source.connected, what="connected")
        newest = b"\xff\xd8" + (199).to_bytes(2, "big")
        for i in range(200):  # a burst far above the 12 Hz panel rate
            source.server.push_camera(b"\xff\xd8" + i.to_bytes(2, "big"))
        images = []
        end = time.monotonic() + 2 * WAIT_S  # (a queue of 200 at 12 Hz would bring the newest after ~17 s)
        while newest not in images and time.monotonic() < end:
            try:
                m = ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            if isinstance(m, bytes):
                images.append(m)
        assert images and images[-1] == newest  # the newest one
        assert len(images) <= 3  # not a queue of 200


def test_page_clock_offset_is_removed(source):
    """A headset clock 5 s ahead: once a ping is answered, sample timestamps are on this machine's clock, within
    half the ping's round trip (the bound the midpoint estimate gives, however slow the round trip was)."""
    skew_ms = 5000.0
    with _ws(source) as ws:
        while True:
            m = json.loads(ws.recv(timeout=WAIT_S))
            if m["type"] == "ping":
                ws.send(json.dumps({"v": 1, "type": "pong", "id": m["id"], "t_ms": time.time_ns() / 1e6 + skew_ms}))
                break
        wait_for(lambda: not math.isnan(source.server.clock.rtt_ms), what="the pong taken in")
        rtt_ms = source.server.clock.rtt_ms
        captured = time.time_ns() - 20_000_000  # the frame was captured 20 ms ago
        ws.send(_frame(1, t_ms=captured / 1e6 + skew_ms))
        s = wait_for(lambda: source.sample(0), what="sample")
        assert abs(s.t_ns - captured) <= (rtt_ms / 2 + 1) * 1e6, ((s.t_ns - captured) / 1e6, rtt_ms)
