"""Fault scenarios against the real server (real-time simulator, 120 Hz tick) with a moving operator.

Each `run_*` function builds its rig (`scenarios.harness`), injects its fault, checks the shared invariants
(tick rate, tracking, joint speeds, the safety filter's per-tick bound on every command the driver gets, no
exception in a Zenoh callback) and its own expectations, and returns `Metrics` (`.passed`, `.failures`).
`SCENARIOS` lists them by name: `benchmarks/faults.py` runs them all (or `--quick`) as a table,
`tests/test_faults_scenarios.py` runs those marked `suite` as tests.

    from scenarios.faults import SCENARIOS
    m = SCENARIOS["tcp + udp multilink, 20% loss on both from the start (lossy-link profile)"].run()
    print(m.passed, m.failures, m.notes)
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from clients.client import ClientConfig, TeleClient
from teleserver.control.arbitration import ArbiterConfig
from teleserver.faults import ProxyProcess
from teleserver.faults.garbage import claimed_id, extreme_hands, garbage, huge_seq, rejected_by
from scenarios.harness import (
    HOLD_SLACK_MS,
    TICK_HZ,
    FakeSample,
    Metrics,
    MovableSource,
    Rig,
    expect_hold,
    expect_resume,
    follow_move,
    free_port,
    lossy_link_client_config,
    lossy_link_server_config,
    measure_window,
    move_for,
    operator,
    rig,
    tcp_client_transport,
    udp_client_transport,
    udp_port,
    wait_driving,
    wait_for,
    wait_static,
)
from teleserver.faults.shaper import ShapedSession, ShaperConfig
from teleserver.faults.spec import parse_inject, parse_link
from teleproto.keys import Keys
from teleproto.messages import ControlRequest, Heartbeat, OperatorHand, ProtocolError, RecordRequest
from teleserver.recording.recorder import RecorderConfig
from teleproto.session import TransportConfig, client_default, open_session

LOSSY_START = "20%"  # the loss of the "from the start" links
DEFAULT_SILENCE_S = ArbiterConfig().silence_timeout_s  # the deployment's silence timeout (and freshness window)
# Scenarios that are not about the silence timeout run with 1 s, as the end-to-end tests do: this shared 2-core VM
# stalls whole processes (client and server alike) for 250-300 ms at times, which at 250 ms is a real silence and
# re-anchors the clutch. Those about silence (hand stream stops, partitions, cuts, loss bursts) keep the default.
STALL_TOLERANT_S = 1.0


def _counter(r: Rig, name: str) -> int:
    return int(r.server.status().counters.get(name, 0))


# ------------------------------------------------------------------------------------------ operator links
def run_operator_link(name: str, link: str, via: str = "shaper",
                      silence_timeout_s: float = STALL_TOLERANT_S, gaps_may_reanchor: bool = False) -> Metrics:
    """Delay / jitter / loss on the operator's link: via="shaper" shapes what the server receives of the
    client's hands and heartbeats (its link carries both: the server learns the link's delay from them together);
    via="udp" puts the UDP proxy process between the client and the server, both directions shaped (faults
    switched on once the session is up: a lost Zenoh declaration over UDP is never sent again). The silence
    timeout is 1 s unless given (this is about delay and loss, not about a stall of this machine). Through the
    shaper the hands' arrivals and the process's stalls are logged: a re-anchor is explained by a gap at the server
    longer than the window that a stall of the whole process covers (follow_move's stalls_may_reanchor; this VM
    stalled every process for 1021 ms once, under a training and two CPU burners), or with gaps_may_reanchor (loss
    bursts) by any such gap; any other re-anchor fails."""
    m = Metrics(name, notes=f"{via}: {link or 'clean'}")
    src = MovableSource()
    if via == "shaper":
        inject = {"operator": parse_link(link, "operator", seed=1),
                  "heartbeat": parse_link(link, "heartbeat", seed=2)} if link else None
        with rig(inject, silence_timeout_s=silence_timeout_s, log_hands=True) as r, \
                operator(client_default(r.port), src):
            follow_move(r, src, m, gaps_may_reanchor=gaps_may_reanchor, stalls_may_reanchor=True)
        return m
    with rig(None, silence_timeout_s=silence_timeout_s, udp=True) as r:
        assert r.udp_port is not None
        with ProxyProcess("udp", r.udp_port) as px, operator(udp_client_transport(px.port), src):
            if not wait_driving(r, m, 20, "the UDP client driving the twin"):
                return m
            if link:
                px.configure(up=link, down=link)
            follow_move(r, src, m)
            c = px.counters()
            m.notes += f" (proxy dropped {c['up']['dropped']} up / {c['down']['dropped']} down)"
    return m


def run_tcp_lossy_from_the_start(name: str = f"tcp {LOSSY_START} segment loss from the start, then healed "
                                             "(default link)",
                                 segloss: str = LOSSY_START, drive_within_s: float = 30.0,
                                 observe_s: float = 3.0) -> Metrics:
    """The link a user gets by default (`client_default`, `teleclient --connect tcp/HOST:7447`: Zenoh over TCP)
    on a network that loses `segloss` of the packets both ways from the very first one: the TCP proxy drops that
    share of the segments in the kernel (the client's SYN and every Zenoh handshake message, declaration, hand
    and reply included) and TCP retransmits them. Expected: the client drives within `drive_within_s`
    (hold_delay_ms: start -> driving); once the link heals, the same session tracks a move like a clean link
    (nothing the lossy start sent was lost for good: the UDP-only failure). Under the loss, TCP's head-of-line
    gaps are counted (notes), not judged: the lossy-link profile is the answer to them (the multilink row)."""
    m = Metrics(name, notes=f"tcp proxy: segloss={segloss} both ways from the start")
    src = MovableSource()
    with rig(None, log_hands=True, silence_timeout_s=STALL_TOLERANT_S) as r, \
            ProxyProcess("tcp", r.port, up=f"segloss={segloss}", down=f"segloss={segloss}") as px:
        t0 = time.monotonic()
        with operator(tcp_client_transport(px.port), src):
            if not wait_driving(r, m, drive_within_s, f"the client driving through {segloss} segment loss"):
                return m
            m.hold_delay_ms = (time.monotonic() - t0) * 1e3
            m.note(f"driving {m.hold_delay_ms / 1e3:.1f} s after start")
            n0 = len(r.hand_arrivals)
            move_for(src, observe_s)
            gaps = np.diff([t for t, _ in r.hand_arrivals[n0:]]) * 1e3
            window_ms = DEFAULT_SILENCE_S * 1e3  # what the deployed freshness window would make of them
            m.note(f"under the loss: {int((gaps > window_ms).sum())} hand gaps > {window_ms:.0f} ms in {observe_s:g} s "
                   f"(longest {gaps.max() if len(gaps) else math.nan:.0f} ms)")
            px.configure(up="segloss=0", down="segloss=0")
            # Healed is not clean at once: a segment lost just before keeps TCP in its retransmission back-off
            # (>= 200 ms, doubling), so the hands can stall again for a second or more. The move starts once a
            # whole second of hands has come without a gap of 100 ms (a loaded machine may take a while).
            def clean_second() -> bool:
                now = time.monotonic()
                recent = [t for t, _ in r.hand_arrivals[-400:] if t > now - 1.0]
                return len(recent) >= 30 and float(np.diff([now - 1.0, *recent, now]).max()) < 0.1
            try:
                wait_for(clean_second, timeout_s=60, what="a clean second of hands after healing", poll_s=0.05)
            except AssertionError as e:
                m.expect(False, str(e))
                return m
            follow_move(r, src, m)
            m.note(f"{px.counters()['accepted']} TCP connection(s) through the proxy")
    return m


def run_multilink_lossy_from_the_start(name: str = f"tcp + udp multilink, {LOSSY_START} loss on both from the start "
                                                   "(lossy-link profile)",
                                       loss: str = LOSSY_START, drive_within_s: float = 30.0,
                                       open_timeout_ms: int = 5000) -> Metrics:
    """What a user on a lossy network should run (docs/faults.md, "Lossy links"): the server and the client on
    the lossy-link `--zenoh-config` files (`lossy_link_server_config` / `lossy_link_client_config`): one Zenoh
    session over TCP and UDP, the hand stream best-effort on UDP. Both links lose `loss` both ways from the
    first packet (TCP proxy: kernel segment loss; UDP proxy: datagram loss). Expected: the client drives within
    `drive_within_s` (hold_delay_ms), its hands move to the UDP link, and it tracks a move under the loss like
    on a clean link (lost hands are just lost, as in the shaper's independent-loss rows). `open_timeout_ms`: the
    client's Zenoh open timeout (1000, the profile's former value, reproduces docs/faults.md's session that never
    carries a hand in about 1 run in 15 on a loaded machine)."""
    m = Metrics(name, notes=f"tcp segloss={loss} + udp loss={loss}, both ways, from the start")
    src = MovableSource()
    port, uport = free_port(), udp_port()
    with tempfile.TemporaryDirectory(prefix="lossy-link-") as tmp:
        server_file, client_file = Path(tmp, "server.json5"), Path(tmp, "client.json5")
        server_file.write_text(lossy_link_server_config(port, uport, host="127.0.0.1"))
        with rig(None, port=port, uport=uport, transport=TransportConfig(config_file=server_file),
                 silence_timeout_s=STALL_TOLERANT_S) as r, \
                ProxyProcess("tcp", port, up=f"segloss={loss}", down=f"segloss={loss}") as tp, \
                ProxyProcess("udp", uport, up=f"loss={loss}", down=f"loss={loss}") as up:
            client_file.write_text(lossy_link_client_config(f"127.0.0.1:{tp.port}", f"127.0.0.1:{up.port}",
                                                            open_timeout_ms=open_timeout_ms))
            t0 = time.monotonic()
            with operator(TransportConfig(config_file=client_file), src):
                if not wait_driving(r, m, drive_within_s, f"the client driving through {loss} loss"):
                    m.note(f"udp proxy {up.counters()}; tcp proxy {tp.counters()}")
                    return m
                m.hold_delay_ms = (time.monotonic() - t0) * 1e3
                sent0 = up.counters()["up"]["sent"]
                try:  # the hands take the UDP link once it is up (its handshake may lose datagrams too)
                    wait_for(lambda: up.counters()["up"]["sent"] - sent0 >= 50, timeout_s=drive_within_s,
                             what="the hand stream on the UDP link", poll_s=0.2)
                except AssertionError as e:
                    m.expect(False, str(e))
                    return m
                m.note(f"driving {m.hold_delay_ms / 1e3:.1f} s after start, hands on UDP after "
                       f"{time.monotonic() - t0:.1f} s")
                follow_move(r, src, m)
                c = up.counters()
                m.note(f"udp proxy dropped {c['up']['dropped']} of {c['up']['received']} datagrams up, "
                       f"{c['down']['dropped']} of {c['down']['received']} down; "
                       f"{tp.counters()['accepted']} TCP connection(s) through the proxy")
    return m


def run_udp_only_lossy_from_the_start(name: str = f"udp-only link, {LOSSY_START} loss from the start (unsupported)",
                                      drive_within_s: float = 45.0) -> Metrics:
    """Not a supported setup, kept to reproduce the finding in docs/faults.md: a client whose only link is
    Zenoh's UDP transport (`--connect udp/...`) behind 20 % datagram loss from its first datagram. Zenoh does not
    retransmit on UDP: a lost handshake datagram costs the 10 s open timeout, a lost declaration is lost for the
    session, and a lost control query / reply blocks TeleClient's loop for its 2 s timeout (no hands meanwhile)."""
    m = Metrics(name, notes="udp proxy: loss=20% both ways from the start")
    src = MovableSource()
    with rig(None, udp=True) as r:
        assert r.udp_port is not None
        with ProxyProcess("udp", r.udp_port, up="loss=20%", down="loss=20%") as px:
            t0 = time.monotonic()
            with operator(udp_client_transport(px.port), src):
                if not wait_driving(r, m, drive_within_s, "the client driving"):
                    return m
                m.hold_delay_ms = (time.monotonic() - t0) * 1e3
                m.note(f"driving {m.hold_delay_ms / 1e3:.1f} s after start")
                follow_move(r, src, m)
    return m


