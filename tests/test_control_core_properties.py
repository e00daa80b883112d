"""The control core's invariants under arbitrary interleavings (hypothesis stateful testing): any number of peers
and client ids, stalls of any length, bursts, reordering, duplicates, forged sequence numbers, clock skew between
senders and the server, arbitrary bytes on any stream. Time is the test's: nothing here races a clock."""

from __future__ import annotations

import numpy as np
from core_rig import KEYS, MS, Operator, Rig, chunk, control, flange
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule

from teleserver.control.core import CoreConfig
from teleserver.control.peers import PeerTableConfig
from teleproto.messages import UINT64_MAX, Heartbeat, OperatorHand
from teleserver.robot.robot import HOME, joint_limits

MAX_PEERS = 12
IDS = ("op-0", "op-1", "op-2", "pol-0")
MOSTLY_OP0 = st.sampled_from(("op-0", "op-0", "op-0") + IDS)  # the one in control in half the runs
ACTIONS = ("engage", "disengage", "set_source", "hold", "release_hold", "bogus")
LIMITS = joint_limits()


class CoreMachine(RuleBasedStateMachine):
    """Peers talk to the core through a link the machine controls: messages go through at once (with a delay of
    their own), or wait in a stalled link and are delivered together later."""

    @initialize(skews=st.lists(st.integers(-10_000, 10_000), min_size=len(IDS), max_size=len(IDS)))
    def setup(self, skews):
        self.cfg = CoreConfig(peers=PeerTableConfig(max_peers=MAX_PEERS))
        self.rig = Rig(self.cfg)
        self.ops = {cid: Operator(cid, clock_offset_ns=s * MS) for cid, s in zip(IDS, skews)}
        self.stalled: list[tuple[str, str, str, bytes]] = []  # (client, stream, key, payload) waiting in the link
        self.last_hand_arrival: dict[str, int] = {}  # per client, any hand delivered (the model's gaps)
        self.never_applied: set[tuple[str, int]] = set()  # (client, seq) of hands of a burst that ended a gap
        self.step_bound = self.cfg.safety.max_step()
        self.box = (np.array(self.cfg.safety.workspace_lower), np.array(self.cfg.safety.workspace_upper))
        self.flood = 0
        if skews[0] % 2 == 0:  # half the runs start with op-0 in control, streaming
            assert self.rig.request("op-0", "engage").ok
            self.rig.drive(self.ops["op-0"], 0.3)
            self.last_hand_arrival["op-0"] = self.rig.now_ns

    # -- what peers send ----------------------------------------------------------------------------------------
    def _deliver(self, cid: str, stream: str, key: str, payload: bytes) -> None:
        r = self.rig
        if stream == "operator_hand":
            self.last_hand_arrival[cid] = r.now_ns
        r.core.receive(stream, key, payload, r.now_ns)

    @rule(cid=MOSTLY_OP0, move=st.tuples(*[st.floats(-0.05, 0.05)] * 3), engaged=st.booleans(),
          delay_ms=st.integers(0, 400), stall=st.booleans(), seq=st.sampled_from(["next", "dup", "old", "forged"]),
          forged=st.integers(0, UINT64_MAX))
    def hand(self, cid, move, engaged, delay_ms, stall, seq, forged):
        op = self.ops[cid]
        op.position = np.clip(op.position + np.array(move), -1.0, 1.5)
        op.engaged = engaged
        s = {"next": None, "dup": max(op.seq - 1, 0), "old": max(op.seq - 5, 0), "forged": forged}[seq]
        payload = op.hand(self.rig.now_ns - delay_ms * MS, s)
        if stall:
            self.stalled.append((cid, "operator_hand", KEYS.operator_hand(cid), payload))
        else:
            self._deliver(cid, "operator_hand", KEYS.operator_hand(cid), payload)

    @rule(cid=st.sampled_from(IDS), delay_ms=st.integers(0, 400), stall=st.booleans())
    def heartbeat(self, cid, delay_ms, stall):
        op = self.ops[cid]
        role = "policy" if cid.startswith("pol") else "operator"
        payload = Heartbeat(client_id=cid, role=role, t_ns=self.rig.now_ns - delay_ms * MS + op.clock_offset_ns).encode()
        item = (cid, "heartbeat", KEYS.heartbeat(cid), payload)
        if stall:
            self.stalled.append(item)
        else:
            self._deliver(*item)

    @rule()
    def flush_stalled_link(self):
        """Everything waiting in the stalled link arrives at once. For a client whose hand stream had a gap longer
        than the freshness window, none of these hands may ever move the set-point."""
        r, window = self.rig, self.cfg.freshness_ns
        gapped = {cid for cid, *_ in self.stalled
                  if r.now_ns - self.last_hand_arrival.get(cid, -10**19) > window}
        for cid, stream, key, payload in self.stalled:
            if stream == "operator_hand" and cid in gapped:
                self.never_applied.add((cid, OperatorHand.decode(payload).seq))
        for item in self.stalled:
            self._deliver(*item)
        self.stalled = []

    @rule(cid=MOSTLY_OP0, seconds=st.floats(0.02, 1.2), velocity=st.tuples(*[st.floats(-0.3, 0.3)] * 3),
          heartbeats=st.booleans())
    def stalled_stream(self, cid, seconds, velocity, heartbeats):
        """The client streams at 90 Hz (heartbeats at 10 Hz) into a link that stalls for `seconds`, the server
        ticking meanwhile; then the link delivers the backlog at once."""
        op, r = self.ops[cid], self.rig
        t_end, next_hand, next_hb = r.now_ns + int(seconds * 1e9), r.now_ns, r.now_ns
        while r.now_ns < t_end:
            self._tick()
            while next_hand <= r.now_ns:
                op.position = op.position + np.array(velocity) / 90
                self.stalled.append((cid, "operator_hand", KEYS.operator_hand(cid), op.hand(next_hand)))
                next_hand += round(1e9 / 90)
            while heartbeats and next_hb <= r.now_ns:
                self.stalled.append((cid, "heartbeat", KEYS.heartbeat(cid), op.heartbeat(next_hb)))
                next_hb += 100 * MS
        self.flush_stalled_link()
        for _ in range(3):
            self._tick()

    @rule(cid=st.sampled_from(IDS), alive=st.booleans())
    def liveliness(self, cid, alive):
        role = "policy" if cid.startswith("pol") else "operator"
        self.rig.core.liveliness(KEYS.liveliness(role, cid), alive, self.rig.now_ns)

    @rule(cid=st.sampled_from(IDS), action=st.sampled_from(ACTIONS),
          source=st.sampled_from([None, "operator", "policy", "hold"]))
    def request(self, cid, action, source):
        if action == "bogus":
            self.rig.core.control_request(KEYS.control(cid), b"\x93garbage", self.rig.now_ns)
            return
        if action == "set_source" and source is None:
            source = "operator"
        reply = self.rig.core.control_request(KEYS.control(cid), control(cid, action, source), self.rig.now_ns)
        assert reply.encode()  # always a valid reply

    @rule(offset=st.sampled_from([(0.0,) * 7, (0.3, -0.2, 0.1, 0.4, -0.3, 0.2, 0.1), (5.0,) * 7]),
          late_ms=st.integers(-100, 2000), garbage=st.booleans())
    def policy_chunk(self, offset, late_ms, garbage):
        r = self.rig
        q = HOME.copy()
        q[:7] += np.array(offset)
        payload = b"\xc1" if garbage else chunk("pol-0", q, r.now_ns - late_ms * MS, r.core.tick)
        r.core.receive("policy_action", KEYS.policy_action("pol-0"), payload, r.now_ns)

    @rule(stream=st.sampled_from(["operator_hand", "heartbeat", "policy_action", "camera"]), data=st.binary(max_size=200))
    def garbage(self, stream, data):
        self.rig.core.receive(stream, "tele/xarm7/" + data.hex()[:30], data, self.rig.now_ns)

    @rule(n=st.integers(1, 200))
    def flood_of_client_ids(self, n):
        for _ in range(n):
            self.flood += 1
            cid = f"flood-{self.flood}"
            self.rig.hand(Operator(cid))
            self.rig.core.liveliness(KEYS.liveliness("viewer", cid), True, self.rig.now_ns)

    @rule()
    def scene_reset(self):
        r = self.rig
        r.core.hold("scene", r.now_ns)
        r.core.reset(r.q, r.now_ns)

    # -- time ---------------------------------------------------------------------------------------------------
    @rule(n=st.integers(1, 40))
    def tick(self, n):
        for _ in range(n):
            self._tick()

    @rule(seconds=st.floats(0.1, 30.0))
    def stall_the_server(self, seconds):
        """A SIGSTOP of the server: no tick for a while (the clock moves on)."""
        self.rig.now_ns += int(seconds * 1e9)
        self._tick()

    def _tick(self):
        r = self.rig
        q_prev = r.q
        anchors = r.core.clutch_anchors
        out = r.tick()
        q = out.q
        assert q.shape == (13,) and np.isfinite(q).all()
        assert (np.abs(q - q_prev) <= self.step_bound + 1e-12).all(), "per-tick step bound"
        in_limits = (q >= LIMITS.lower - 1e-12) & (q <= LIMITS.upper + 1e-12)
        assert (in_limits | (np.abs(q - q_prev) < 1e-15)).all(), "joint limits"
        lo, hi = self.box
        d = lambda x: float(np.linalg.norm(np.maximum(lo - flange(x), 0) + np.maximum(flange(x) - hi, 0)))  # noqa
        assert d(q) == 0.0 or d(q) < d(q_prev) or np.array_equal(q, q_prev), "workspace"
        if r.core.clutch_anchors > anchors:  # engage / resume: from the current set-point
            assert np.abs(flange(q) - flange(q_prev)).max() < 1e-3
        if out.hand is not None:  # a new hand moved the set-point this tick
            key = (out.hand.client_id, out.hand.seq)
            assert key not in self.never_applied, f"a hand of a backlog after a gap was applied: {key}"

    # -- always -------------------------------------------------------------------------------------------------
    @invariant()
    def bounded(self):
        core = self.rig.core
        assert len(core.peers) <= MAX_PEERS
        assert len(core.arbiter._clients) <= MAX_PEERS
        st_ = core.status_counters()
        assert len(st_) <= core.counters.max_names + 40
        assert all(isinstance(v, int) and 0 <= v <= UINT64_MAX for v in st_.values())

    @precondition(lambda self: hasattr(self, "rig"))
    @invariant()
    def the_holder_is_a_known_peer(self):
        holder = self.rig.core.arbiter.state[1]
        assert holder is None or holder in self.rig.core.peers or holder in IDS


