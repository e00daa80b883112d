"""Every peer speaks only as itself (protocol version 2), in lockstep on the control core: a message that acts is
accepted only when its key names its payload's client id. An impostor claiming the holder's id from its own key
(or from a bare version-1 key) is counted and dropped, and never moves the set-point or changes who holds control;
a bad policy chunk is charged to the worker its key names, never to the one in control.

Each of these fails on the version-1 core (one key for every sender): the impostor's hand moved the set-point."""

from __future__ import annotations

import numpy as np
from core_rig import KEYS, MS, Operator, Rig, chunk, control, flange

from teleserver.control.core import CoreConfig
from teleserver.control.policy_source import PolicySourceConfig
from teleproto.messages import Heartbeat
from teleserver.robot.robot import HOME


def engaged() -> tuple[Rig, Operator]:
    r, op = Rig(), Operator("op-1")
    assert r.request("op-1", "engage").ok
    r.drive(op, 0.5)
    assert r.core.following and r.core.arbiter.state[:2] == ("operator", "op-1")
    return r, op


def test_hands_claiming_the_holders_id_from_another_key_never_move_the_set_point():
    r, op = engaged()
    f0 = flange(r.q)
    impostor = Operator("op-1", position=op.position + np.array([0.1, 0.0, 0.0]))  # 10 cm away
    impostor.seq = op.seq + 1000  # and a forged seq ahead of the holder's
    n = 0
    for _ in range(120):  # a second of the holder holding still, the impostor streaming beside it
        for key in (KEYS.operator_hand("mallory"), "tele/xarm7/operator/hand"):  # its own key; the bare v1 key
            r.core.receive("operator_hand", key, impostor.hand(r.now_ns - MS), r.now_ns)
            n += 1
        r.hand(op)
        r.heartbeat(op)
        r.tick()
    assert np.abs(flange(r.q) - f0).max() < 1e-9
    assert r.core.counters.get("rejected.identity.operator_hand") == n
    assert r.core.arbiter.state[:2] == ("operator", "op-1")
    # The holder's own hands still drive (the check drops only the mismatches).
    r.drive(op, 0.5, velocity=[0.0, 0.04, 0.0])
    assert flange(r.q)[1] - f0[1] > 0.01


def test_heartbeats_on_another_clients_key_keep_no_one_alive():
    r, op = engaged()
    for _ in range(round(0.4 * 120)):  # the holder silent; an impostor beats for it from its own key
        r.core.receive("heartbeat", KEYS.heartbeat("mallory"), Heartbeat(client_id="op-1", role="operator",
                                                                         t_ns=r.now_ns).encode(), r.now_ns)
        r.tick()
    assert r.core.arbiter.state[0] == "hold" and "silent" in r.core.arbiter.state[2]
    assert r.core.counters.get("rejected.identity.heartbeat") == round(0.4 * 120)


def test_control_requests_claiming_the_holders_id_are_refused_and_change_nothing():
    r, op = engaged()
    for key in (KEYS.control("mallory"), "tele/xarm7/control/request"):
        for action, source in (("disengage", None), ("set_source", "hold"), ("hold", None), ("engage", None)):
            reply = r.core.control_request(key, control("op-1", action, source), r.now_ns)
            assert not reply.ok and "does not name" in reply.reason, reply
            assert r.core.arbiter.state[:2] == ("operator", "op-1")
    assert r.core.counters.get("rejected.identity.control") == 8
    assert r.core.identify("record", KEYS.recorder("op-1"), "op-1") is None
    assert "does not name" in (r.core.identify("scene", KEYS.scene_reset("op-2"), "op-1") or "")
    assert r.core.counters.get("rejected.identity.scene") == 1


def policy_driving() -> tuple[Rig, Operator]:
    cfg = CoreConfig(policy=PolicySourceConfig(blend_s=0.0))
    r, op = Rig(cfg), Operator("op-1")
    assert r.request("op-1", "engage").ok
    r.drive(op, 0.3)
    target = HOME.copy()
    target[0] += 0.05
    r.core.receive("policy_action", KEYS.policy_action("pol-a"), chunk("pol-a", target, r.now_ns, 0, n=200),
                   r.now_ns)
    assert r.request("op-1", "set_source", "policy").ok
    r.tick(10)
    assert r.core.arbiter.state[0] == "policy" and r.core.arbiter.policy == "pol-a"
    return r, op


def test_a_bad_chunk_is_charged_to_the_worker_its_key_names():
    r, op = policy_driving()
    # Another worker's garbage, an invalid chunk of its own, or a chunk claiming the driver's id: nothing held.
    for key, payload in ((KEYS.policy_action("pol-b"), b"\xc1"),
                         (KEYS.policy_action("pol-b"), chunk("pol-b", HOME + 9.0, r.now_ns, 0)),
                         (KEYS.policy_action("pol-b"), chunk("pol-a", HOME, r.now_ns, 99)),
                         ("tele/xarm7/policy/action", b"\xc1")):  # a bare v1 key names no worker
        r.core.receive("policy_action", key, payload, r.now_ns)
        r.tick()
        assert r.core.arbiter.state[0] == "policy", (key, r.core.arbiter.state)
    assert r.core.counters.get("rejected.identity.policy_action") == 1
    # The driving worker's own garbage holds, and the reason names it.
    r.core.receive("policy_action", KEYS.policy_action("pol-a"), b"\xc1", r.now_ns)
    r.tick()
    source, _, reason = r.core.arbiter.state
    assert source == "hold" and "pol-a" in reason and "undecodable" in reason