# ----------------------------------------------------------------------------------------------- the hand
def run_fast_hand(name: str = "fast fingers + 15 cm steps") -> Metrics:
    """The operator snaps the hand shut / open and jumps 15 cm (a tracking glitch): commands stay within the
    safety bound and no joint's measured speed exceeds its limit (fingers included: finding 3)."""
    m = Metrics(name, notes="clean link")
    src = MovableSource()
    with rig(None, silence_timeout_s=STALL_TOLERANT_S) as r, operator(client_default(r.port), src):
        if not wait_driving(r, m, 15):
            return m
        wait_static(r)
        t0, tick0 = time.monotonic(), r.server.tick
        for k in range(4):  # the stimulus: each step held 1.2 s
            src.flexion = np.ones(5) if k % 2 == 0 else np.zeros(5)
            src.position = src.position + np.array([0.0, 0.0, -0.15 if k % 2 == 0 else 0.15])
            time.sleep(1.2)
        measure_window(r, m, t0, tick0)
        m.expect(m.over_speed_rad_s == 0.0,
                 f"{m.over_speed_joint} exceeded its velocity limit by {m.over_speed_rad_s:.3f} rad/s")
    return m


def run_hand_stream_stops(name: str = "hand stream stops 1 s (heartbeats go on)") -> Metrics:
    """The hand stream stops while heartbeats go on (tracking lost): the set-point freezes once the newest hand
    is older than the silence timeout (hold_delay_ms: the last hand reaching the server -> frozen); when the
    hand comes back (elsewhere), following resumes by itself, re-anchored: no jump."""
    m = Metrics(name)
    src = MovableSource()
    with rig(None, log_hands=True) as r, operator(client_default(r.port), src):
        timeout = r.server.config.arbiter.silence_timeout_s
        if not wait_driving(r, m, 15):
            return m
        t0, tick0 = time.monotonic(), r.server.tick
        move_for(src, 0.6)
        src.silent = True
        try:
            wait_for(lambda: not r.following, timeout_s=3, what="the set-point to freeze", poll_s=0.002)
        except AssertionError as e:
            m.expect(False, str(e))
            return m
        t_frozen = time.monotonic()
        m.hold_delay_ms = (t_frozen - r.hand_arrivals[-1][0]) * 1e3
        m.expect(timeout * 1e3 - 20 <= m.hold_delay_ms,
                 f"froze {m.hold_delay_ms:.0f} ms after the last hand arrived (timeout {timeout * 1e3:.0f} ms)")
        m.expect_speed(m.hold_delay_ms <= timeout * 1e3 + HOLD_SLACK_MS,
                       f"froze {m.hold_delay_ms:.0f} ms after the last hand (> timeout + {HOLD_SLACK_MS:.0f} ms)")
        m.expect(r.server.arbiter.state[0] == "operator", "hand silence alone must not end control")
        frozen = r.rec.wait_setpoints_since(t_frozen, 6)[-1]
        src.position = src.position + np.array([0.1, 0.05, -0.05])  # the hand reappears elsewhere
        t_w = time.monotonic()
        sps = r.rec.wait_setpoints_since(t_w, int(0.5 * TICK_HZ))  # half a second of silence on the wire
        m.expect(np.ptp(np.array([s.q for s in sps]), axis=0).max() < 1e-9, "the set-point moved while silent")
        t_resume = time.monotonic()
        src.silent = False
        try:
            wait_for(lambda: r.following, timeout_s=3, what="following to resume")
        except AssertionError as e:
            m.expect(False, str(e))
            return m
        r.rec.wait_setpoints_since(time.monotonic(), 36)
        jump = max(np.linalg.norm(s.flange_position - frozen.flange_position) for s in r.rec.setpoints_since(t_resume))
        m.expect(jump < 1e-3, f"the set-point jumped {jump * 1e3:.2f} mm on resume")
        m.note(f"jump on resume {jump * 1e3:.3f} mm")
        follow_move(r, src, m, move_s=0.6)
        measure_window(r, m, t0, tick0)
    return m


