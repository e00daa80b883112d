"""The in-software link shaper (teleserver.faults.shaper) and the --inject syntax (teleserver.faults.spec).

The shaper runs on the wall clock (its scheduler thread): tests wait for deliveries instead of sleeping, and check
what holds however late the thread runs: nothing is delivered before its delay, order, counts (seeded: exact)."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import zenoh

from teleserver.faults.shaper import (STREAMS, LinkModel, LinkShaper, ShapedSample, ShapedSession, ShaperConfig,
                                      stream_of)
from teleserver.faults.spec import InjectSpecError, format_inject, parse_inject, parse_link
from teleproto.keys import Keys
from teleproto.messages import Heartbeat

pytestmark = pytest.mark.realtime


def wait_for(cond, timeout_s: float = 30.0, what: str = "condition"):
    from test_teleop_e2e import wait_for as wait

    return wait(cond, timeout_s, what)


def decisions(cfg: ShaperConfig, n: int = 2000, dt: float = 1 / 72) -> list[tuple[float, ...]]:
    m = LinkModel(cfg)
    return [tuple(t - k * dt for t in m.decide(k * dt)) for k in range(n)]


# ------------------------------------------------------------------------------------------------ LinkModel
def test_same_seed_same_decisions_other_seed_other_decisions():
    cfg = ShaperConfig(delay_ms=50, jitter_ms=20, loss=0.1, burst_len=4, burst_prob=0.02, duplicate=0.05,
                       reorder=0.05, seed=7)
    a, b = decisions(cfg), decisions(cfg)
    assert a == b
    c = decisions(ShaperConfig(**{**vars(cfg), "seed": 8}))
    assert [len(x) for x in a] != [len(x) for x in c]


def test_independent_loss_duplication_and_reordering_rates():
    n = 40_000
    d = decisions(ShaperConfig(loss=0.2, duplicate=0.05, reorder=0.03, delay_ms=1, seed=1), n)
    lost = sum(len(x) == 0 for x in d) / n
    dup = sum(len(x) == 2 for x in d) / n
    assert lost == pytest.approx(0.2, abs=0.01)
    assert dup == pytest.approx(0.8 * 0.05, abs=0.005)
    m = LinkModel(ShaperConfig(reorder=0.03, delay_ms=1, seed=1))
    for k in range(n):
        m.decide(k)
    assert m.reordered / n == pytest.approx(0.03, abs=0.004)


def test_gilbert_bursts_have_the_mean_length_and_the_entry_rate():
    n = 200_000
    d = decisions(ShaperConfig(burst_len=5, burst_prob=0.01, delay_ms=1, seed=3), n)
    lost = np.array([len(x) == 0 for x in d])
    edges = np.flatnonzero(np.diff(np.concatenate([[0], lost.astype(int), [0]])))
    lengths = edges[1::2] - edges[::2]
    assert lengths.mean() == pytest.approx(5, rel=0.1)
    assert len(lengths) / n == pytest.approx(0.01 * (1 - lost.mean()), rel=0.1)
    assert lengths.max() >= 15  # geometric lengths: long bursts happen


def test_delay_and_jitter_bounds_and_fifo_order():
    d = decisions(ShaperConfig(delay_ms=150, jitter_ms=40, seed=2), 5000)
    rel = np.array([x[0] for x in d])  # release time minus send time [s]
    sent = np.arange(5000) / 72
    assert rel.min() >= 0.110 - 1e-9 and rel.max() <= 0.190 + 1e-9  # FIFO only ever holds back within bounds
    assert np.all(np.diff(sent + rel) >= -1e-9)  # FIFO: jitter never reorders
    assert rel.std() > 0.015  # ... but it does jitter
    d2 = decisions(ShaperConfig(delay_ms=150, jitter_ms=40, fifo=False, seed=2), 5000)
    t2 = sent + np.array([x[0] for x in d2])
    assert (np.diff(t2) < 0).sum() > 100  # netem-like: jitter reorders


def test_reordered_messages_are_overtaken_and_duplicates_come_after_the_original():
    m = LinkModel(ShaperConfig(delay_ms=10, reorder=0.1, reorder_ms=30, duplicate=0.1, seed=4))
    out = [(k, t) for k in range(2000) for t in m.decide(k / 100)]
    order = [k for k, _ in sorted(out, key=lambda kt: kt[1])]
    inversions = sum(1 for a, b in zip(order, order[1:]) if b < a)
    assert inversions > 50
    by_msg: dict[int, list[float]] = {}
    for k, t in out:
        by_msg.setdefault(k, []).append(t)
    assert all(ts[1] >= ts[0] for ts in by_msg.values() if len(ts) == 2)


# ----------------------------------------------------------------------------------------------- LinkShaper
class FakeSample:
    def __init__(self, data: bytes, key: str = "tele/xarm7/operator/hand") -> None:
        self.payload = type("P", (), {"to_bytes": lambda _self: data})()
        self.key_expr = key
        self.kind = zenoh.SampleKind.PUT
        self.timestamp = None
        self.attachment = None


def test_shaper_delays_in_real_time_and_counts():
    sh = LinkShaper(ShaperConfig(delay_ms=50, jitter_ms=10, seed=1))
    got: list[tuple[float, bytes, str]] = []
    cb = sh.wrap_callback(lambda s: got.append((time.monotonic(), s.payload.to_bytes(), str(s.key_expr))))
    sent = []
    for k in range(40):
        sent.append(time.monotonic())
        cb(FakeSample(b"m%d" % k))
        time.sleep(0.005)
    wait_for(lambda: len(got) == 40, what="40 deliveries")
    sh.close()
    assert [g[1] for g in got] == [b"m%d" % k for k in range(40)]  # FIFO, nothing lost
    delays = np.array([g[0] for g in got]) - np.array(sent)
    # Never early: at least delay - jitter after its submission. (How late a loaded machine runs the scheduler
    # thread has no bound a test could rely on.)
    assert delays.min() >= 0.039
    c = sh.counters()
    assert c["submitted"] == c["passed"] == 40 and c["dropped"] == 0 and c["pending"] == 0
    assert c["delayed_max_ms"] >= 39
    assert got[0][2] == "tele/xarm7/operator/hand"


def test_wrapped_callback_gets_a_stand_in_sample_that_server_callbacks_accept():
    sh = LinkShaper(ShaperConfig(delay_ms=5))
    got: list[ShapedSample] = []
    cb = sh.wrap_callback(got.append)
    hb = Heartbeat(client_id="op-1", role="operator")
    cb(FakeSample(hb.encode(), "tele/xarm7/heartbeat/op-1"))
    wait_for(lambda: got, what="the delivery")
    sh.close()
    (s,) = got
    assert isinstance(s, ShapedSample)
    assert Heartbeat.decode(s.payload.to_bytes()) == hb
    assert str(s.key_expr) == "tele/xarm7/heartbeat/op-1" and s.kind == zenoh.SampleKind.PUT


def test_noop_config_delivers_inline_and_passes_the_original_sample():
    sh = LinkShaper(ShaperConfig())
    got = []
    s = FakeSample(b"x")
    sh.wrap_callback(got.append)(s)
    assert got == [s] and sh._thread is None
    sh.close()


def test_loss_duplication_through_put_and_a_failing_delivery_does_not_stop_the_link():
    sh = LinkShaper(ShaperConfig(delay_ms=1, loss=0.3, duplicate=0.2, seed=5))
    out: list[bytes] = []

    def put(p: bytes) -> None:
        if p == b"boom":
            raise RuntimeError("publisher gone")
        out.append(p)

    shaped = sh.wrap_put(put)
    shaped(b"boom")
    for k in range(500):
        shaped(b"%d" % k)
    wait_for(lambda: sh.counters()["pending"] == 0, what="every delivery made")
    c = sh.counters()
    sh.close()
    model = decisions(ShaperConfig(delay_ms=1, loss=0.3, duplicate=0.2, seed=5), 501)
    assert c["dropped"] == sum(len(x) == 0 for x in model)
    assert c["duplicated"] == sum(len(x) == 2 for x in model)
    assert c["passed"] == sum(len(x) for x in model)
    assert c["errors"] == (1 if model[0] else 0) * len(model[0])
    assert len(out) == c["passed"] - c["errors"]


def test_close_discards_pending_and_configure_switches_behaviour():
    sh = LinkShaper(ShaperConfig(delay_ms=60_000))  # a minute: close() certainly comes first, however slow the test
    got = []
    for k in range(10):
        sh.submit(lambda k=k: got.append(k))
    sh.close()  # joins the scheduler thread: nothing can be delivered after this
    assert got == [] and sh.counters()["dropped"] == 10 and sh.counters()["pending"] == 0
    sh.submit(lambda: got.append("after close"))
    assert got == [] and sh.counters()["submitted"] == 10
    sh2 = LinkShaper(ShaperConfig(loss=1.0))
    sh2.submit(lambda: got.append("lost"))
    sh2.configure(ShaperConfig())
    sh2.submit(lambda: got.append("passed"))
    assert got == ["passed"]
    sh2.close()


def test_wrap_query_drops_or_delays_the_query_object():
    class Query:
        pass

    got = []
    cfg = ShaperConfig(delay_ms=20, loss=0.5, duplicate=0.5, seed=9)
    sh = LinkShaper(cfg)
    wrapped = sh.wrap_query(got.append)
    qs = [Query() for _ in range(200)]
    for q in qs:
        wrapped(q)
    wait_for(lambda: sh.counters()["pending"] == 0, what="every delivery made")  # (lost ones are held 30 s)
    sh.close()
    kept = sum(1 for x in decisions(cfg, 200) if x)  # seeded: exactly the queries with at least one copy
    assert 50 < kept < 150 and len(got) == kept
    assert len({id(q) for q in got}) == len(got)  # a duplicated query is answered once


# ------------------------------------------------------------------------------------------- ShapedSession
def test_stream_names_of_protocol_keys():
    k = Keys("xarm7")
    served_hands = k.served(k.operator_hand_any)  # what the server subscribes
    assert stream_of(k.operator_hand("op-1"), "xarm7") == stream_of(served_hands, "xarm7") == "operator"
    assert stream_of(k.heartbeat("op-1"), "xarm7") == stream_of(k.heartbeat_any, "xarm7") == "heartbeat"
    assert stream_of(k.robot_state, "xarm7") == "state"
    assert stream_of(k.haptics, "xarm7") == "haptics"
    assert stream_of(k.setpoint, "xarm7") == "setpoint"
    assert stream_of(k.camera("front"), "xarm7") == stream_of(k.camera_any, "xarm7") == "camera"
    assert stream_of(k.control("op-1"), "xarm7") == stream_of(k.served(k.control_any), "xarm7") == "control"
    for unshaped in (k.status, k.liveliness_any, k.recorder("op-1"), k.policy_action("p"), "tele/other/operator/hand/x",
                     "tele/xarm7/operator/hand"):  # a version-1 key: not shaped (the server drops what comes there)
        assert stream_of(unshaped, "xarm7") is None
    assert set(STREAMS) == {"operator", "heartbeat", "state", "haptics", "setpoint", "camera", "control"}


def _session(port: int, listen: bool) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"] if listen else []))
    c.insert_json5("connect/endpoints", json.dumps([] if listen else [f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


def test_shaped_session_over_real_zenoh():
    from test_teleop_e2e import free_port

    port = free_port()
    keys = Keys()
    with _session(port, True) as a_raw, _session(port, False) as b_raw:
        a = ShapedSession(a_raw, {"heartbeat": ShaperConfig(delay_ms=80), "control": ShaperConfig(loss=1.0)})
        b = ShapedSession(b_raw, {"operator": ShaperConfig(delay_ms=60)})
        got_hb, got_hand, alive = [], [], []
        a.declare_subscriber(keys.heartbeat_any, lambda s: got_hb.append((time.monotonic(), s)))
        a.declare_subscriber(keys.operator_hand_any, lambda s: got_hand.append((time.monotonic(), s)))
        a.declare_queryable(keys.control_any, lambda q: q.reply(q.key_expr, b"ok"))
        a.liveliness().declare_subscriber(keys.liveliness_any, alive.append)
        hand_pub = b.declare_publisher(keys.operator_hand("op-1"))
        # Until a's declarations have reached b, b's messages would go nowhere: wait until they match.
        hb_probe = b_raw.declare_publisher(keys.heartbeat("op-1"))
        querier = b_raw.declare_querier(keys.control("op-1"))
        wait_for(lambda: hand_pub.matching_status.matching and hb_probe.matching_status.matching
                 and querier.matching_status.matching, what="b sees a's subscribers and queryable")
        hb_probe.undeclare()
        querier.undeclare()
        token = b.liveliness().declare_token(keys.liveliness("operator", "op-1"))
        t0 = time.monotonic()
        b.put(keys.heartbeat("op-1"), Heartbeat(client_id="op-1", role="operator").encode())
        hand_pub.put(b"hand")
        wait_for(lambda: got_hb and got_hand, what="both messages")
        # operator: shaped on b's publisher (60 ms); heartbeat: shaped on a's subscriber (80 ms).
        assert got_hand[0][0] - t0 >= 0.059 and got_hand[0][1].payload.to_bytes() == b"hand"
        assert got_hb[0][0] - t0 >= 0.079 and isinstance(got_hb[0][1], ShapedSample)
        assert str(got_hb[0][1].key_expr) == keys.heartbeat("op-1")
        wait_for(lambda: alive, what="liveliness passes through unshaped")
        t1 = time.monotonic()
        replies = list(b.get(keys.control("op-1"), timeout=0.5))  # a's queryable loses every query: Zenoh's timeout
        assert [r for r in replies if r.ok is not None] == []
        assert time.monotonic() - t1 >= 0.45
        assert a.counters()["faults.control.dropped"] == 1
        assert a.counters()["faults.heartbeat.passed"] == 1 and b.counters()["faults.operator.passed"] == 1
        token.undeclare()
        hand_pub.undeclare()
        for s in (a, b):
            for sh in s.shapers.values():
                sh.close()


def test_shaped_session_rejects_unknown_streams():
    with pytest.raises(ValueError, match="valid: operator"):
        ShapedSession(object(), {"operater": ShaperConfig()})


# --------------------------------------------------------------------------------------------------- spec
def test_parse_inject_examples():
    d = parse_inject("operator=150ms+-40ms,loss=5%")
    assert set(d) == {"operator"}
    o = d["operator"]
    assert (o.delay_ms, o.jitter_ms, o.loss) == (150, 40, 0.05)
    d = parse_inject("operator=50ms,dup=1%,reorder=2%,burst=5x1%; heartbeat=loss=0.1 ; state=0.2s±5ms,fifo=0")
    o = d["operator"]
    assert (o.delay_ms, o.duplicate, o.reorder, o.reorder_ms, o.burst_len, o.burst_prob) == (50, 0.01, 0.02, 20, 5,
                                                                                                0.01)
    assert d["heartbeat"].loss == 0.1 and d["heartbeat"].delay_ms == 0
    assert (d["state"].delay_ms, d["state"].jitter_ms, d["state"].fifo) == (200, 5, False)
    assert parse_inject("operator=reorder=5%@40ms,seed=42")["operator"].reorder_ms == 40
    assert parse_inject("operator=reorder=5%@40ms,seed=42")["operator"].seed == 42
    assert parse_inject("") == {} and parse_inject(" ; ") == {}
    assert parse_link("500us,loss=0%").delay_ms == 0.5


def test_parse_inject_seeds_differ_per_stream_and_follow_the_base_seed():
    a = parse_inject("operator=loss=5%; heartbeat=loss=5%")
    assert a["operator"].seed != a["heartbeat"].seed
    assert parse_inject("operator=loss=5%", seed=1)["operator"].seed != a["operator"].seed
    assert parse_inject("operator=loss=5%")["operator"] == a["operator"]


def test_format_inject_round_trips():
    d = parse_inject("operator=150ms+-40ms,loss=5%,burst=3x2%,dup=1%,reorder=2%@30ms,fifo=0; camera=10ms")
    assert parse_inject(format_inject(d)) == d


@pytest.mark.parametrize("spec, message", [
    ("oper=10ms", "valid streams: operator, heartbeat, state, haptics, setpoint, camera, control"),
    ("operator=10ms,los=5%", "valid keys: delay, jitter, loss, burst, dup, reorder, fifo, seed"),
    ("operator=10ms,loss=150%", "outside 0..100%"),
    ("operator=10ms,loss=5", "outside 0..100%"),
    ("operator=fast", "not a duration"),
    ("operator=10ms+-", "not a duration"),
    ("operator=10ms+-2ms+-3ms", "one DELAY"),
    ("operator=burst=5", "LENxPROB"),
    ("operator=burst=0.5x1%", "burst_len must be >= 1"),
    ("operator=fifo=yes", "must be 1"),
    ("operator=seed=x", "not an integer"),
    ("operator", "expected STREAM=ITEMS"),
    ("operator=1ms;operator=2ms", "given twice"),
    ("operator=1ms,,loss=1%", "empty item"),
])
def test_parse_inject_errors_are_clear(spec, message):
    with pytest.raises(InjectSpecError, match=message.replace("(", r"\(").replace(".", r"\.")):
        parse_inject(spec)


def test_config_validation():
    for bad in ({"loss": 1.5}, {"delay_ms": -1}, {"jitter_ms": float("nan")}, {"burst_prob": 0.1},
                {"duplicate": -0.1}):
        with pytest.raises(ValueError):
            ShaperConfig(**bad)


def test_concurrent_submitters_all_delivered_in_release_order():
    sh = LinkShaper(ShaperConfig(delay_ms=5, jitter_ms=4, seed=3))
    got: list[int] = []
    lock = threading.Lock()

    def worker(base: int) -> None:
        for k in range(200):
            sh.submit(lambda v=base + k: (lock.acquire(), got.append(v), lock.release()))

    ts = [threading.Thread(target=worker, args=(1000 * i,)) for i in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    wait_for(lambda: len(got) == 800, what="800 deliveries")
    sh.close()
    assert sorted(got) == sorted(1000 * i + k for i in range(4) for k in range(200))
    for i in range(4):  # FIFO per sender, whatever the interleaving
        mine = [v for v in got if v // 1000 == i]
        assert mine == sorted(mine)
