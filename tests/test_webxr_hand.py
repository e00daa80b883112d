"""WebXR hand math, smoothing, the engage gesture, the page protocol and the certificate (no network)."""

from __future__ import annotations

import json
import math
import os
import stat

import numpy as np
import pytest

from clients.webxr import hand, messages, synthetic
from clients.webxr.certs import ensure_certificate
from clients.webxr.gesture import EngageGesture, GestureConfig
from clients.webxr.joints import JOINT_NAMES
from clients.webxr.smoothing import PoseSmoother, SmoothingConfig, slerp_xyzw

WRIST = np.array([0.05, 1.1, -0.35])


def _points(shape, position=WRIST, quat=(0, 0, 0, 1), left=False) -> np.ndarray:
    return synthetic.hand_joints(shape, position, quat, left=left)[:, :3]


def _rand_quat(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


# -- flexion, abduction, pinch ------------------------------------------------------------------------------
def test_open_hand_reads_zero_and_fist_reads_one(rng):
    for _ in range(5):  # wherever the hand is and however it is turned, left or right
        pos, quat, left = rng.uniform(-1, 1, 3) + [0, 1, 0], _rand_quat(rng), bool(rng.integers(2))
        np.testing.assert_allclose(hand.flexion(_points(synthetic.open_hand(), pos, quat, left)), 0, atol=0.05)
        np.testing.assert_allclose(hand.flexion(_points(synthetic.fist(), pos, quat, left)), 1, atol=0.05)


def test_pinch_bends_thumb_and_index_only():
    pts = _points(synthetic.pinch())
    f = hand.flexion(pts)
    assert f[0] > 0.3 and f[1] > 0.3, f
    np.testing.assert_allclose(f[2:], 0, atol=0.05)
    assert hand.pinch_distance(pts) < 0.012
    assert hand.pinch_distance(_points(synthetic.open_hand())) > 0.05


def test_flexion_grows_with_the_bend_and_one_finger_alone_moves_one_reading():
    readings = np.array([hand.flexion(_points(synthetic.blend(synthetic.open_hand(), synthetic.fist(), u)))
                         for u in np.linspace(0, 1, 6)])
    assert np.all(np.diff(readings, axis=0) >= -1e-9)  # closing the hand never opens a reading
    assert np.all(np.diff(readings[:, 1]) > 0)  # and the index reading keeps growing
    fingers = np.full((4, 3), 0.05)
    fingers[2] = (1.0, 1.2, 0.6)  # ring finger only
    f = hand.flexion(_points(synthetic.HandShape(fingers=fingers)))
    assert f[3] > 0.6 and np.all(np.delete(f, 3) < 0.05), f


def test_thumb_abduction_follows_the_thumb_spread():
    readings = [hand.thumb_abduction(_points(synthetic.shape_with(synthetic.open_hand(), thumb_yaw=y)))
                for y in (0.5, 0.8, 1.1, 1.4)]
    assert readings == sorted(readings) and readings[0] < 0.2 and readings[-1] > 0.8, readings
    assert 0.3 < hand.thumb_abduction(_points(synthetic.pinch())) < 0.7


def test_bad_joint_arrays_raise():
    with pytest.raises(ValueError, match="25, 3"):
        hand.flexion(np.zeros((24, 3)))
    pts = _points(synthetic.open_hand())
    pts[3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        hand.flexion(pts)
    with pytest.raises(ValueError):
        hand.HandMathConfig(finger_open_rad=2.0, finger_closed_rad=1.0)


def test_synthetic_joints_follow_the_webxr_convention():
    j = synthetic.hand_joints(synthetic.open_hand(), WRIST)
    assert len(JOINT_NAMES) == 25 and j.shape == (25, 7)
    np.testing.assert_allclose(np.linalg.norm(j[:, 3:], axis=1), 1, atol=1e-9)
    # Open right hand, palm down: fingers toward -Z, the thumb on the -X side, the pinky on +X.
    assert j[9, 2] < WRIST[2] - 0.15 and j[4, 0] < j[24, 0]
    left = synthetic.hand_joints(synthetic.open_hand(), WRIST, left=True)
    assert left[4, 0] > left[24, 0]


# -- smoothing --------------------------------------------------------------------------------------------
def test_smoothing_lags_a_steady_motion_by_tau():
    tau, v, rate = 0.03, 0.5, 72.0  # 30 ms, 0.5 m/s, the Quest's frame rate
    sm = PoseSmoother(SmoothingConfig(position_tau_s=tau))
    for i in range(200):
        t = i / rate
        pos, *_ = sm.update(t, np.array([v * t, 0, 0]), np.array([0, 0, 0, 1.0]), np.zeros(5), 0.0)
    lag_s = (v * t - pos[0]) / v
    # Discrete first-order filter: the lag is tau, up to half a frame of discretisation.
    assert lag_s == pytest.approx(tau, abs=0.5 / rate), lag_s


def test_smoothing_step_response_off_switch_and_gap_restart():
    sm = PoseSmoother(SmoothingConfig(position_tau_s=0.03, fingers_tau_s=0.05))
    q = np.array([0, 0, 0, 1.0])
    sm.update(0.0, np.zeros(3), q, np.zeros(5), 0.0)
    pos, _, flex, _ = sm.update(0.09, np.ones(3), q, np.ones(5), 1.0)  # one update after 3 tau
    assert pos[0] == pytest.approx(1 - math.exp(-3), abs=1e-9)
    assert flex[0] == pytest.approx(1 - math.exp(-0.09 / 0.05), abs=1e-9)
    # A gap longer than max_gap_s restarts at the new reading (a hand reappearing elsewhere is not dragged).
    pos, *_ = sm.update(0.09 + 0.5, np.full(3, 5.0), q, np.zeros(5), 0.0)
    np.testing.assert_array_equal(pos, 5.0)
    off = PoseSmoother(SmoothingConfig(position_tau_s=0, rotation_tau_s=0, fingers_tau_s=0))
    off.update(0, np.zeros(3), q, np.zeros(5), 0)
    pos, quat, *_ = off.update(0.01, np.full(3, 2.0), np.array([0, 1.0, 0, 0]), np.zeros(5), 0)
    np.testing.assert_array_equal(pos, 2.0)
    np.testing.assert_allclose(quat, [0, 1, 0, 0])
    with pytest.raises(ValueError):
        SmoothingConfig(position_tau_s=-0.1)


def test_slerp_takes_the_short_arc():
    q0 = np.array([0, 0, 0, 1.0])
    q1 = -np.array([0, math.sin(0.2), 0, math.cos(0.2)])  # 0.4 rad about y, written with w < 0
    mid = slerp_xyzw(q0, q1, 0.5)
    assert abs(mid[1]) == pytest.approx(math.sin(0.1), abs=1e-9)


# -- the engage gesture ---------------------------------------------------------------------------------
def test_pinch_and_hold_toggles_once_per_pinch():
    g = EngageGesture(GestureConfig(hold_s=0.5))
    t = 0.0

    def run(distance: float | None, seconds: float) -> bool:
        nonlocal t
        end = t + seconds
        while t < end:
            g.update_pinch(t, distance)
            t += 1 / 72
        return g.engaged

    assert not run(0.06, 0.2)  # open: arms
    assert not run(0.01, 0.3)  # a short pinch does nothing
    assert not run(0.06, 0.1)
    assert run(0.01, 0.6)  # pinch and hold: engaged
    assert run(0.01, 2.0)  # holding on does not toggle again
    assert run(0.035, 0.2)  # inside the hysteresis band: still the same pinch
    assert run(0.06, 0.1)
    assert not run(0.01, 0.6)  # the next pinch-and-hold disengages
    assert g.toggles == 2


def test_gesture_reset_needs_a_release_before_engaging_again():
    g = EngageGesture(GestureConfig(hold_s=0.0))
    g.update_pinch(0.0, 0.06)
    assert g.update_pinch(0.1, 0.01)
    g.reset()  # e.g. the page reconnected while the operator still pinches
    assert not g.update_pinch(0.2, 0.01) and not g.update_pinch(1.5, 0.01)
    g.update_pinch(1.6, 0.06)
    assert g.update_pinch(1.7, 0.01)
    # Controllers: the grip is a dead-man switch with hysteresis, armed by a release.
    g.reset()
    assert not g.update_grip(1.0)
    assert not g.update_grip(0.1)
    assert g.update_grip(0.8) and g.update_grip(0.5)
    assert not g.update_grip(0.3)


# -- the page protocol ------------------------------------------------------------------------------------
def _frame(**over) -> dict:
    j = synthetic.hand_joints(synthetic.open_hand(), WRIST).reshape(-1).tolist()
    msg = {"v": 1, "type": "frame", "seq": 3, "t_ms": 1.7e12, "right": {"kind": "hand", "joints": j},
           "left": {"kind": "controller", "pose": [0, 1, 0, 0, 0, 0, 2.0], "trigger": 0.5, "grip": 1}}
    msg.update(over)
    return msg


def test_page_messages_parse():
    f = messages.parse(json.dumps(_frame()))
    assert isinstance(f, messages.XRFrame) and f.seq == 3 and f.right.kind == "hand"
    np.testing.assert_allclose(f.right.wrist[:3], WRIST)
    np.testing.assert_allclose(f.left.pose[3:], [0, 0, 0, 1])  # normalised
    assert f.left.trigger == 0.5 and f.left.grip == 1.0
    assert messages.parse(json.dumps({"v": 1, "type": "pong", "id": 1, "t_ms": 5.0}))["id"] == 1
    assert json.loads(messages.dumps({"type": "ping", "id": 2})) == {"v": 1, "type": "ping", "id": 2}


@pytest.mark.parametrize("payload, kind", [
    ("not json", "NotJson"),
    (json.dumps([1, 2]), "BadShape"),
    (json.dumps(_frame(v=2)), "Version"),
    (json.dumps(_frame(type="teleport")), "BadType"),
    (json.dumps(_frame(seq=-1)), "BadShape"),
    (json.dumps(_frame(right={"kind": "hand", "joints": [0.0] * 174})), "BadShape"),
    (json.dumps(_frame(right={"kind": "glove"})), "BadKind"),
    (json.dumps(_frame()).replace("1.1", "NaN", 1), "NonFinite"),
    (json.dumps(_frame(left={"kind": "controller", "pose": [0, 1, 0, 0, 0, 0, 0], "trigger": 0, "grip": 0})),
     "OutOfRange"),
    (json.dumps(_frame(left={"kind": "controller", "pose": [99, 1, 0, 0, 0, 0, 1], "trigger": 0, "grip": 0})),
     "OutOfRange"),
    (json.dumps(_frame(left={"kind": "controller", "pose": [0, 1, 0, 0, 0, 0, 1], "trigger": 2, "grip": 0})),
     "OutOfRange"),
    ("x" * (messages.MAX_MESSAGE_BYTES + 1), "Oversized"),
    (b"\xff\xd8", "Binary"),
])
def test_bad_page_messages_name_what_is_wrong(payload, kind):
    with pytest.raises(messages.PageMessageError) as e:
        messages.parse(payload)
    assert e.value.kind == kind, e.value


# -- the certificate --------------------------------------------------------------------------------------
def test_self_signed_certificate_is_made_once_and_covers_the_names(tmp_path):
    from cryptography import x509

    a = ensure_certificate(tmp_path, ("192.168.1.20", "lab-pc.local"))
    assert a.created and stat.S_IMODE(os.stat(a.key).st_mode) == 0o600
    cert = x509.load_pem_x509_certificate(a.cert.read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "lab-pc.local" in san.get_values_for_type(x509.DNSName)
    assert {str(ip) for ip in san.get_values_for_type(x509.IPAddress)} >= {"127.0.0.1", "192.168.1.20"}
    b = ensure_certificate(tmp_path, ("192.168.1.20",))
    assert not b.created and b.fingerprint_sha256 == a.fingerprint_sha256  # reused: the headset keeps trusting it
    c = ensure_certificate(tmp_path, ("10.0.0.7",))  # a new address: a new certificate
    assert c.created and c.fingerprint_sha256 != a.fingerprint_sha256