# ------------------------------------------------------------------------------------- partitions / cuts
def run_partition(name: str = "partition 1 s (operator + heartbeat lost)", seconds: float = 1.0) -> Metrics:
    """Everything from the client is lost for `seconds` (operator and heartbeat streams at 100 % loss in the
    server's shaper; the Zenoh session itself stays up): hold within the silence timeout, frozen set-point;
    once the link heals the same operator gets control back by itself (a silence hold resumes), re-anchored:
    no jump, and it drives again."""
    m = Metrics(name)
    src = MovableSource()
    inject = {"operator": ShaperConfig(), "heartbeat": ShaperConfig()}
    with rig(inject) as r, operator(client_default(r.port), src):
        assert r.shaped is not None
        if not wait_driving(r, m, 15):
            return m
        t0, tick0 = time.monotonic(), r.server.tick
        move_for(src, 0.5)
        for s in ("operator", "heartbeat"):
            r.shaped.shapers[s].configure(ShaperConfig(loss=1.0))
        expect_hold(r, m, time.monotonic(), "silent")
        move_for(src, max(0.0, seconds - (0.0 if math.isnan(m.hold_delay_ms) else m.hold_delay_ms / 1e3)))
        held = r.rec.last_setpoint()
        for s in ("operator", "heartbeat"):
            r.shaped.shapers[s].configure(ShaperConfig())
        expect_resume(r, m, held, time.monotonic(), 3.0)
        follow_move(r, src, m, move_s=0.6)
        measure_window(r, m, t0, tick0)
    return m


def run_udp_partition(name: str = "udp blackhole 3 s (session lost)", seconds: float = 3.0) -> Metrics:
    """A real partition below Zenoh: the UDP proxy drops everything both ways for `seconds`, longer than the
    client's 2 s lease, so the session and the client's liveliness token are lost and come back. Expected: hold
    within the timeout, the client reconnects by itself and gets control back, no jump."""
    m = Metrics(name)
    src = MovableSource()
    with rig(None, udp=True) as r:
        assert r.udp_port is not None
        with ProxyProcess("udp", r.udp_port) as px, operator(udp_client_transport(px.port), src):
            if not wait_driving(r, m, 20, "the UDP client driving the twin"):
                return m
            t0, tick0 = time.monotonic(), r.server.tick
            move_for(src, 0.5)
            px.blackhole(True)
            expect_hold(r, m, time.monotonic(), "")
            move_for(src, max(0.0, seconds - (0.0 if math.isnan(m.hold_delay_ms) else m.hold_delay_ms / 1e3)))
            held = r.rec.last_setpoint()
            px.blackhole(False)
            expect_resume(r, m, held, time.monotonic(), 15.0)
            m.note(f"changes: {[c.reason for c in list(r.server.arbiter.changes)[-4:]]}")
            if m.passed:
                follow_move(r, src, m, move_s=0.6)
            measure_window(r, m, t0, tick0)
    return m


