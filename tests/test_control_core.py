"""The control core's behaviour in lockstep: the test owns every clock (the server's and each operator's), so
follow, hold on silence, take-over, handover, reset and the network faults are exact, on any machine and load."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from core_rig import KEYS, MS, Operator, Rig, chunk, flange

from teleserver.control.arbitration import ArbiterConfig
from teleserver.control.core import CoreConfig
from teleserver.control.peers import ClockOffset, PeerTableConfig
from teleserver.control.policy_source import PolicySourceConfig
from teleserver.control.safety import SafetyConfig
from teleproto.messages import UINT64_MAX, TwinSetpoint
from teleserver.robot.robot import HOME

SKEWS_NS = (0, 3_000 * MS, -5_000 * MS)  # operator clocks ahead / behind the server's


def engaged(skew_ns: int = 0) -> tuple[Rig, Operator]:
    r, op = Rig(), Operator("op-1", clock_offset_ns=skew_ns)
    assert r.request("op-1", "engage").ok
    r.drive(op, 0.5)
    assert r.core.following and r.core.arbiter.state[:2] == ("operator", "op-1")
    return r, op


def max_arm_step(r: Rig, since: int) -> float:
    qs = np.array([o.q for o in r.outputs[since - 1:]])
    return float(np.abs(np.diff(qs[:, :7], axis=0)).max()) if len(qs) > 1 else 0.0


@pytest.mark.parametrize("skew_ns", SKEWS_NS)
def test_the_set_point_follows_the_relative_hand_motion(skew_ns):
    r, op = engaged(skew_ns)
    f0, p0 = flange(r.q), op.position.copy()
    r.drive(op, 1.0, velocity=[0.0, 0.05, -0.03])
    r.drive(op, 0.5)  # settle
    np.testing.assert_allclose(flange(r.q) - f0, op.position - p0, atol=1e-3)
    assert r.core.clutch_anchors == 1


def test_silence_holds_and_the_hold_is_still():
    r, op = engaged()
    r.tick(round(0.3 * 120))  # nothing from the operator for 300 ms > 250 ms
    assert r.core.arbiter.state[0] == "hold" and "silent" in r.core.arbiter.state[2]
    held = r.q
    r.tick(120)
    assert all(np.array_equal(o.q, held) for o in r.outputs[-120:])
    assert all(o.source == "hold" for o in r.outputs[-120:])


@pytest.mark.parametrize("skew_ns", SKEWS_NS)
@pytest.mark.parametrize("sending_s", [1.0, 1.5])
def test_a_stall_backlog_is_never_replayed(skew_ns, sending_s):
    """The issue's measurement: a 1.5 s stall of the operator's link (shorter than a liveliness lease); the hands
    sent meanwhile (for the whole stall, or for its first second only) arrive within one tick. The arm must not
    catch up toward where the hand went, and messages older than the window are no sign of life."""
    r, op = engaged(skew_ns)
    stalled_from = r.now_ns
    backlog = []
    n = round(sending_s * 90)
    for i in range(n):  # at 90 Hz, the hand moving 0.2 m/s meanwhile
        t = stalled_from + i * round(1e9 / 90)
        op.position = op.position + np.array([0.2, 0.0, 0.0]) / 90
        backlog.append((op.hand(t), op.heartbeat(t)))
    r.tick(180)  # the stall, seen from the server: silence, hold
    assert r.core.arbiter.state[0] == "hold"
    f_before = flange(r.q)
    for h, hb in backlog:  # the link resumes: everything at once
        r.core.receive("operator_hand", KEYS.operator_hand("op-1"), h, r.now_ns)
        r.core.receive("heartbeat", KEYS.heartbeat("op-1"), hb, r.now_ns)
    first = len(r.outputs)
    r.tick(3)
    if sending_s < 1.5:  # the newest is 0.5 s old: no sign of life
        assert r.core.arbiter.state[0] == "hold"
    np.testing.assert_allclose(flange(r.q), f_before, atol=1e-9)
    c = r.core.counters
    assert c.get("dropped.operator_hand.late") + c.get("dropped.operator_hand.before_gap_end") >= n
    r.drive(op, 0.5)  # fresh hands, the hand still
    assert r.core.arbiter.state[0] == "operator"
    np.testing.assert_allclose(flange(r.q), f_before, atol=2e-4)  # re-anchored: no motion toward the old hands
    assert max_arm_step(r, first) < 1e-3
    p0 = op.position.copy()
    r.drive(op, 0.5, velocity=[0.0, 0.0, 0.04])
    r.drive(op, 0.5)
    np.testing.assert_allclose(flange(r.q) - f_before, op.position - p0, atol=1e-3)  # and it follows again


def test_a_loss_burst_shorter_than_the_window_leaves_no_clutch_slip():
    """20 hands lost at 90 Hz (222 ms < the 250 ms window) while the hand moves: the robot ends where the
    operator's hand maps, exactly as without the loss."""
    ends = []
    for lose in (set(), set(range(30, 50))):
        r, op = engaged()
        f0, p0 = flange(r.q), op.position.copy()
        r.drive(op, 1.0, velocity=[0.1, 0.0, 0.0], lose=lose, heartbeats=False)
        r.drive(op, 0.5)
        assert r.core.arbiter.state[0] == "operator" and r.core.clutch_anchors == 1
        np.testing.assert_allclose(flange(r.q) - f0, op.position - p0, atol=1e-3)
        ends.append(flange(r.q))
    np.testing.assert_allclose(ends[0], ends[1], atol=1e-6)


