"""The control core: the server's tick logic as a deterministic state machine.

Inputs are events with the server-clock time they arrived (`arrival_ns`, time.time_ns() domain): raw samples on
the operator hand, heartbeat and policy action keys (`receive`), liveliness changes, control requests, and the
tick (`step(now_ns)`). Outputs are return values (the command and set-point of a tick, a control reply) and
`drain()`-ed records for the recorder. It owns no thread, socket or clock: the same inputs give the same outputs,
so every rule is testable in lockstep with a fake clock (tests/test_control_core*.py). The server
(teleserver/server/app.py) is a thin adapter that serialises calls under one lock.

Rules enforced here:
1. Nothing a peer sends raises: undecodable or invalid input is counted (bounded counters) and dropped.
2. Bounded state: at most `peers.max_peers` client ids are tracked (least recently heard evicted first, never the
   holder or the policy in control), counters are capped, per-peer statistics are summed in the status.
3. Freshness by the sender's clock: a message's send time on the server's clock is its `t_ns` plus the peer's
   clock-offset estimate, one per stream (min of arrival - t_ns over a window, peers.ClockOffset). A hand that
   waited longer than the operator silence timeout (the freshness window) is late: never applied and no sign of
   life. After a gap in a peer's hand stream longer than that window, no hand sent before the gap's end (the
   first arrival after it), nor at that instant, is applied: a backlog delivered at once is never replayed. The
   silence timeout counts from the arrival of the last fresh message.
4. No clutch slip from loss: while the holder's hands keep arriving within the window the clutch keeps its
   anchor, so after a loss burst shorter than the window the robot goes to where the operator's hand maps now. A
   longer gap releases the clutch; it re-anchors at the current set-point on the first fresh hand (resuming never
   moves toward where the hand went in the meantime).
5. Every command passes the safety filter (per-tick step bound, joint limits, workspace) from the previous
   command; every handover and resume starts at the current set-point (the clutch anchors there, a blend starts
   there).
6. Sequence numbers compare in serial-number arithmetic across the uint64 wrap; counters saturate.
7. Every peer speaks only as itself: a message that acts (hand, heartbeat, policy chunk, control / record / scene
   request) is accepted only when its key names the same client id as its payload (`.../<client_id>`); any other
   is counted (`rejected.identity.<stream>`) and dropped, and never moves the robot or changes who holds control.
   The router's access control lets each identity write only under its own ids, so a key's id is authenticated.
   A bad policy chunk is charged to the worker its key names: only that worker, if in control, is held.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from teleserver.control.arbitration import Arbiter, ArbiterConfig, Change
from teleserver.control.blend import Blend
from teleserver.control.peers import ClockOffset, HandSample, Peer, PeerTable, PeerTableConfig
from teleserver.control.policy_source import PolicySetpoint, PolicySource, PolicySourceConfig
from teleserver.control.safety import SafetyConfig, SafetyFilter
from teleproto.keys import parse_key, sender
from teleproto.messages import (
    ControlReply,
    ControlRequest,
    Heartbeat,
    OperatorHand,
    PolicyAction,
    ProtocolError,
    Sequencer,
    TwinSetpoint,
)
from teleserver.recording import topics
from teleserver.robot.transforms import matrix_to_quat
from teleserver.server.stats import Rolling
from teleproto.slots import Counters
from teleserver.twin.ik import TwinConfig, TwinIK
from teleserver.twin.mapping import Clutch, ClutchConfig, fingers_to_hand_q, openxr_to_robot, quat_xyzw_to_matrix

log = logging.getLogger(__name__)

STREAMS: tuple[str, ...] = ("operator_hand", "heartbeat", "policy_action")
# The stream tag of each kind of request, as keys.parse_key gives it and as the identity counters name it.
REQUESTS = {"control": "control_request", "record": "record_request", "scene": "scene_request"}


@dataclass(frozen=True)
class CoreConfig:
    """The control core's rules. rate_hz must equal twin.rate_hz and safety.rate_hz (their per-tick bounds).
    The freshness window of operator messages is arbiter.silence_timeout_s."""

    rate_hz: float = 120.0
    arbiter: ArbiterConfig = field(default_factory=ArbiterConfig)
    policy: PolicySourceConfig = field(default_factory=PolicySourceConfig)
    twin: TwinConfig = field(default_factory=TwinConfig)
    clutch: ClutchConfig = field(default_factory=ClutchConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    peers: PeerTableConfig = field(default_factory=PeerTableConfig)

    def __post_init__(self) -> None:
        if abs(self.twin.rate_hz - self.rate_hz) > 1e-9 or abs(self.safety.rate_hz - self.rate_hz) > 1e-9:
            raise ValueError("twin.rate_hz and safety.rate_hz must equal rate_hz (their step bounds use it)")

    @property
    def freshness_ns(self) -> int:
        return int(self.arbiter.silence_timeout_s * 1e9)


@dataclass(frozen=True)
class Record:
    """An item for the recorder (topic, message or dict, log time [ns] or None for the item's own)."""

    topic: topics.Topic
    item: object
    log_time_ns: int | None = None


class AppliedHand(NamedTuple):
    """A hand that moved the set-point this tick: its sender time (t_ns, sender clock; sent_ns, server clock) and
    arrival [ns]."""

    client_id: str
    seq: int
    t_ns: int
    sent_ns: int
    arrival_ns: int


@dataclass(frozen=True)
class TickOutput:
    """One tick's result. q: (13,) the command for the driver [rad] (after the safety filter); setpoint: the
    message to publish; source: the arbiter's source ("hold" when a policy fault held this tick); drove:
    "operator" | "policy" | None (holding still); hand: the new hand applied, if any; first_obs_t_ns: a policy
    chunk used for the first time: the observation it answers."""

    q: np.ndarray
    setpoint: TwinSetpoint
    source: str
    drove: str | None
    hand: AppliedHand | None
    first_obs_t_ns: int | None


class _Drive(NamedTuple):
    q: np.ndarray
    source: str
    drove: str | None
    first_obs_t_ns: int | None


def hand_pose_robot(hand: OperatorHand) -> np.ndarray:
    """The operator's wrist pose as a 4x4 in the robot base frame (change of basis for OpenXR input)."""
    if hand.frame == "openxr":
        return openxr_to_robot(hand.wrist_position, hand.wrist_quaternion)
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix(hand.wrist_quaternion)
    T[:3, 3] = hand.wrist_position
    return T


class ControlCore:
    def __init__(self, config: CoreConfig, q0: np.ndarray) -> None:
        self.config = config
        self.arbiter = Arbiter(config.arbiter)
        self.clutch = Clutch(config.clutch)
        self.safety = SafetyFilter(config.safety)
        self.twin = TwinIK(config.twin, q0=np.asarray(q0, dtype=float))
        self.peers = PeerTable(config.peers, on_evict=self.arbiter.forget)
        self.counters = Counters()
        self.tick = 0
        self._cmd = self.twin.q  # last command (13,) [rad]
        self._following = False
        self._control_seen: tuple[str, str | None, str] | None = None
        self._blend: Blend | None = None
        self._drove: str | None = None  # who produced the previous tick's set-point
        self._last_driver: str | None = None  # the last one that did (holds in between do not count)
        self._policy_since_ns: int | None = None
        self.scene_epoch_ns = 0  # chunks answering older observations are stale (a scene reset)
        self._setpoint_seq = Sequencer()
        self._changes_recorded = 0
        self._outbox: list[Record] = []
        self.applied_hands: deque[tuple[str, int]] = deque(maxlen=4096)  # (client_id, seq) of hands applied
        self.clutch_anchors = 0  # times the clutch anchored (engage, re-engage after a gap or a change)
        self.operator_one_way_ms = Rolling()  # arrival - sender t_ns (raw clocks; includes their offset)
        self.hand_age_ms = Rolling()  # arrival - offset-corrected send time (the queueing a hand saw)

    # -- state read by the adapter and tests ----------------------------------------------------------------
    @property
    def following(self) -> bool:
        """The holder's hand was followed on the last tick."""
        return self._following

    @property
    def command(self) -> np.ndarray:
        """The last command (13,) [rad] (a copy)."""
        return self._cmd.copy()

    def drain(self) -> list[Record]:
        """The records produced since the last drain (for the recorder)."""
        out, self._outbox = self._outbox, []
        return out

    # -- inputs ---------------------------------------------------------------------------------------------
    def receive(self, stream: str, key: str, payload: bytes, arrival_ns: int) -> None:
        """A sample on one of STREAMS (its key expression and raw payload). Never raises on what a peer sent. It
        counts only when the key names the payload's client id (`<base>/<client_id>`)."""
        try:
            if stream == "operator_hand":
                hand = OperatorHand.decode(payload)
                if self._same_sender(stream, key, hand.client_id):
                    self._on_hand(hand, arrival_ns)
            elif stream == "heartbeat":
                hb = Heartbeat.decode(payload)
                if self._same_sender(stream, key, hb.client_id):
                    self._on_heartbeat(hb, arrival_ns)
            elif stream == "policy_action":
                self._on_policy_action(sender(str(key), stream), payload, arrival_ns)
            else:
                raise ValueError(f"unknown stream {stream!r}; valid: {', '.join(STREAMS)}")
        except (ProtocolError, ValueError) as e:
            self._reject(stream if stream in STREAMS else "unknown", e)

    def identify(self, kind: str, key: str, client_id: str) -> str | None:
        """A request's identity check (kind: control, record or scene): None when its key names `client_id`, else
        the refusal's reason (counted as rejected.identity.<kind>)."""
        if self._same_sender(REQUESTS[kind], key, client_id, counter=kind):
            return None
        return (f"refused: the key {str(key)[:200]!r} does not name the request's client id {client_id!r} (send it on "
                f".../<client_id>: protocol version 2)")

    def _same_sender(self, stream: str, key: str, client_id: str, counter: str | None = None) -> bool:
        """The key names client_id; else counted (rejected.identity.<counter or stream>) and False."""
        if sender(str(key), stream) == client_id:
            return True
        self._impostor(counter or stream, key, client_id)
        return False

    def _impostor(self, stream: str, key: str, client_id: str) -> None:
        self.counters.add(f"rejected.identity.{stream}")
        self.counters.add("rejected")
        log.debug("dropped %s: key %s does not name its sender %s", stream, key, client_id)

    def liveliness(self, key: str, alive: bool, arrival_ns: int) -> None:
        """A liveliness token appeared (alive) or vanished on `key` (tele/<robot>/alive/<role>/<client_id>)."""
        info = parse_key(str(key))
        if info is None or info.stream != "liveliness" or len(info.args) != 2:
            return self._reject("liveliness", ValueError("unexpected token key"))
        role, client_id = info.args
        peer = self._admit(client_id, role, arrival_ns) if alive else self.peers.get(client_id)
        if peer is None:
            return self.counters.add("dropped.liveliness.unknown_peer" if not alive else "dropped.liveliness.full")
        change = self.arbiter.liveliness(client_id, role, alive, arrival_ns)
        self.counters.add("liveliness.appeared" if alive else "liveliness.vanished")
        if not alive:
            peer.hand_seq.reset()
            peer.hand = None  # that process is gone: its last hand is never applied
        if change is not None:
            log.warning("control: %s", change.reason)
        self._record_control_changes()

    def control_request(self, key: str, payload: bytes | None, arrival_ns: int) -> ControlReply:
        """A control query (its key expression and payload) -> the reply (never raises on what a peer sent). Only
        a request whose key names its client id (control/request/<client_id>) is considered."""
        try:
            if payload is None:
                raise ValueError("control request without payload")
            req = ControlRequest.decode(payload)
        except (ProtocolError, ValueError) as e:
            self._reject("control", e)
            source, holder, _ = self.arbiter.state
            return ControlReply(ok=False, action="", source=source, holder=holder,
                                reason=f"invalid request: {e}"[:1000], t_ns=arrival_ns)
        refusal = self.identify("control", key, req.client_id)
        if refusal is not None:
            source, holder, _ = self.arbiter.state
            return ControlReply(ok=False, action=req.action, source=source, holder=holder, reason=refusal[:1000],
                                t_ns=arrival_ns)
        self.counters.add("received.control")
        if self._admit(req.client_id, None, arrival_ns) is None and req.action != "hold":
            source, holder, _ = self.arbiter.state
            return ControlReply(ok=False, action=req.action, source=source, holder=holder, t_ns=arrival_ns,
                                reason=f"refused: {self.config.peers.max_peers} peers are tracked already")
        d = self.arbiter.request(req.client_id, req.action, req.source, arrival_ns)
        if d.ok and (req.action == "engage" or (req.action == "set_source" and req.source == "operator")):
            peer = self.peers.get(req.client_id)
            if peer is not None:  # only hands that arrive after the grant are followed (not a previous process')
                peer.hand = None
        log.info("control request %s/%s from %s: %s (%s)", req.action, req.source, req.client_id,
                 "ok" if d.ok else "refused", d.reason)
        self._record_control_changes()
        return ControlReply(ok=d.ok, action=d.action, source=d.source, holder=d.holder, reason=d.reason,
                            t_ns=arrival_ns)

    def hold(self, client_id: str, now_ns: int) -> None:
        """Hold now on behalf of `client_id` (a stop: never refused)."""
        self.arbiter.request(client_id, "hold", None, now_ns)
        self._record_control_changes()

    def reset(self, q0: np.ndarray, epoch_ns: int) -> None:
        """The robot was put at q0 (13,) [rad] (a scene reset at epoch_ns): twin, clutch, blend and every source
        start over from there; hands and chunks from before are never applied."""
        q = np.asarray(q0, dtype=float)
        self.twin.reset(q)
        self.clutch.disengage()
        self._following, self._control_seen = False, None
        self._cmd, self._blend, self._drove = self.twin.q, None, None
        self.scene_epoch_ns = epoch_ns
        for p in self.peers.peers():
            p.hand = None
            p.gap_end_ns = max(p.gap_end_ns, epoch_ns)
            if p.policy is not None:
                p.policy.reset()  # its chunks answer observations of the old scene

    # -- peers' messages ------------------------------------------------------------------------------------
    def _admit(self, client_id: str, role: str | None, arrival_ns: int) -> Peer | None:
        return self.peers.admit(client_id, role, arrival_ns, protected=self.arbiter.protected())

    def _reject(self, stream: str, err: Exception) -> None:
        self.counters.add(f"rejected.{stream}.{type(err).__name__}")
        self.counters.add("rejected")
        log.debug("dropped %s message: %s", stream, err)

    @staticmethod
    def _sent_ns(offset: ClockOffset, t_ns: int, arrival_ns: int) -> int:
        """A message's send time on the server's clock (the stream's offset estimate updated with it): <=
        arrival_ns."""
        return t_ns + offset.add(arrival_ns, t_ns)

    def _on_hand(self, hand: OperatorHand, arrival_ns: int) -> None:
        peer = self._admit(hand.client_id, "operator", arrival_ns)
        if peer is None:
            return self.counters.add("dropped.operator_hand.peer_table_full")
        if not peer.hand_seq.observe(hand.seq, hand.t_ns):  # a duplicate, or older than one already accepted
            return self.counters.add("dropped.operator_hand.stale")
        sent = self._sent_ns(peer.offset, hand.t_ns, arrival_ns)
        window = self.config.freshness_ns
        if peer.last_hand_arrival_ns is None or arrival_ns - peer.last_hand_arrival_ns > window:
            peer.gap_end_ns = arrival_ns  # a gap ended: nothing sent before now is ever applied
            peer.late_since_ns.pop("operator_hand", None)
        peer.last_hand_arrival_ns = arrival_ns
        self.counters.add("received.operator_hand")
        self.operator_one_way_ms.add((arrival_ns - hand.t_ns) / 1e6)
        self.hand_age_ms.add((arrival_ns - sent) / 1e6)
        self._outbox.append(Record(topics.OPERATOR_HAND, hand, arrival_ns))
        # Waited longer than the window, or sent before (or at) the end of a gap in this stream: what the hand did
        # then is not what it does now. Not applied; a late one is no sign of life (it never ends a hold). Late is
        # judged first: a run of late hands is what relearns a stepped-back clock.
        if arrival_ns - sent > window:
            return self._late(peer, "operator_hand", peer.offset, arrival_ns)
        peer.late_since_ns.pop("operator_hand", None)
        # A fresh message is a sign of life when it arrives: the silence timeout counts from the arrival of the
        # last fresh one (its age is already within the window), so a steady delay near the window never flaps.
        self.arbiter.seen(hand.client_id, "operator", arrival_ns)
        if sent <= peer.gap_end_ns:
            return self.counters.add("dropped.operator_hand.before_gap_end")
        if hand.client_id != self.arbiter.state[1]:
            self.counters.add("ignored.operator_hand_not_holder")  # kept as that peer's newest, never applied
        if peer.hand is not None and not peer.hand.taken:
            self.counters.add("hand.superseded")
        peer.hand = HandSample(hand, sent, arrival_ns)

    def _late(self, peer: Peer, stream: str, offset: ClockOffset, arrival_ns: int) -> None:
        """A late message (counted, dropped). Late without a break for `relearn_s` while arriving steadily is not
        a backlog (that comes at once, after a gap) but a sender clock stepped back or a slower link for good:
        the offset is learnt anew."""
        self.counters.add(f"dropped.{stream}.late")
        since = peer.late_since_ns.setdefault(stream, arrival_ns)
        if arrival_ns - since > self.config.peers.relearn_s * 1e9:
            offset.reset()
            del peer.late_since_ns[stream]
            self.counters.add("clock.offset_relearnt")

    def _on_heartbeat(self, hb: Heartbeat, arrival_ns: int) -> None:
        peer = self._admit(hb.client_id, hb.role, arrival_ns)
        if peer is None:
            return self.counters.add("dropped.heartbeat.peer_table_full")
        sent = self._sent_ns(peer.hb_offset, hb.t_ns, arrival_ns)
        self.counters.add("received.heartbeat")
        if arrival_ns - sent > self.config.freshness_ns:
            return self._late(peer, "heartbeat", peer.hb_offset, arrival_ns)
        peer.late_since_ns.pop("heartbeat", None)
        self.arbiter.seen(hb.client_id, hb.role, arrival_ns)
        self._record_control_changes()

    def _on_policy_action(self, worker: str | None, payload: bytes, arrival_ns: int) -> None:
        """An action chunk from the worker its key names (None: a key naming none). Validated, stale / out-of-order
        ones ignored; a bad one (undecodable, invalid, or claiming another worker's id) is charged to the key's
        worker: if that worker is the policy in control it is held (its control revoked, with the reason), and no
        other worker's control is ever touched."""
        try:
            msg = PolicyAction.decode(payload)
        except ProtocolError as e:
            self._reject("policy_action", e)
            if worker is not None:
                self._policy_fault(worker, f"undecodable action chunk ({e})", arrival_ns)
            return None
        if worker != msg.client_id:
            self._impostor("policy_action", worker or "", msg.client_id)
            if worker is not None:
                self._policy_fault(worker, f"an action chunk claiming to be from {msg.client_id}", arrival_ns)
            return None
        peer = self._admit(msg.client_id, "policy", arrival_ns)
        if peer is None:
            return self.counters.add("dropped.policy_action.peer_table_full")
        self.arbiter.seen(msg.client_id, "policy", arrival_ns)  # chunks are timed by obs_t_ns, the server's clock
        if msg.obs_t_ns < self.scene_epoch_ns:  # planned for the scene before the last reset
            return self.counters.add("dropped.policy_action.stale")
        if peer.policy is None:
            peer.policy = PolicySource(self.config.policy)
        offer = peer.policy.offer(msg, arrival_ns)
        if offer.kind == "accepted":
            self.counters.add("received.policy_action")
            self._outbox.append(Record(topics.POLICY_ACTION, msg, arrival_ns))
        elif offer.kind == "invalid":
            self.counters.add("rejected.policy_action.invalid")
            self.counters.add("rejected")
            log.debug("invalid action chunk from %s: %s", msg.client_id, offer.reason)
            self._policy_fault(msg.client_id, f"invalid action chunk ({offer.reason})", arrival_ns)
        else:
            self.counters.add(f"dropped.policy_action.{offer.kind}")

    def backend_fault(self, why: str, now_ns: int) -> None:
        """The robot backend cannot be commanded (a process died or stalled): hold, saying why. Like any fault
        hold it does not resume by itself (an operator engages again, a policy is granted again)."""
        self.counters.add("backend.faults")
        change = self.arbiter.fault_hold(f"robot backend: {why}"[:1000], now_ns)
        if change is not None:
            log.warning("control: %s", change.reason)
        self._record_control_changes()

    def _policy_fault(self, client_id: str, why: str, now_ns: int) -> None:
        """Hold if `client_id` is the policy in control (it misbehaved); any other worker's fault holds nothing."""
        pid = self.arbiter.policy
        if self.arbiter.state[0] != "policy" or client_id != pid:
            return
        change = self.arbiter.fault_hold(f"policy {pid}: {why}"[:1000], now_ns)
        if change is not None:
            self.counters.add("policy.fault_holds")
            log.warning("control: %s", change.reason)
        self._record_control_changes()

    # -- the tick -------------------------------------------------------------------------------------------
    def step(self, now_ns: int) -> TickOutput:
        """One control tick at now_ns: arbitration, mapping, IK, safety. Returns the command and set-point."""
        change = self.arbiter.check(now_ns)
        if change is not None:
            log.warning("control: %s", change.reason)
        self._record_control_changes()
        control = self.arbiter.state
        source, holder, _ = control
        peer = self.peers.get(holder)
        hs = peer.hand if peer is not None else None
        new = hs is not None and not hs.taken
        if hs is not None:
            hs.taken = True
        # The newest hand was fresh when it arrived (age within the window, sent after the last gap ended); the
        # stream is still flowing while the next one is due within the window of that arrival.
        fresh = (peer is not None and hs is not None and hs.sent_ns > peer.gap_end_ns
                 and now_ns - hs.arrival_ns <= self.config.freshness_ns)
        following = source == "operator" and fresh and hs is not None and hs.hand.engaged
        target = hand_q = None
        applied = None
        if following:
            assert hs is not None
            if hs.pose is None or hs.hand_q is None:
                hs.pose = hand_pose_robot(hs.hand)
                hs.hand_q = fingers_to_hand_q(hs.hand.flexion, hs.hand.thumb_abduction)
            pose = hs.pose
            if not self._following or control != self._control_seen:
                # Engage (or re-engage after a gap or any change of control): anchor at the current set-point.
                self.clutch.engage(pose, self.twin.flange_pose())
                self.clutch_anchors += 1
            target = self.clutch.target(pose)
            hand_q = hs.hand_q
            if new:
                h = hs.hand
                applied = AppliedHand(h.client_id, h.seq, h.t_ns, hs.sent_ns, hs.arrival_ns)
                self.applied_hands.append((h.client_id, h.seq))
        elif self._following:
            # Clutch released, hold, silence or a stale hand: freeze the set-point where it is.
            self.clutch.disengage()
            self.twin.reset(self.twin.q)
        self._following, self._control_seen = following, control
        drive = self._drive(self.twin.step(target, hand_q), source, following, now_ns)
        safe = self.safety.filter(self._cmd, drive.q)
        if drive.drove != "operator":
            if not np.array_equal(self.twin.q, safe.q):  # policy or hold: the twin is what the robot is told,
                self.twin.reset(safe.q)  # so an operator taking over anchors the clutch there
        elif safe.rejected or safe.clamped.any():
            # Keep the twin on what the robot is actually told; it keeps tracking the operator's target.
            self.twin.sync(safe.q)
        self._cmd = safe.q
        T = self.twin.flange_pose()
        # What moved this set-point, for the recording (DAgger trains on the operator's own ticks only); a command
        # the safety filter rejected held the set-point: nothing moved it.
        driver = "still" if safe.rejected else "handover" if self._blend is not None else drive.drove or "still"
        msg = TwinSetpoint(q=safe.q, source=drive.source, tick=self.tick, flange_position=T[:3, 3],
                           flange_quaternion=matrix_to_quat(T[:3, :3]), driver=driver,
                           seq=self._setpoint_seq.next(), t_ns=now_ns)
        self.tick += 1
        return TickOutput(safe.q.copy(), msg, drive.source, drive.drove, applied, drive.first_obs_t_ns)

    def _drive(self, q_twin: np.ndarray, source: str, following: bool, now_ns: int) -> _Drive:
        """The set-point wanted this tick: the twin's while the operator follows, the policy's chunk (interpolated
        at now) while the policy is the source, else the current set-point (hold still). When the source producing
        it changes to the policy, or from the policy back to the operator, it is blended from the current
        set-point over `policy.blend_s`. A policy fault (horizon exceeded, no chunk in time) holds here."""
        cfg = self.config.policy
        q, drove, first_obs = (q_twin, "operator", None) if following else (self._cmd, None, None)
        if source != "policy":
            self._policy_since_ns = None
        else:
            if self._policy_since_ns is None:
                self._policy_since_ns = now_ns
            pid = self.arbiter.policy
            peer = self.peers.get(pid)
            src = peer.policy if peer is not None else None
            sp = src.setpoint(now_ns) if src is not None else PolicySetpoint(None)
            fault = sp.fault
            if sp.q is None and not fault and now_ns - self._policy_since_ns > cfg.first_chunk_timeout_s * 1e9:
                fault = f"no action chunk covering now within {cfg.first_chunk_timeout_s:g} s of taking control"
            if fault:
                self.counters.add("policy.horizon_exceeded" if "horizon" in fault else "policy.no_chunk")
                self._policy_fault(pid, fault, now_ns)
                source = "hold"
            elif sp.q is not None:
                q, drove = sp.q, "policy"
                first_obs = sp.obs_t_ns if sp.first_use else None
        if drove is not None and drove != self._drove and (drove == "policy" or self._last_driver == "policy"):
            # A handover: start from where the robot is told to be now (operator -> policy, policy -> operator,
            # the policy resuming after a hold). Hold -> operator needs none: the clutch anchors at the set-point.
            self._blend = Blend(self._cmd, now_ns, cfg.blend_s) if cfg.blend_s > 0 else None
            self.counters.add(f"policy.handovers_to_{drove}")
        if drove is None or (self._blend is not None and self._blend.done(now_ns)):
            self._blend = None
        if self._blend is not None:
            q = self._blend.apply(q, now_ns)
        self._drove = drove
        self._last_driver = drove or self._last_driver
        return _Drive(q, source, drove, first_obs)

    def _record_control_changes(self) -> None:
        """Every change of control (engage, hold, take-over, ...) goes into the recording: interventions."""
        new = self.arbiter.change_count - self._changes_recorded
        if new <= 0:
            return
        changes: list[Change] = list(self.arbiter.changes)[-min(new, len(self.arbiter.changes)):]
        for c in changes:
            self._outbox.append(Record(topics.CONTROL, {"t_ns": c.t_ns, "source": c.source, "holder": c.holder,
                                                        "reason": c.reason}, c.t_ns))
        self._changes_recorded = self.arbiter.change_count

    # -- status ---------------------------------------------------------------------------------------------
    def status_counters(self) -> dict[str, int]:
        """The core's counters for the status (bounded: fixed names and sums over peers)."""
        out = self.counters.snapshot()
        out |= {f"safety.{k}": int(v) for k, v in vars(self.safety.counters).items()}
        for k, v in self.peers.hand_totals().items():
            out[f"seq.operator_hand.{k}"] = v
        holder = self.peers.get(self.arbiter.state[1])
        if holder is not None:
            for k in ("lost", "reordered", "duplicates"):
                out[f"seq.holder.{k}"] = getattr(holder.hand_seq, k)
        out["peers.tracked"] = len(self.peers)
        out["peers.evicted"] = self.peers.evicted
        out["peers.refused"] = self.peers.refused
        out["clutch.anchors"] = self.clutch_anchors
        for p in self.peers.peers():  # summed over workers
            if p.policy is not None:
                for kind, n in p.policy.counts.items():
                    out[f"policy.chunks_{kind}"] = out.get(f"policy.chunks_{kind}", 0) + n
        out["tick"] = self.tick
        return out


__all__ = ["AppliedHand", "ControlCore", "CoreConfig", "REQUESTS", "Record", "STREAMS", "TickOutput", "hand_pose_robot"]