def run_tcp_cut(name: str = "tcp connection cut while driving", within_s: float = 10.0) -> Metrics:
    """The client's TCP link to the server is reset (TCP proxy `cut`: a route flap, a NAT timeout, Wi-Fi roaming).
    The server sees the liveliness token vanish at once and holds; Zenoh reconnects by itself (~3 s). Expected:
    the client gets control back once reconnected, without a jump, and drives again."""
    m = Metrics(name)
    src = MovableSource()
    with rig(None) as r, ProxyProcess("tcp", r.port) as px, operator(tcp_client_transport(px.port), src):
        if not wait_driving(r, m, 20, "the client driving through the proxy"):
            return m
        t0, tick0 = time.monotonic(), r.server.tick
        move_for(src, 0.5)
        px.cut_all()
        expect_hold(r, m, time.monotonic(), "")
        held = r.rec.last_setpoint()
        expect_resume(r, m, held, time.monotonic(), within_s)
        m.note(f"proxy accepted {px.counters()['accepted']} connections")
        if m.passed:
            follow_move(r, src, m, move_s=0.6)
        measure_window(r, m, t0, tick0)
    return m


# ------------------------------------------------------------------------------- duplicates / reordering
def run_dup_reorder(name: str = "dup 20% + reorder 20%@40ms", link: str = "20ms,dup=20%,reorder=20%@40ms") -> Metrics:
    """Duplicated and late (reordered) hand messages: the server applies a hand only if its seq is newer than
    every one that arrived before (the seqs the tick applied strictly increase), and counts each other arrival
    as stale."""
    m = Metrics(name, notes=f"shaper: {link}")
    src = MovableSource()
    inject = {"operator": parse_link(link, "operator", seed=5)}
    with rig(inject, log_hands=True, silence_timeout_s=STALL_TOLERANT_S) as r, operator(client_default(r.port), src):
        assert r.shaped is not None
        if not wait_driving(r, m, 15):
            return m
        mark = r.applied_mark()
        stale0 = _counter(r, "dropped.operator_hand.stale")
        n0 = len(r.hand_arrivals)
        follow_move(r, src, m)
        # Quiesce: no more hands, and wait until the shaper has delivered every one it holds.
        src.silent = True
        shaper = r.shaped.shapers["operator"]
        wait_for(lambda: shaper.counters()["pending"] == 0 and time.monotonic() - r.hand_arrivals[-1][0] > 0.15,
                 timeout_s=5, what="the shaped hand stream to drain")
        arrivals = [seq for _, seq in r.hand_arrivals]
        newest = max(arrivals[:n0], default=-1)
        expected_stale = 0
        for seq in arrivals[n0:]:
            expected_stale += seq <= newest
            newest = max(newest, seq)
        stale = _counter(r, "dropped.operator_hand.stale") - stale0
        accepted = r.applied_since(mark)
        sh = shaper.counters()
        inversions = sum(1 for a, b in zip(arrivals, arrivals[1:]) if b < a)
        m.expect(not r.applied_wrapped(), "core.applied_hands filled up: the window cannot be read")
        m.expect(len(accepted) > 20, f"only {len(accepted)} hands applied during the move")
        m.expect(all(b > a for a, b in zip(accepted, accepted[1:])), "an older hand was applied after a newer one")
        m.expect(sh["duplicated"] > 10 and inversions > 5, f"too few faults ({sh}, {inversions} inversions)")
        m.expect(abs(stale - expected_stale) <= 1,  # +-1: a hand in flight when the window opened
                 f"{stale} hands dropped as stale, {expected_stale} arrived no newer than one before them")
        m.note(f"{sh['duplicated']} duplicated, {sh['reordered']} held back, {inversions} arrived out of order, "
               f"{stale} dropped as stale, {len(accepted)} applied in order")
    return m