def test_a_gap_longer_than_the_window_reanchors_without_moving():
    """Hands stop for 0.6 s while heartbeats flow (tracking lost): the clutch releases; the next hands anchor at the
    current set-point wherever the hand is now."""
    r, op = engaged()
    f0 = flange(r.q)
    for _ in range(72):  # 0.6 s of heartbeats only
        r.tick()
        if r.core.tick % 12 == 0:
            r.heartbeat(op)
    assert r.core.arbiter.state[0] == "operator" and not r.core.following
    op.position = op.position + np.array([0.0, 0.15, 0.0])  # the hand came back elsewhere
    r.drive(op, 0.5)
    assert r.core.following and r.core.clutch_anchors == 2
    np.testing.assert_allclose(flange(r.q), f0, atol=2e-4)


def test_take_over_only_from_a_silent_holder_and_from_the_current_set_point():
    r, a = engaged()
    b = Operator("op-b", position=np.array([-0.2, 0.4, 0.9]))
    r.hand(b)
    assert not r.request("op-b", "engage").ok  # a is alive
    r.drive(a, 0.2, velocity=[0.05, 0.0, 0.0])
    r.tick(40)  # a silent: hold where it was
    f_a = flange(r.q)
    d = r.request("op-b", "engage")
    assert d.ok and "took over" in d.reason
    first = len(r.outputs)
    r.drive(b, 0.3)
    assert r.core.arbiter.state[:2] == ("operator", "op-b") and r.core.following
    np.testing.assert_allclose(flange(r.q), f_a, atol=2e-4)  # b starts where a left it
    assert max_arm_step(r, first) < 1e-3


def test_hands_before_engage_and_from_others_are_not_applied():
    r, op = Rig(), Operator("op-1")
    r.drive(op, 0.3, velocity=[0.1, 0.0, 0.0])
    np.testing.assert_allclose(r.q, HOME, atol=1e-12)
    assert r.core.counters.get("ignored.operator_hand_not_holder") > 0


def test_handover_to_the_policy_blends_from_the_current_set_point_and_back():
    cfg = CoreConfig(policy=PolicySourceConfig(blend_s=0.3))
    r, op = Rig(cfg), Operator("op-1")
    assert r.request("op-1", "engage").ok
    r.drive(op, 0.3)
    target = HOME.copy()
    target[0] += 0.1
    r.core.receive("policy_action", KEYS.policy_action("pol"), chunk("pol", target, r.now_ns, 0, n=200), r.now_ns)
    r.core.receive("heartbeat", KEYS.heartbeat("pol"), _hb("pol", r.now_ns), r.now_ns)
    assert r.request("op-1", "set_source", "policy").ok
    first = len(r.outputs)
    for _ in range(60):
        r.heartbeat(op)
        r.tick()
    np.testing.assert_allclose(r.q[:7], target[:7], atol=1e-9)
    step = cfg.safety.max_step()
    qs = np.array([o.q for o in r.outputs[first - 1:]])
    assert (np.abs(np.diff(qs, axis=0)) <= step + 1e-12).all()
    assert np.abs(qs[1] - qs[0]).max() < 1e-3  # the blend starts at the current set-point
    f_policy = flange(r.q)
    assert r.request("op-1", "set_source", "operator").ok
    r.drive(op, 0.1)
    assert np.abs(flange(r.q) - f_policy).max() < 1e-3  # and back: from where the policy left it