# derandomize: the same examples on every run and machine (CI reproducible); the search still covers the rules.
CoreMachine.TestCase.settings = settings(max_examples=50, stateful_step_count=30, deadline=None, derandomize=True,
                                         database=None, suppress_health_check=[HealthCheck.too_slow])
TestCoreMachine = CoreMachine.TestCase


@settings(max_examples=25, deadline=None, derandomize=True, database=None)
@given(burst=st.integers(1, 20), start=st.integers(5, 60), velocity=st.tuples(*[st.floats(-0.15, 0.15)] * 3),
       delay_ms=st.integers(0, 30), skew_ms=st.integers(-10_000, 10_000))
def test_no_clutch_slip_after_any_loss_burst_shorter_than_the_window(burst, start, velocity, delay_ms, skew_ms):
    """Hands lost for less than the silence timeout (here up to 20 at 90 Hz = 222 ms < 250 ms) while the hand
    moves: the set-point ends where the operator's hand maps (the clutch kept its anchor)."""
    r, op = Rig(), Operator("op-1", clock_offset_ns=skew_ms * MS)
    assert r.request("op-1", "engage").ok
    r.drive(op, 0.3, delay_ns=delay_ms * MS)
    f0, p0 = flange(r.q), op.position.copy()
    r.drive(op, 0.8, velocity=np.array(velocity), lose=set(range(start, start + burst)), heartbeats=False,
            delay_ns=delay_ms * MS)
    r.drive(op, 0.8, delay_ns=delay_ms * MS)
    assert r.core.clutch_anchors == 1 and r.core.following
    np.testing.assert_allclose(flange(r.q) - f0, op.position - p0, atol=1.5e-3)