# ----------------------------------------------------------------------------------- garbage at the server
def run_garbage(name: str = "garbage at the live server", forged_seq_jump: int = 5000) -> Metrics:
    """Garbage on every input the server has (operator hand, heartbeats, control and recorder queries), valid
    hands at the domain's edges from a non-holder, then from the holder itself (seq `forged_seq_jump` ahead of
    the operator's), while the operator moves. Every bad message is rejected and counted, no callback raises,
    the tick goes on, every command the driver gets is finite, inside the joint limits and within the per-tick
    step bound, and the operator drives afterwards. Valid hands with seqs beyond 10**6 are left out unless
    forged_seq_jump is that large (the SequenceTracker finding)."""
    m = Metrics(name)
    rng = np.random.default_rng(7)
    src = MovableSource()
    with rig(None, silence_timeout_s=STALL_TOLERANT_S) as r, operator(client_default(r.port), src):
        if not wait_driving(r, m, 15):
            return m
        s, k = r.session, r.server.keys
        t0, tick0 = time.monotonic(), r.server.tick
        before = r.server.status().counters
        hands = garbage(rng, OperatorHand, 400)
        if forged_seq_jump <= 10**6:
            hands = [p for p in hands if not huge_seq(p)]
        beats = garbage(rng, Heartbeat, 80)
        controls = garbage(rng, ControlRequest, 24)
        records = garbage(rng, RecordRequest, 24)
        stop = threading.Event()
        mover = threading.Thread(target=lambda: [move_for(src, 0.2) for _ in iter(stop.is_set, True)], daemon=True)
        mover.start()
        block = zenoh.CongestionControl.BLOCK  # nothing dropped on the way: the server must count every one
        try:
            for i, p in enumerate(hands):  # ~250 bad messages/s on top of the operator's 72 Hz
                s.put(k.operator_hand(claimed_id(OperatorHand, p)), p, congestion_control=block)
                if i < len(beats):
                    s.put(k.heartbeat("fuzz-1"), beats[i], congestion_control=block)
                time.sleep(0.004)
            for p in controls:
                key = k.control(claimed_id(ControlRequest, p, "fuzz-control"))
                replies = [x for x in s.get(key, payload=p, timeout=2.0) if x.ok is not None]
                m.expect(len(replies) == 1, "a control request got no reply")
            for p in records:
                key = k.recorder(claimed_id(RecordRequest, p, "fuzz-record"))
                replies = [x for x in s.get(key, payload=p, timeout=2.0) if x.ok is not None]
                m.expect(len(replies) == 1, "a recorder request got no reply")
            bad_hands = rejected_by(OperatorHand, hands)
            bad_controls, bad_records = rejected_by(ControlRequest, controls), rejected_by(RecordRequest, records)

            def delta(c: dict[str, int], prefix: str) -> int:
                return sum(v for key, v in c.items() if key.startswith(prefix)) - sum(
                    v for key, v in before.items() if key.startswith(prefix))

            try:
                wait_for(lambda: delta(r.server.status().counters, "rejected.operator_hand.") >= bad_hands,
                         timeout_s=5, what="the bad hands counted", poll_s=0.05)
            except AssertionError:
                pass  # reported below
            c = r.server.status().counters
            m.expect(delta(c, "rejected.operator_hand.") == bad_hands,
                     f"rejected hands {delta(c, 'rejected.operator_hand.')} != {bad_hands} undecodable")
            bad_beats = delta(c, "rejected.heartbeat.") + delta(c, "rejected.identity.heartbeat")
            m.expect(bad_beats == len(beats),
                     f"rejected heartbeats {bad_beats} != {len(beats)} (bad, or good ones on another client's key)")
            m.expect(delta(c, "rejected.control.") == bad_controls, f"rejected control {delta(c, 'rejected.control.')}")
            m.expect(delta(c, "rejected.record.") == bad_records, f"rejected record {delta(c, 'rejected.record.')}")
            # The undecodable requests of each kind share one fallback id, 24 of them: inside the request
            # budget's burst of 40, so that every one reaches the decoder (the budget has its own tests).
            m.expect(delta(c, "refused.rate_limit.") == 0, f"{delta(c, 'refused.rate_limit.')} requests rate-limited")
            # Valid hands at the domain's edges: from a non-holder (ignored), then from the holder itself (applied:
            # the safety filter must keep every command safe).
            ignored0 = _counter(r, "ignored.operator_hand_not_holder")
            for p in extreme_hands(rng, "intruder", 60, 0):
                s.put(k.operator_hand("intruder"), p, congestion_control=block)
                time.sleep(0.004)
            last = r.last_seq("operator-1")
            m.expect(last is not None, "the server has no sequence state for operator-1")
            seq0 = (last or 0) + forged_seq_jump
            for p in extreme_hands(rng, "operator-1", 60, seq0):
                s.put(k.operator_hand("operator-1"), p, congestion_control=block)
                time.sleep(0.008)
            try:
                wait_for(lambda: _counter(r, "ignored.operator_hand_not_holder") > ignored0, timeout_s=3,
                         what="the intruder's hands ignored", poll_s=0.05)
            except AssertionError:
                m.expect(False, "the intruder's hands were not ignored")
        finally:
            stop.set()
            mover.join(2)
        c = r.server.status().counters
        m.expect(all(v == 0 for key, v in c.items() if key.startswith("errors.")), f"errors: {c}")
        m.expect(r.server.arbiter.state[:2] == ("operator", "operator-1"), f"control: {r.server.arbiter.state}")
        m.notes = f"{bad_hands}/{len(hands)} hands, {len(beats)} heartbeats, {bad_controls}/{len(controls)} control, " \
                  f"{bad_records}/{len(records)} recorder requests rejected; 120 valid extreme hands"
        measure_window(r, m, t0, tick0)
        # Afterwards the real operator drives again (its seq restarts below the forged ones: newer t_ns).
        follow_move(r, src, m, move_s=0.6)
    return m


# ----------------------------------------------------------------------------------- a second operator
def run_second_operator(name: str = "second operator publishing (not in control)", rate_hz: float = 72.0) -> Metrics:
    """Another headset publishes hands at `rate_hz` while operator-1 holds control (it asked, was refused, and
    keeps streaming, as TeleClient does). The holder must keep driving: tracking and re-anchoring as usual."""
    m = Metrics(name, notes=f"other client at {rate_hz:.0f} Hz")
    src, other = MovableSource(), MovableSource()
    with rig(None, silence_timeout_s=STALL_TOLERANT_S) as r, operator(client_default(r.port), src):
        if not wait_driving(r, m, 15, "operator-1 driving the twin"):
            return m
        with operator(client_default(r.port), other, client_id="operator-2", rate_hz=rate_hz):
            try:
                wait_for(lambda: _counter(r, "ignored.operator_hand_not_holder") > 20, timeout_s=10,
                         what="operator-2's hands arriving", poll_s=0.05)
            except AssertionError as e:
                m.expect(False, str(e))
            follow_move(r, src, m)
            c = r.server.status().counters
            m.note(f"{c.get('ignored.operator_hand_not_holder', 0)} of its hands ignored, "
                   f"{c.get('hand.superseded', 0)} hands superseded")
    return m