def test_every_set_point_says_what_moved_it():
    """TwinSetpoint.driver: the operator's hand, the policy, the handover blend between them (blend_s either way),
    or nothing (the clutch released while the operator holds the drive): what DAgger's expert mask is made of."""
    cfg = CoreConfig(policy=PolicySourceConfig(blend_s=0.1))
    r, op = Rig(cfg), Operator("op-1")
    assert r.request("op-1", "engage").ok
    r.drive(op, 0.2, velocity=[0.05, 0, 0])
    target = HOME.copy()
    target[0] += 0.05
    r.core.receive("policy_action", KEYS.policy_action("pol"), chunk("pol", target, r.now_ns, 0, n=200), r.now_ns)
    r.core.receive("heartbeat", KEYS.heartbeat("pol"), _hb("pol", r.now_ns), r.now_ns)
    marks = [len(r.outputs)]
    assert r.request("op-1", "set_source", "policy").ok
    for _ in range(36):  # 0.3 s
        r.heartbeat(op)
        r.tick()
    marks.append(len(r.outputs))
    assert r.request("op-1", "set_source", "operator").ok
    r.drive(op, 0.3, velocity=[0.05, 0, 0])
    marks.append(len(r.outputs))
    op.engaged = False  # the clutch released: the operator holds the drive, nothing moves the set-point
    r.drive(op, 0.2)
    drivers = [o.setpoint.driver for o in r.outputs]
    sources = [o.setpoint.source for o in r.outputs]

    def runs(seq):  # run-length encoding: [(value, count), ...]
        out = []
        for v in seq:
            out = out[:-1] + [(v, out[-1][1] + 1)] if out and out[-1][0] == v else out + [(v, 1)]
        return out

    # Before the first hand and after the policy phase (no hand for 0.3 s: a gap), the set-point holds still
    # until a fresh hand arrives; the blend toward the operator starts at that hand. The release reaches the
    # core with the next hand, one tick after `engaged` is cleared.
    blend = -(-round(0.1 * 1e9) // r.period_ns)  # ticks until the blend's weight reaches 1
    assert runs(drivers) == [("still", 2), ("operator", marks[0] - 2), ("handover", blend),
                             ("policy", 36 - blend), ("still", 2), ("handover", blend),
                             ("operator", marks[2] - marks[1] - 1 - blend), ("still", len(drivers) - marks[2] - 1)]
    assert set(sources[marks[0]:marks[1]]) == {"policy"} and set(sources[marks[1]:]) == {"operator"}
    # On the wire too: the field survives encoding, and a message without it (an older server) decodes as None.
    sp = r.outputs[-1].setpoint
    assert TwinSetpoint.decode(sp.encode()).driver == "still"
    assert TwinSetpoint.decode(replace(sp, driver=None).encode()).driver is None


def test_a_rejected_command_a_hold_and_a_policy_fault_are_still():
    """Nothing moved the set-point in each of these although someone holds the drive: the operator pushing the
    flange into the workspace wall (the safety filter rejects it and holds q), an arbiter hold, and a policy whose
    chunk ran past its horizon (the fault holds)."""
    x0 = flange(HOME)[0]
    r, op = Rig(CoreConfig(safety=SafetyConfig(workspace_upper=(x0 + 0.03, 0.6, 0.9)))), Operator("op-1")
    assert r.request("op-1", "engage").ok
    r.drive(op, 1.0, velocity=[0.1, 0, 0])  # reaches the wall 3 cm away after ~0.3 s
    pairs = list(zip(r.outputs, r.outputs[1:]))
    held = [b.setpoint.driver for a, b in pairs if np.array_equal(a.q, b.q)]
    moved = [b.setpoint.driver for a, b in pairs if not np.array_equal(a.q, b.q)]
    assert r.core.safety.counters.rejected_workspace > 30
    assert set(held) == {"still"} and set(moved) == {"operator"}
    assert len(held) >= r.core.safety.counters.rejected_workspace
    assert r.request("op-1", "hold").ok
    r.drive(op, 0.1, velocity=[-0.1, 0, 0])
    assert {o.setpoint.driver for o in r.outputs[-10:]} == {"still"} and r.outputs[-1].setpoint.source == "hold"

    cfg = CoreConfig(policy=PolicySourceConfig(blend_s=0.0, horizon_slack_s=0.05))
    r = Rig(cfg)
    r.core.receive("heartbeat", KEYS.heartbeat("pol"), _hb("pol", r.now_ns), r.now_ns)
    r.core.receive("policy_action", KEYS.policy_action("pol"), chunk("pol", HOME, r.now_ns, 0, n=10), r.now_ns)
    assert r.request("tool", "set_source", "policy").ok
    for _ in range(60):  # 0.5 s: the chunk covers 0.2 s, then its horizon and slack run out
        r.core.receive("heartbeat", KEYS.heartbeat("pol"), _hb("pol", r.now_ns), r.now_ns)
        r.tick()
    drivers = [o.setpoint.driver for o in r.outputs]
    assert drivers[0] == "policy" and drivers[-1] == "still" and r.core.counters.get("policy.horizon_exceeded") > 0
    assert drivers == sorted(drivers, key=("policy", "still").index)  # policy, then still: no blend at 0 s


def test_a_reset_drops_every_hand_and_chunk_from_before():
    r, op = engaged()
    r.core.hold("op-1", r.now_ns)
    q0 = HOME.copy()
    q0[1] -= 0.2
    r.hand(op)  # in flight during the reset
    r.core.reset(q0, r.now_ns)
    assert r.request("op-1", "release_hold").ok
    out = r.tick()
    np.testing.assert_allclose(out.q, q0, atol=1e-12)
    r.drive(op, 0.3, velocity=[0.05, 0.0, 0.0])
    assert r.core.following and r.core.clutch_anchors == 2


def test_a_flood_of_client_ids_keeps_state_and_status_bounded():
    """The issue's measurement: one valid hand from each of 80 (here 3000) client ids stopped the server."""
    cfg = CoreConfig(peers=PeerTableConfig(max_peers=32))
    r, op = Rig(cfg), Operator("op-1")
    assert r.request("op-1", "engage").ok
    for i in range(3000):
        r.hand(Operator(f"flood-{i}"))
        r.core.receive("heartbeat", KEYS.heartbeat(f"hb-{i}"), _hb(f"hb-{i}", r.now_ns), r.now_ns)
        r.core.liveliness(KEYS.liveliness("operator", f"tok-{i}"), True, r.now_ns)
        if i % 10 == 0:
            r.hand(op)
            r.tick()
    assert len(r.core.peers) <= 32 and "op-1" in r.core.peers
    assert len(r.core.arbiter._clients) <= 32
    assert r.core.arbiter.state[:2] == ("operator", "op-1") and r.core.following
    st = r.core.status_counters()
    assert len(st) < 200 and all(0 <= v <= UINT64_MAX for v in st.values())
    assert st["peers.evicted"] > 8000 and st["received.operator_hand"] >= 3000


def test_a_forged_seq_does_not_take_over_the_stream_or_overflow_counters():
    r, op = engaged()
    r.hand(op, seq=UINT64_MAX)  # 2^64 - 1 after a few hundred: older, in serial-number arithmetic
    assert r.core.counters.get("dropped.operator_hand.stale") == 1
    r.hand(op, seq=op.seq + 2**62)  # far ahead: accepted once, counted as a jump, not as 2^62 losses
    op.seq += 2**62 + 1
    r.drive(op, 0.2)
    tr = r.core.peers.get("op-1").hand_seq
    assert tr.jumps == 1 and tr.lost < 10 and r.core.following


def test_arbitrary_bytes_on_every_stream_are_counted_and_dropped(rng):
    r, _ = engaged()
    q = r.q
    for _ in range(2000):
        payload = rng.bytes(int(rng.integers(0, 300)))
        stream = ("operator_hand", "heartbeat", "policy_action", "nonsense")[int(rng.integers(0, 4))]
        r.core.receive(stream, "tele/xarm7/x/y", payload, r.now_ns)
        r.core.liveliness("tele/" + payload.hex()[:20], bool(rng.integers(2)), r.now_ns)
        r.core.control_request(KEYS.control("x"), payload, r.now_ns)
    assert r.core.counters.get("rejected") >= 2000
    np.testing.assert_allclose(r.q, q)


def test_clock_offset_follows_the_fastest_path_and_forgets_after_its_window():
    c = ClockOffset(window_ns=32_000)
    assert c.add(1000, 900) == 100 and c.add(2000, 1950) == 50 and c.add(3000, 2800) == 50
    for t in range(0, 20_000, 10):  # a backlog of any size cannot push the fast sample out of the window
        c.add(4000 + t // 1000, 3000)
    assert c.offset_ns == 50
    assert c.add(40_000, 39_000) == 1000  # 33+ buckets later the fast sample has expired
    assert c.add(40_001, 39_991) == 10  # a clock stepped forward: followed at once


def test_steadily_late_hands_relearn_the_offset_after_a_clock_step_back():
    r, op = engaged()
    op.clock_offset_ns -= 800 * MS  # the operator's clock is stepped back 0.8 s (an NTP step)
    r.drive(op, 1.0)
    assert not r.core.following  # its hands look 0.8 s old: not applied, the robot holds still
    r.drive(op, 2.5)  # arriving steadily and late for relearn_s (2 s): a clock step, not a backlog
    assert r.core.counters.get("clock.offset_relearnt") == 2  # the hands' estimate and the heartbeats'
    assert r.core.following and r.core.arbiter.state[0] == "operator"


def test_silence_timeout_is_the_freshness_window():
    cfg = CoreConfig(arbiter=ArbiterConfig(silence_timeout_s=0.5))
    r, op = Rig(cfg), Operator("op-1")
    assert r.request("op-1", "engage").ok
    r.drive(op, 1.0)
    r.hand(op, delay_ns=400 * MS)  # 400 ms in a queue: fresh within a 500 ms window
    assert r.core.counters.get("dropped.operator_hand.late") == 0
    r.hand(op, delay_ns=600 * MS)
    assert r.core.counters.get("dropped.operator_hand.late") == 1


def _hb(client_id: str, t_ns: int) -> bytes:
    from teleproto.messages import Heartbeat

    return Heartbeat(client_id=client_id, role="policy" if client_id.startswith("pol") else "operator",
                     t_ns=t_ns).encode()


def test_the_core_drives_the_lockstep_simulator_through_a_stall_without_a_lurch():
    """The core in the loop with the MuJoCo simulator in lockstep (one control period of physics per tick): the
    measured arm follows the operator, holds through a 1.5 s link stall whose backlog then arrives at once, and
    follows again from where it stopped, its joint speed never above the safety filter's bound."""
    from teleserver.drivers.sim import SimDriver, SimDriverConfig

    drv = SimDriver(SimDriverConfig(mode="lockstep", cameras=()))
    drv.connect()
    try:
        r = Rig(q0=drv.read_state().q)
        op = Operator("op-1")
        measured = []

        physics_hz = round(1 / drv.sim.model.opt.timestep)

        def tick(n: int = 1) -> None:
            for _ in range(n):
                k = r.core.tick  # the physics steps of one 120 Hz period (4 or 5 at 500 Hz)
                drv.send_target(r.tick().q)
                drv.step(steps=(k + 1) * physics_hz // 120 - k * physics_hz // 120)
                measured.append(drv.read_state().q[:7].copy())

        assert r.request("op-1", "engage").ok
        for i in range(60):
            r.hand(op)
            tick()
        f0, p0 = flange(measured[-1]), op.position.copy()
        for i in range(120):  # 1 s moving 5 cm along y, hands at the tick rate
            op.position = op.position + np.array([0.0, 0.05, 0.0]) / 120
            r.hand(op)
            tick()
        for i in range(60):
            r.hand(op)
            tick()
        np.testing.assert_allclose(flange(measured[-1]) - f0, op.position - p0, atol=3e-3)
        backlog, stall_from = [], r.now_ns
        for i in range(180):  # the stall: hands sent (moving 20 cm) but held back
            op.position = op.position + np.array([0.2, 0.0, 0.0]) / 120
            backlog.append(op.hand(stall_from + i * r.period_ns))
            tick()
        f_stalled = flange(measured[-1])
        for h in backlog:
            r.core.receive("operator_hand", KEYS.operator_hand(op.client_id), h, r.now_ns)
        for i in range(120):
            r.hand(op)
            tick()
        np.testing.assert_allclose(flange(measured[-1]), f_stalled, atol=3e-3)  # no catch-up toward the 20 cm
        speeds = np.abs(np.diff(np.array(measured), axis=0)).max(axis=0) * 120
        bound = r.config.safety.max_step()[:7] * 120
        assert (speeds <= bound * 1.5).all(), (speeds, bound)  # the servo's tracking overshoot, not a lurch
    finally:
        drv.disconnect()


def test_a_constant_extra_delay_on_the_hands_path_is_not_staleness():
    """A WebXR page's frames reach the server through its shim, 300 ms slower than the shim's own heartbeats
    (more than the 250 ms window): each stream has its own offset, so only variation in a path's delay ages a
    message, not a constant."""
    r, op = Rig(), Operator("op-1")
    assert r.request("op-1", "engage").ok
    for _ in range(120):
        r.tick()
        r.hand(op, delay_ns=300 * MS)
        if r.core.tick % 12 == 0:
            r.heartbeat(op, delay_ns=1 * MS)
    assert r.core.following and r.core.counters.get("dropped.operator_hand.late") == 0


@pytest.mark.parametrize("step_back_ms", [100, 240])
def test_a_steady_delay_below_the_window_neither_flaps_nor_slips(step_back_ms):
    """The operator's clock steps back by less than the window (or its link becomes that much slower for good):
    every hand is still fresh, the holder never looks silent, the clutch keeps its anchor (found from outside: a
    0.24 s step had flapped hold / operator ~36 times a second and slipped 0.15 m of a 0.3 m move)."""
    r, op = engaged()
    op.clock_offset_ns -= step_back_ms * MS
    f0, p0, anchors = flange(r.q), op.position.copy(), r.core.clutch_anchors
    r.drive(op, 1.5, velocity=[0.0, 0.1, 0.05])
    r.drive(op, 0.5)
    assert r.core.arbiter.state[0] == "operator" and r.core.clutch_anchors == anchors
    np.testing.assert_allclose(flange(r.q) - f0, op.position - p0, atol=1e-3)


@pytest.mark.parametrize("jump_ns", [60_000 * MS, 2**63 - 1 - 1_800_000_000 * 10**9 - 10**18])
def test_a_clock_jump_forward_and_back_recovers_by_itself(jump_ns):
    """One hand stamped far in the future (a clock that jumped forward and back, or a forged t_ns up to 2^63-1):
    the offset estimate then makes every hand look late; 2 s of them relearn it and the operator drives again."""
    r, op = engaged()
    op.clock_offset_ns += jump_ns
    r.hand(op)
    op.clock_offset_ns -= jump_ns
    r.drive(op, 2.0 + 0.5)
    assert r.core.counters.get("clock.offset_relearnt") >= 1
    p0, f0 = op.position.copy(), flange(r.q)
    r.drive(op, 0.5, velocity=[0.0, 0.05, 0.0])
    r.drive(op, 0.5)
    assert r.core.following
    np.testing.assert_allclose(flange(r.q) - f0, op.position - p0, atol=1e-3)


def test_only_hands_after_the_engage_are_followed():
    """A client that disengaged and a new process with the same id that engages: the previous process' last hand
    (still fresh) is never the one followed (found by the fault report's client-restart row under load)."""
    r, op = engaged()
    assert r.request("op-1", "disengage").ok
    last = op.seq - 1
    r.hand(op)  # one more of the old process, after its disengage
    new = Operator("op-1", position=op.position + 0.1)  # a new process: seq from 0, the hand elsewhere
    assert r.request("op-1", "engage").ok
    r.tick(2)
    assert not r.core.following  # nothing arrived since the grant
    r.hand(new)
    r.hand(new)
    r.tick()
    assert r.core.following and r.core.applied_hands[-1] == ("op-1", 1) and last > 5
