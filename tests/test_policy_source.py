"""The server's policy source (chunks -> 120 Hz set-points) and the handover blend: pure logic, driven clock."""

from __future__ import annotations

import numpy as np
import pytest

from teleserver.control.blend import Blend, max_blend_step, smoothstep
from teleserver.control.policy_source import PolicySource, PolicySourceConfig, check_chunk, sample_chunk
from teleproto.messages import PolicyAction
from teleserver.robot.robot import HOME

MS = 1_000_000  # ns
T0 = 1_700_000_000_000_000_000  # a time.time_ns()-like origin


def chunk(obs_ms: float, values, seq: int, dt_s: float = 0.02, client: str = "pol") -> PolicyAction:
    """A chunk whose joint 0 takes `values` (rad) on top of HOME; the other joints stay at HOME."""
    a = np.tile(HOME, (len(values), 1))
    a[:, 0] = values
    return PolicyAction(actions=a, dt_s=dt_s, obs_t_ns=T0 + int(obs_ms * MS), client_id=client, seq=seq,
                        t_ns=T0 + int(obs_ms * MS) + 30 * MS)


QUEUE = PolicySourceConfig(ensemble_m=None)  # the newest chunk alone (the default ensembles, ACT's m = 0.01)


def at(ms: float) -> int:
    return T0 + int(ms * MS)


def test_interpolates_in_time_between_the_chunks_actions():
    a = np.array([[0.0] * 13, [1.0] * 13, [3.0] * 13])
    assert sample_chunk(a, 0.02, at(0), at(0))[0] == 0.0
    assert sample_chunk(a, 0.02, at(0), at(10))[0] == pytest.approx(0.5)  # half-way to action 1 (at 20 ms)
    assert sample_chunk(a, 0.02, at(0), at(30))[0] == pytest.approx(2.0)
    assert sample_chunk(a, 0.02, at(0), at(99))[0] == 3.0  # past the end: the last action
    assert sample_chunk(a, 0.02, at(0), at(-5))[0] == 0.0
    src = PolicySource(QUEUE)
    assert src.offer(chunk(0, [0.0, 0.2, 0.4, 0.6], 0), at(30)).kind == "accepted"
    # A 120 Hz tick between actions 1 and 2 (at 20 and 40 ms): linear in time.
    sp = src.setpoint(at(25))
    assert sp.q[0] == pytest.approx(0.25) and np.allclose(sp.q[1:], HOME[1:]) and sp.first_use and sp.fault == ""
    assert not src.setpoint(at(26)).first_use  # the latency is measured on the first set-point only


def test_stale_and_out_of_order_chunks_are_ignored():
    src = PolicySource(QUEUE)
    assert src.offer(chunk(100, [0.1] * 20, seq=5), at(130)).kind == "accepted"
    # Reordered on the wire (older seq), a duplicate, and a fresh seq answering an older observation.
    late = src.offer(chunk(90, [0.9] * 20, seq=4), at(131))
    dup = src.offer(chunk(100, [0.9] * 20, seq=5), at(132))
    older_obs = src.offer(chunk(80, [0.9] * 20, seq=6), at(133))
    same_obs = src.offer(chunk(100, [0.9] * 20, seq=7), at(133))
    assert [o.kind for o in (late, dup, older_obs, same_obs)] == ["stale"] * 4, (late, dup, older_obs, same_obs)
    assert "not newer" in older_obs.reason
    assert src.setpoint(at(140)).q[0] == pytest.approx(0.1)  # the newest observation's chunk still drives
    # A chunk whose whole horizon is already over on arrival is useless.
    expired = src.offer(chunk(200, [0.5] * 3, seq=8), at(400))
    assert expired.kind == "expired" and "ago" in expired.reason
    assert src.offer(chunk(300, [0.3] * 20, seq=9), at(330)).kind == "accepted"
    assert src.setpoint(at(335)).q[0] == pytest.approx(0.3)
    assert src.counts == {"accepted": 2, "stale": 4, "expired": 1, "invalid": 0}


def test_a_restarted_worker_is_accepted_again():
    src = PolicySource(QUEUE)
    assert src.offer(chunk(100, [0.1] * 20, seq=500), at(130)).kind == "accepted"
    # The worker restarts: its seq starts over, its messages are newer (t_ns) and answer newer observations.
    assert src.offer(chunk(200, [0.2] * 20, seq=0), at(230)).kind == "accepted"
    assert src.setpoint(at(231)).q[0] == pytest.approx(0.2)


def test_invalid_chunks_say_why():
    cfg = PolicySourceConfig()
    bad_limit = chunk(0, [0.0, 7.0], 0)  # joint 0 limit is 2 pi
    assert "outside its limits" in check_chunk(bad_limit, at(10), cfg)
    # A trained policy's joints a little past their limits (seen: thumb yaw 1.361 of 1.308 rad, the index finger
    # -0.202 of 0) are accepted; the safety filter clamps them. Past the tolerance (0.5 rad) it is invalid.
    near = PolicyAction(actions=np.tile(np.r_[HOME[:7], 1.36, 0, -0.21, 0, 0, 0], (20, 1)), dt_s=0.02, obs_t_ns=0,
                        client_id="pol", seq=0)
    assert check_chunk(near, at(10), cfg) == ""
    assert "joint 7" in check_chunk(near, at(10), PolicySourceConfig(limit_tolerance_rad=0.05))
    assert "dt_s" in check_chunk(chunk(0, [0.0, 0.1], 0, dt_s=5.0), at(10), cfg)
    assert "future" in check_chunk(chunk(500, [0.0, 0.1], 0), at(10), cfg)
    src = PolicySource(cfg)
    o = src.offer(bad_limit, at(10))
    assert o.kind == "invalid" and "joint 0" in o.reason
    assert src.setpoint(at(11)).q is None  # nothing usable: hold still
    # Within the tolerance past a limit: accepted (the safety filter clamps).
    a = np.tile(HOME, (2, 1))
    a[:, 7] = -0.02  # thumb yaw lower limit 0
    assert check_chunk(PolicyAction(actions=a, dt_s=0.02, obs_t_ns=at(0), client_id="p"), at(10), cfg) == ""