def run_client_id_flood(name: str = "flood: one hand from each of 3000 client ids", ids: int = 3000,
                        batch: int = 500) -> Metrics:
    """The issue's measurement: one valid hand from each of ~80 distinct client ids made `teleserver serve` exit
    (the status outgrew its 256-entry table). Here 3000 ids (plus a heartbeat and a liveliness token from each
    batch's first), as fast as Zenoh takes them, while operator-1 drives. The server must keep ticking, keep the
    holder in control and following, and publish statuses that decode, within their bounds."""
    m = Metrics(name, notes=f"{ids} client ids, in batches of {batch}")
    src = MovableSource()
    fields = dict(operator_id="", engaged=True, frame="openxr", wrist_position=[0.0, 1.1, -0.35],
                  wrist_quaternion=[0, 0, 0, 1], flexion=np.zeros(5), thumb_abduction=0.5)
    with rig(None, silence_timeout_s=STALL_TOLERANT_S) as r, operator(client_default(r.port), src):
        if not wait_driving(r, m, 15, "operator-1 driving the twin"):
            return m
        k = r.server.keys
        tokens = []
        try:
            for start in range(0, ids, batch):
                for i in range(start, min(ids, start + batch)):
                    cid = f"flood-{i}"
                    r.session.put(k.operator_hand(cid), OperatorHand(client_id=cid, **fields).encode())
                r.session.put(k.heartbeat(f"flood-{start}"),
                              Heartbeat(client_id=f"flood-{start}", role="operator").encode())
                tokens.append(r.session.liveliness().declare_token(k.liveliness("operator", f"flood-{start}")))
            wait_for(lambda: _counter(r, "received.operator_hand") >= ids // 2, timeout_s=60,
                     what="the flood reaching the server", poll_s=0.1)
            tick0 = r.server.tick
            wait_for(lambda: r.server.tick > tick0 + 120, timeout_s=30, what="the tick going on")
            st = r.server.status()
            m.expect(len(st.counters) <= 256 and len(st.latencies_ms) <= 256, "status tables within bounds")
            m.expect(type(st).decode(st.encode()).counters == st.counters, "the status encodes and decodes")
            m.expect(st.counters.get("peers.tracked", 0) <= r.server.config.peers.max_peers,
                     f"{st.counters.get('peers.tracked')} peers tracked")
            m.expect(r.server.arbiter.state[:2] == ("operator", "operator-1"),
                     f"operator-1 keeps control ({r.server.arbiter.state})")
            m.note(f"{st.counters.get('received.operator_hand', 0)} hands received, "
                   f"{st.counters.get('peers.evicted', 0)} peers evicted, {len(st.counters)} counters")
            follow_move(r, src, m)
        except AssertionError as e:
            m.expect(False, str(e))
        finally:
            for t in tokens:
                t.undeclare()
    return m


def run_interleaved_operator(name: str = "non-holder hand right after each holder hand") -> Metrics:
    """The worst case of a second headset streaming: each of the holder's hands is followed at once by a valid
    hand of another client (added to the server's hand callback right after it, as a 500 Hz stream often
    lands). The holder must keep driving."""
    m = Metrics(name)
    fields = dict(client_id="operator-2", operator_id="", engaged=True, frame="openxr",
                  wrist_position=[0.0, 1.1, -0.35], wrist_quaternion=[0, 0, 0, 1], flexion=np.zeros(5),
                  thumb_abduction=0.5)
    counter = iter(range(1, 10**9))

    def hook(on_hand: Callable[[Any], None]) -> Callable[[Any], None]:
        def interleaved(sample: Any) -> None:
            on_hand(sample)
            try:
                holder = OperatorHand.decode(sample.payload.to_bytes()).client_id == "operator-1"
            except ProtocolError:
                return
            if holder:
                key = Keys().operator_hand(fields["client_id"])  # on its own key, as operator-2 would send it
                on_hand(FakeSample(key, OperatorHand(**fields, seq=next(counter)).encode()))
        return interleaved

    src = MovableSource()
    with rig(None, hand_hook=hook, silence_timeout_s=STALL_TOLERANT_S) as r, operator(client_default(r.port), src):
        try:
            wait_for(lambda: r.server.arbiter.state[1] == "operator-1", timeout_s=15, what="operator-1 engaged")
        except AssertionError as e:
            m.expect(False, str(e))
            return m
        follow_move(r, src, m, drive_timeout_s=3.0)
        m.note(f"{_counter(r, 'ignored.operator_hand_not_holder')} non-holder hands ignored")
    return m


# ------------------------------------------------------------------------------------------------ restarts
def run_server_restart(name: str = "server restarts (same port)", down_s: float = 1.0) -> Metrics:
    """The server stops while the client runs and a new one starts on the same port `down_s` later: the
    client's Zenoh session reconnects by itself, the client sees the new server's status (no holder) and asks
    for control again, and drives the new twin (hold_delay_ms: new server up -> client driving again)."""
    m = Metrics(name)
    src = MovableSource()
    port = free_port()
    with operator(client_default(port), src):
        with rig(port=port, silence_timeout_s=STALL_TOLERANT_S) as r1:
            if not wait_driving(r1, m, 20, "the operator driving the first server"):
                return m
            move_for(src, 0.4)
        time.sleep(down_s)  # the outage itself
        with rig(port=port, silence_timeout_s=STALL_TOLERANT_S) as r2:
            t_up = time.monotonic()
            if not wait_driving(r2, m, 20, "the client driving the new server"):
                return m
            m.hold_delay_ms = (time.monotonic() - t_up) * 1e3
            m.note(f"client driving again {m.hold_delay_ms / 1e3:.1f} s after the new server came up")
            follow_move(r2, src, m, move_s=0.6)
    return m


def run_client_restart(name: str = "client restarts (same id)") -> Metrics:
    """The client stops (disengaging) and a new process-like client with the same id starts over at seq 0: the
    server detects the sender restart (newer t_ns, lower seq), accepts its hands, and it drives again: the first
    hand the tick applies after the restart has a seq far below the first client's last one."""
    m = Metrics(name)
    with rig(None, silence_timeout_s=STALL_TOLERANT_S) as r:
        src = MovableSource()
        with operator(client_default(r.port), src):
            if not wait_driving(r, m, 15, "the first client driving"):
                return m
            move_for(src, 0.6)
            first_last_seq = r.last_seq("operator-1")  # (the peer may be forgotten once it has left)
        try:
            wait_for(lambda: r.server.arbiter.state[1] is None and not r.following, timeout_s=5,
                     what="the first client's disengage")
        except AssertionError as e:
            m.expect(False, str(e))
            return m
        mark = r.applied_mark()
        src2 = MovableSource()
        src2.position = src.position.copy()
        with operator(client_default(r.port), src2):
            follow_move(r, src2, m, move_s=0.6, drive_timeout_s=15)
        applied = r.applied_since(mark)
        m.expect(not r.applied_wrapped(), "core.applied_hands filled up: the window cannot be read")
        m.expect(first_last_seq is not None and bool(applied) and applied[0] < 5 < first_last_seq,
                 f"first hand applied after the restart had seq {applied[:1]} (first client ended at {first_last_seq})")
        m.note(f"first client ended at seq {first_last_seq}; the new one's seq {applied[:1]} applied at once")
    return m


