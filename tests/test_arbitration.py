"""Control arbitration rules, with a driven clock."""

import pytest

from teleserver.control.arbitration import Arbiter, ArbiterConfig

MS = 1_000_000


def test_engage_and_second_operator_refused():
    a = Arbiter()
    d = a.request("alice", "engage", None, 0)
    assert d.ok and d.source == "operator" and d.holder == "alice"
    a.seen("alice", "operator", 100 * MS)
    d = a.request("bob", "engage", None, 150 * MS)
    assert not d.ok and "alice holds control" in d.reason
    assert a.state[:2] == ("operator", "alice")


def test_silence_holds_and_a_gone_holder_can_be_replaced():
    a = Arbiter(ArbiterConfig(silence_timeout_s=0.25))
    a.request("alice", "engage", None, 0)
    a.seen("alice", "operator", 200 * MS)
    assert a.check(400 * MS) is None
    change = a.check(460 * MS)
    assert change is not None and change.source == "hold" and "silent" in change.reason
    assert a.state[0] == "hold"
    d = a.request("bob", "engage", None, 500 * MS)
    assert d.ok and d.holder == "bob" and "took over" in d.reason


def test_vanished_token_holds_at_once():
    a = Arbiter()
    a.liveliness("alice", "operator", True, 0)
    a.request("alice", "engage", None, 0)
    change = a.liveliness("alice", "operator", False, 10 * MS)
    assert change is not None and "vanished" in change.reason and a.state[0] == "hold"
    assert a.request("bob", "engage", None, 20 * MS).ok  # alice is gone


def test_hold_from_anyone_and_release():
    a = Arbiter()
    a.request("alice", "engage", None, 0)
    d = a.request("viewer", "hold", None, 10 * MS)
    assert d.ok and d.source == "hold" and d.holder == "alice"
    a.seen("alice", "operator", 20 * MS)
    d = a.request("viewer", "release_hold", None, 30 * MS)
    assert d.ok and d.source == "operator"
    assert not a.request("viewer", "release_hold", None, 40 * MS).ok  # not holding


def test_release_hold_refuses_when_the_source_is_gone():
    a = Arbiter()
    a.request("alice", "engage", None, 0)
    a.request("x", "hold", None, 1 * MS)
    d = a.request("x", "release_hold", None, 1000 * MS)
    assert not d.ok and "engage again" in d.reason


def test_disengage_only_by_the_holder():
    a = Arbiter()
    a.request("alice", "engage", None, 0)
    d = a.request("bob", "disengage", None, 1 * MS)
    assert not d.ok and "does not hold" in d.reason
    d = a.request("alice", "disengage", None, 2 * MS)
    assert d.ok and d.source == "hold" and d.holder is None


def test_policy_needs_a_live_worker_and_holds_when_it_goes_silent():
    a = Arbiter()
    d = a.request("alice", "set_source", "policy", 0)
    assert not d.ok and "no policy worker" in d.reason
    a.seen("act-1", "policy", 0)
    d = a.request("alice", "set_source", "policy", 10 * MS)
    assert d.ok and d.source == "policy"
    assert a.check(400 * MS) is None  # a busy worker gets its own, longer timeout (1 s by default) ...
    change = a.check(1100 * MS)
    assert change is not None and "policy act-1 silent" in change.reason  # ... but a hung one holds
    b = Arbiter(ArbiterConfig(policy_silence_timeout_s=0.3))
    b.seen("act-1", "policy", 0)
    b.request("alice", "set_source", "policy", 10 * MS)
    assert b.check(400 * MS) is not None
    with pytest.raises(ValueError, match="policy_silence_timeout_s"):
        ArbiterConfig(policy_silence_timeout_s=0)


def test_bad_requests_are_refused_with_reasons():
    a = Arbiter()
    assert "unknown action" in a.request("x", "launch", None, 0).reason
    assert "unknown source" in a.request("x", "set_source", "joystick", 0).reason
    assert a.state[0] == "hold"
    with pytest.raises(ValueError):
        ArbiterConfig(silence_timeout_s=0)


def test_a_silence_hold_resumes_when_the_holder_is_back_but_a_requested_hold_does_not():
    a = Arbiter(ArbiterConfig(silence_timeout_s=0.25))
    a.request("alice", "engage", None, 0)
    assert a.check(300 * MS).source == "hold"
    a.seen("bob", "operator", 310 * MS)  # somebody else: no resume
    assert a.state[0] == "hold"
    a.seen("alice", "operator", 900 * MS)  # the Wi-Fi came back
    source, holder, reason = a.state
    assert (source, holder) == ("operator", "alice") and "back after 900 ms of silence" in reason
    assert a.request("viewer", "hold", None, 950 * MS).ok
    a.seen("alice", "operator", 960 * MS)
    assert a.state[0] == "hold"  # a requested hold waits for release_hold


def test_a_vanished_holder_does_not_resume_by_itself():
    a = Arbiter()
    a.liveliness("alice", "operator", True, 0)
    a.request("alice", "engage", None, 0)
    a.liveliness("alice", "operator", False, 10 * MS)
    a.seen("alice", "operator", 20 * MS)  # a late message of the dead session
    assert a.state[0] == "hold"


def test_a_vanished_operator_is_no_longer_the_holder_and_engages_again_when_back():
    a = Arbiter()
    a.liveliness("alice", "operator", True, 0)
    a.request("alice", "engage", None, 0)
    a.liveliness("alice", "operator", False, 10 * MS)
    assert a.state[:2] == ("hold", None)  # the status tells alice's client it lost control
    a.liveliness("alice", "operator", True, 3000 * MS)  # reconnected
    assert a.state[:2] == ("hold", None)  # not by itself ...
    d = a.request("alice", "engage", None, 3010 * MS)  # ... but when it asks
    assert d.ok and a.state[:2] == ("operator", "alice")


def test_a_requested_hold_keeps_the_holder_so_its_client_does_not_re_engage():
    a = Arbiter()
    a.liveliness("alice", "operator", True, 0)
    a.request("alice", "engage", None, 0)
    a.request("viewer", "hold", None, 10 * MS)
    assert a.state[:2] == ("hold", "alice")
    a.liveliness("alice", "operator", False, 20 * MS)  # vanishing while already held changes nothing
    assert a.state[:2] == ("hold", "alice")


def test_a_silent_holder_that_then_vanishes_no_longer_holds_control():
    """(fault finding 7) Silent past the timeout, then its token gone: like vanishing while driving."""
    a = Arbiter(ArbiterConfig(silence_timeout_s=0.25))
    a.liveliness("alice", "operator", True, 0)
    a.request("alice", "engage", None, 0)
    assert a.check(300 * MS).source == "hold"  # silence
    change = a.liveliness("alice", "operator", False, 5000 * MS)
    assert change is not None and "vanished" in change.reason and a.state[:2] == ("hold", None)
    a.liveliness("alice", "operator", True, 8000 * MS)
    a.seen("alice", "operator", 8000 * MS)
    assert a.state[:2] == ("hold", None)  # not by itself
    assert a.request("alice", "engage", None, 8010 * MS).ok


def test_the_holder_disengaging_while_the_policy_drives_leaves_the_policy_driving():
    a = Arbiter()
    a.request("alice", "engage", None, 0)
    a.seen("act-1", "policy", 0)
    assert a.request("alice", "set_source", "policy", 10 * MS).ok
    d = a.request("alice", "disengage", None, 20 * MS)
    assert d.ok and a.state[:2] == ("policy", None) and "drives on" in d.reason
    assert a.request("viewer", "hold", None, 30 * MS).ok and a.state[0] == "hold"  # stopping it is hold