def test_horizon_exceeded_after_the_slack():
    src = PolicySource(PolicySourceConfig(horizon_slack_s=0.1))
    assert src.setpoint(at(0)).q is None and src.setpoint(at(0)).fault == ""  # waiting, no fault
    src.offer(chunk(0, [0.0, 0.1, 0.2], 0), at(5))  # ends at 40 ms
    assert src.setpoint(at(40)).q[0] == pytest.approx(0.2)
    held = src.setpoint(at(130))  # 90 ms past the end: the last action, no fault yet
    assert held.q[0] == pytest.approx(0.2) and held.fault == ""
    sp = src.setpoint(at(150))
    assert sp.q is None and "horizon exceeded" in sp.fault and "110 ms ago" in sp.fault


def test_temporal_ensembling_weights_the_oldest_chunk_most():
    m = 0.5
    src = PolicySource(PolicySourceConfig(ensemble_m=m))
    src.offer(chunk(0, [0.0] * 10, 0), at(1))
    src.offer(chunk(20, [1.0] * 10, 1), at(21))
    src.offer(chunk(40, [2.0] * 10, 2), at(41))
    sp = src.setpoint(at(50))
    w = np.exp(-m * np.arange(3))
    assert sp.chunks == 3 and sp.q[0] == pytest.approx((w * [0, 1, 2]).sum() / w.sum())
    # Chunk 0 ends at 180 ms: after it only chunks 1 and 2 remain.
    sp = src.setpoint(at(190))
    assert sp.chunks == 2 and sp.q[0] == pytest.approx((w[:2] * [1, 2]).sum() / w[:2].sum())
    # Chunk queue (no ensembling): the newest alone.
    q = PolicySource(QUEUE)
    for k, obs in enumerate((0, 20, 40)):
        q.offer(chunk(obs, [float(k)] * 10, k), at(obs + 1))
    assert q.setpoint(at(50)).q[0] == 2.0 and q.setpoint(at(50)).chunks == 1


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="blend_s"):
        PolicySourceConfig(blend_s=-1)
    with pytest.raises(ValueError, match="ensemble_m"):
        PolicySourceConfig(ensemble_m=float("nan"))
    with pytest.raises(ValueError, match="max_dt_s"):
        PolicySourceConfig(min_dt_s=0.5, max_dt_s=0.1)


def test_blend_starts_at_the_current_setpoint_and_ends_on_the_new_source():
    assert smoothstep(-1) == 0 and smoothstep(0.5) == 0.5 and smoothstep(2) == 1
    q_from = np.zeros(13)
    b = Blend(q_from, at(0), 0.5)
    target = np.full(13, 0.3)
    np.testing.assert_array_equal(b.apply(target, at(0)), q_from)  # no jump at the handover
    assert b.apply(target, at(250))[0] == pytest.approx(0.15)
    np.testing.assert_array_equal(b.apply(target, at(500)), target)
    assert b.done(at(500)) and not b.done(at(499))
    # At 120 Hz the steps never exceed the bound max_blend_step gives.
    ticks = [b.apply(target, at(i * 1000 / 120)) for i in range(70)]
    steps = np.abs(np.diff(ticks, axis=0)).max(0)
    bound = max_blend_step(0.3, 0.5, 120)
    assert steps.max() <= bound + 1e-12 and steps.max() > 0.9 * bound
    assert np.array_equal(Blend(q_from, at(0), 0.0).apply(target, at(0)), target)  # 0 s: switch at once
    with pytest.raises(ValueError, match="duration_s"):
        Blend(q_from, at(0), -0.1)
    with pytest.raises(ValueError, match="finite"):
        Blend(np.full(13, np.nan), at(0), 0.1)


def test_a_fault_hold_never_resumes_by_itself_and_take_overs_name_the_policy():
    from teleserver.control.arbitration import Arbiter

    arb = Arbiter()
    arb.seen("op", "operator", at(0))
    assert arb.request("op", "engage", None, at(0)).ok
    arb.seen("pol", "policy", at(0))
    assert arb.request("op", "set_source", "policy", at(1)).ok and arb.policy == "pol"
    change = arb.fault_hold("policy pol: horizon exceeded", at(2))
    assert change is not None and arb.state == ("hold", "op", "policy pol: horizon exceeded")
    assert arb.fault_hold("again", at(3)) is None  # already holding: no second change
    arb.seen("pol", "policy", at(4))  # heard again: unlike a silence hold, this does not resume
    assert arb.state[0] == "hold"
    d = arb.request("op", "release_hold", None, at(5))
    assert d.ok and d.source == "policy"
    d = arb.request("op", "engage", None, at(6))  # the operator takes back control at any moment
    assert d.ok and d.source == "operator" and "taking over from policy pol" in d.reason