# -------------------------------------------------------------------------- recorder failure + viewer churn
CHURN_SCRIPT = textwrap.dedent(r"""
    import json, random, sys, time, zenoh
    port, n, seed = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    rng = random.Random(seed)
    got = 0
    for i in range(n):
        c = zenoh.Config()
        c.insert_json5("mode", '"peer"')
        c.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
        c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        c.insert_json5("scouting/multicast/enabled", "false")
        s = zenoh.open(c)
        def count(_):
            global got
            got += 1
        subs = [s.declare_subscriber("tele/xarm7/twin/setpoint", count),
                s.declare_subscriber("tele/xarm7/camera/*", count),
                s.declare_subscriber("tele/xarm7/robot/state", count)]
        time.sleep(rng.uniform(0.05, 0.3))
        if rng.random() < 0.5:
            for sub in subs:
                sub.undeclare()
        s.close()  # half of them leave without undeclaring
    print(json.dumps({"sessions": n, "samples": got}), flush=True)
""")


def run_recorder_failure_and_churn(name: str = "recorder ENOSPC + 10 viewer sessions churning",
                                   sessions: int = 10, tmp: Path | None = None) -> Metrics:
    """A recording that fails on a full disk (/dev/full) and viewers that come and go (short-lived Zenoh
    sessions in another process subscribing to set-points, cameras and states): the control loop keeps its
    rate and its tick lateness stays within the baseline's bounds; the operator drives throughout."""
    from teleserver.recording.client import request_record

    with tempfile.TemporaryDirectory(prefix="fault-churn-") as tmpdir:
        return _recorder_failure_and_churn(name, sessions, tmp or Path(tmpdir), request_record)


def _recorder_failure_and_churn(name: str, sessions: int, tmp: Path, request_record: Any) -> Metrics:
    m = Metrics(name)
    src = MovableSource()
    rec_cfg = RecorderConfig(directory=tmp, opener=lambda p: open("/dev/full", "wb"), chunk_size=4096)
    with rig(None, cameras=("front",), recorder=rec_cfg, silence_timeout_s=STALL_TOLERANT_S) as r, \
            operator(client_default(r.port), src):
        if not wait_driving(r, m, 15):
            return m
        t_base, tick_base = time.monotonic(), r.server.tick
        move_for(src, 1.5)
        base_rate = (r.server.tick - tick_base) / (time.monotonic() - t_base)
        base_late = np.percentile(r.server.tick_lateness_ms.values()[-(r.server.tick - tick_base):], 99)
        reply = request_record(r.session, r.server.keys, "viewer", "start")
        m.expect(reply is not None, "no reply to record start")
        proc = subprocess.Popen([sys.executable, "-c", CHURN_SCRIPT, str(r.port), str(sessions), "3"],
                                stdout=subprocess.PIPE, text=True)
        t0, tick0 = time.monotonic(), r.server.tick
        try:
            while proc.poll() is None and time.monotonic() - t0 < 60:
                move_for(src, 0.5)
            out = proc.communicate(timeout=30)[0]
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
        churn = r.server.tick - tick0
        late = r.server.tick_lateness_ms.values()[-churn:]
        p99, worst = float(np.percentile(late, 99)), float(late.max())
        recorder = r.server.recorder
        assert recorder is not None
        try:
            wait_for(lambda: not recorder.recording and recorder.errors >= 1, timeout_s=5,
                     what="the recording to fail")
        except AssertionError as e:
            m.expect(False, str(e))
        m.expect("No space left" in (recorder.last_error or ""), f"recorder: {recorder.last_error}")
        # A gross bound only: this VM stalls whole processes for 100-300 ms at times, so a p99 over a few seconds can
        # hold one stall; the benchmark reports the before / under-churn lateness (pass there: equal).
        m.expect(p99 <= max(3 * base_late, base_late + 250.0),
                 f"tick lateness p99 {p99:.1f} ms under churn vs {base_late:.1f} ms before")
        stats = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
        m.expect(stats.get("sessions") == sessions and stats.get("samples", 0) > 0, f"viewers: {stats}")
        m.notes = (f"tick {base_rate:.0f} Hz / lateness p99 {base_late:.1f} ms before; under churn p99 {p99:.1f} ms, "
                   f"max {worst:.1f} ms; viewers got {stats.get('samples', 0)} samples")
        measure_window(r, m, t0, tick0)
        follow_move(r, src, m, move_s=0.6)
    return m


# ---------------------------------------------------------------------------------- client-side --inject
def run_client_side_inject(name: str = "client-side inject (teleclient --inject)") -> Metrics:
    """`teleclient --inject` wiring: a TeleClient on a ShapedSession. Its hands reach the server ~100 ms late
    (the server's own one-way measurement), its control requests are delayed 200 ms, and it still engages and
    drives."""
    m = Metrics(name, notes="client: operator=100ms+-10ms,loss=5%; control=200ms; heartbeat=100ms")
    src = MovableSource()
    with rig(None, silence_timeout_s=STALL_TOLERANT_S) as r:
        shaped = ShapedSession(open_session(client_default(r.port)),
                               parse_inject("operator=100ms+-10ms,loss=5%; control=200ms; heartbeat=100ms"))
        try:
            c = TeleClient(ClientConfig(print_hz=0), src, session=shaped)
            stop = threading.Event()
            t = threading.Thread(target=c.run, args=(stop,), daemon=True)
            t.start()
            try:
                follow_move(r, src, m, move_s=0.6)
                t0 = time.monotonic()
                m.expect(c.request("hold") is not None, "no reply to a delayed hold request")
                waited = time.monotonic() - t0
                m.expect(waited >= 0.19, f"the control request took {waited * 1e3:.0f} ms (< the 200 ms delay)")
                one_way = r.server.status().latencies_ms.get("operator_one_way_p50", math.nan)
            finally:
                stop.set()
                t.join(5)
        finally:
            counters = shaped.counters()
            shaped.close()
    m.expect(90 <= one_way <= 150, f"operator one-way p50 {one_way:.0f} ms (expected ~100 ms)")
    m.expect(counters["faults.operator.dropped"] > 0 and counters["faults.control.passed"] >= 2,
             f"client shaper counters: {counters}")
    m.note(f"one-way p50 {one_way:.0f} ms")
    return m


# ------------------------------------------------------------------------------------------------ registry
@dataclass(frozen=True)
class Scenario:
    """name: the row of the report / the test id; run: the scenario; suite: a test in
    tests/test_faults_scenarios.py; report: a row of `benchmarks/faults.py`; quick: also in its `--quick` run."""

    name: str
    run: Callable[[], Metrics]
    suite: bool = False
    quick: bool = False
    report: bool = True


DELAYS = ("0ms", "50ms+-10ms", "150ms+-40ms", "300ms+-60ms")
LOSSES = {"0%": "", "5%": "loss=5%", "20%": "loss=20%"}
_QUICK_GRID = {("0ms", "0%"), ("300ms+-60ms", "20%"), ("150ms+-40ms", "5%")}
_SUITE_GRID = {("0ms", "0%"), ("50ms+-10ms", "5%"), ("150ms+-40ms", "20%"), ("300ms+-60ms", "5%")}


def link(delay: str, loss: str) -> str:
    return ",".join(p for p in (delay, loss) if p and p != "0ms")


def _named(fn: Callable[..., Metrics], name: str, *args: Any) -> Callable[[], Metrics]:
    return lambda: fn(name, *args)


def _registry() -> dict[str, Scenario]:
    out: list[Scenario] = []
    for d in DELAYS:
        for lname, loss in LOSSES.items():
            name = f"operator {d} loss {lname}"
            out.append(Scenario(name, _named(run_operator_link, name, link(d, loss), "shaper"),
                                suite=(d, lname) in _SUITE_GRID, quick=(d, lname) in _QUICK_GRID))
    for lname, loss in LOSSES.items():
        name = f"udp proxy 150ms+-40ms loss {lname} (both ways)"
        out.append(Scenario(name, _named(run_operator_link, name, link("150ms+-40ms", loss), "udp"),
                            suite=lname == "5%", quick=lname == "5%"))
    for name, lk in {"operator 50ms burst 5x1%": "50ms,burst=5x1%",
                     "operator 50ms burst 20x1%": "50ms,burst=20x1%"}.items():
        # Gilbert bursts of mean length 5 or 20 hands (72 Hz: 69 / 278 ms, geometric: some longer than the
        # 250 ms window): shorter gaps must leave no slip, longer ones may only re-anchor (follow_move).
        out.append(Scenario(name, _named(run_operator_link, name, lk, "shaper", DEFAULT_SILENCE_S, True),
                            quick="20x" in name))
    tcp_name = f"tcp {LOSSY_START} segment loss from the start, then healed (default link)"
    multi_name = f"tcp + udp multilink, {LOSSY_START} loss on both from the start (lossy-link profile)"
    out += [
        Scenario(tcp_name, _named(run_tcp_lossy_from_the_start, tcp_name), suite=True, quick=True),
        Scenario(multi_name, _named(run_multilink_lossy_from_the_start, multi_name), suite=True, quick=True),
        Scenario("dup 20% + reorder 20%@40ms", _named(run_dup_reorder, "dup 20% + reorder 20%@40ms"),
                 suite=True, quick=True),
        Scenario("fast fingers + 15 cm steps", _named(run_fast_hand, "fast fingers + 15 cm steps"),
                 suite=True, quick=True),
        Scenario("hand stream stops 1 s", _named(run_hand_stream_stops, "hand stream stops 1 s"),
                 suite=True, quick=True),
        Scenario("partition 1 s (shaper)", _named(run_partition, "partition 1 s (shaper)"), suite=True, quick=True),
        Scenario("udp blackhole 3 s", _named(run_udp_partition, "udp blackhole 3 s", 3.0), quick=True),
        Scenario("udp blackhole 12 s", _named(run_udp_partition, "udp blackhole 12 s", 12.0)),
        Scenario("tcp connection cut while driving", _named(run_tcp_cut, "tcp connection cut while driving"),
                 suite=True, quick=True),
        Scenario("garbage at the live server", _named(run_garbage, "garbage at the live server"),
                 suite=True, quick=True),
        Scenario("forged far-ahead seqs (10**12)", _named(run_garbage, "forged far-ahead seqs (10**12)", 10**12),
                 quick=True),
        Scenario("second operator at 72 Hz", _named(run_second_operator, "second operator at 72 Hz", 72.0),
                 suite=True, quick=True),
        Scenario("second operator at 500 Hz", _named(run_second_operator, "second operator at 500 Hz", 500.0),
                 quick=True),
        Scenario("flood: one hand from each of 3000 client ids", _named(run_client_id_flood,
                 "flood: one hand from each of 3000 client ids"), suite=True, quick=True),
        Scenario("non-holder hand right after each holder hand",
                 _named(run_interleaved_operator, "non-holder hand right after each holder hand"),
                 suite=True, quick=True),
        Scenario("server restarts (same port)", _named(run_server_restart, "server restarts (same port)"),
                 suite=True, quick=True),
        Scenario("client restarts (same id)", _named(run_client_restart, "client restarts (same id)"),
                 suite=True, quick=True),
        Scenario("recorder ENOSPC + 10 viewer sessions churning",
                 _named(run_recorder_failure_and_churn, "recorder ENOSPC + 10 viewer sessions churning", 10),
                 suite=True, report=False),
        Scenario("recorder ENOSPC + 20 viewer sessions churning",
                 _named(run_recorder_failure_and_churn, "recorder ENOSPC + 20 viewer sessions churning", 20),
                 quick=True),
        Scenario("client-side inject (teleclient --inject)",
                 _named(run_client_side_inject, "client-side inject (teleclient --inject)"), suite=True, quick=True),
    ]
    return {s.name: s for s in out}


SCENARIOS: dict[str, Scenario] = _registry()
SUITE: dict[str, Scenario] = {n: s for n, s in SCENARIOS.items() if s.suite}


def report_scenarios(quick: bool = False) -> list[Scenario]:
    """The report's rows, in order; quick=True: the grid's corners and one of each other scenario."""
    return [s for s in SCENARIOS.values() if s.report and (s.quick or not quick)]
