"""What the control core knows of each peer: a bounded table, with clock-offset estimates per peer and stream.

A peer is one client id (an operator shim, a policy worker, a viewer). The table holds at most `max_peers`; a new
id beyond that evicts the peer heard from least recently, never one that is protected (the holder of control, the
policy in control). Whatever a peer's counters had counted is folded into the table's retired totals when it is
evicted, so the totals over all peers ever seen stay exact while the state stays bounded.

Times are the server's clock (time.time_ns() domain) unless a name says otherwise; a sender's `t_ns` is its own
clock.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Collection
from dataclasses import dataclass, field

import numpy as np

from teleserver.control.policy_source import PolicySource
from teleproto.messages import UINT64_MAX, OperatorHand, SequenceTracker


@dataclass(frozen=True)
class PeerTableConfig:
    """max_peers: client ids tracked at once. offset_window_s: the span [s] over which a peer's clock offset is the
    minimum of (arrival - sender t_ns). relearn_s: messages that keep arriving steadily (no gap longer than the
    freshness window) yet all late for this long mean the sender's clock was stepped back or the link's delay grew
    for good: the offset is learnt anew from them."""

    max_peers: int = 64
    offset_window_s: float = 30.0
    relearn_s: float = 2.0

    def __post_init__(self) -> None:
        if not 2 <= self.max_peers <= 4096:
            raise ValueError(f"max_peers must be in [2, 4096], got {self.max_peers}")
        if not 1.0 <= self.offset_window_s <= 3600:
            raise ValueError(f"offset_window_s must be in [1, 3600] s, got {self.offset_window_s}")
        if not 0.5 <= self.relearn_s <= self.offset_window_s:
            raise ValueError(f"relearn_s must be in [0.5, offset_window_s] s, got {self.relearn_s}")


class ClockOffset:
    """A sender's clock offset: the minimum of (arrival_ns - sent_t_ns) over the last `window_ns` of arrivals.

    The minimum is the offset between the two clocks plus the smallest one-way delay seen lately, so
    `sent_t_ns + offset` is when the message would have arrived on the fastest path: a message that waited in a
    stalled link or a backlog shows its true age, one that came the fastest way shows age 0. The window is long in
    time (30 s by default) and not counted in messages, so a backlog of any size delivered at once cannot push the
    fast samples from before the stall out of it. Skew between the clocks changes the offset slowly and the window
    follows it; a sender clock stepped forward is followed at once, one stepped back makes its messages look older
    (the safe direction: they are not applied) until `reset` (the core relearns after steady late arrivals).
    Memory is bounded: minima are kept per 1/32 of the window (at most 33 buckets).
    """

    BUCKETS = 32

    def __init__(self, window_ns: int = 30_000_000_000) -> None:
        if window_ns < self.BUCKETS:
            raise ValueError(f"window_ns must be >= {self.BUCKETS}")
        self.window_ns = int(window_ns)
        self._width = self.window_ns // self.BUCKETS
        self._buckets: deque[list[int]] = deque()  # [bucket index by arrival, min offset in it], oldest first
        self._min: int | None = None
        self.samples = 0

    def reset(self) -> None:
        self._buckets.clear()
        self._min = None

    def add(self, arrival_ns: int, sent_t_ns: int) -> int:
        """Add one sample; returns the current estimate [ns] (this sample included)."""
        off = int(arrival_ns) - int(sent_t_ns)
        b = int(arrival_ns) // self._width
        self.samples += 1
        if self._buckets and self._buckets[-1][0] >= b:  # same bucket (or an arrival clock that went back)
            last = self._buckets[-1]
            if off < last[1]:
                last[1] = off
        else:
            self._buckets.append([b, off])
        expired = False
        while self._buckets[0][0] < b - self.BUCKETS:
            self._buckets.popleft()
            expired = True
        if expired or self._min is None:
            self._min = min(x[1] for x in self._buckets)
        elif off < self._min:
            self._min = off
        return self._min

    @property
    def offset_ns(self) -> int | None:
        return self._min

    def to_server(self, sent_t_ns: int) -> int | None:
        """A sender timestamp on the server's clock (None before any sample)."""
        return None if self._min is None else int(sent_t_ns) + self._min


@dataclass
class HandSample:
    """The newest applicable hand of a peer. sent_ns: its t_ns on the server's clock (offset-corrected);
    pose: (4, 4) wrist pose in the robot base frame and hand_q: (6,) the hand's joints [rad], computed by the
    core when a tick first uses the sample (a flood of hands nobody follows costs no mapping)."""

    hand: OperatorHand
    sent_ns: int
    arrival_ns: int
    pose: np.ndarray | None = None
    hand_q: np.ndarray | None = None
    taken: bool = False  # a tick has used it


@dataclass
class Peer:
    client_id: str
    role: str
    first_arrival_ns: int
    last_arrival_ns: int
    hand_seq: SequenceTracker = field(default_factory=SequenceTracker)
    # One estimate per stream: hands and heartbeats may take paths of different constant delay (a WebXR page's
    # frames through its shim, the shim's own heartbeats), and a constant delay is not staleness.
    offset: ClockOffset = field(default_factory=ClockOffset)  # the hand stream
    hb_offset: ClockOffset = field(default_factory=ClockOffset)  # the heartbeat stream
    late_since_ns: dict[str, int] = field(default_factory=dict)  # per stream: first of an unbroken run of late ones
    hand: HandSample | None = None
    # Arrival of the first hand after a gap in this peer's hand stream longer than the freshness window: no hand
    # sent before it (a backlog delivered at once) is ever applied.
    gap_end_ns: int = 0
    last_hand_arrival_ns: int | None = None
    policy: PolicySource | None = None

    @property
    def seq(self) -> SequenceTracker:
        """The hand stream's tracker (the fault scenarios read it)."""
        return self.hand_seq

    @property
    def offset_ns(self) -> int | None:
        """The hand stream's clock-offset estimate [ns]."""
        return self.offset.offset_ns


_SEQ_FIELDS = ("lost", "jumps", "reordered", "duplicates", "restarts")


class PeerTable:
    def __init__(self, config: PeerTableConfig | None = None, on_evict: Callable[[str], None] | None = None) -> None:
        self.config = config or PeerTableConfig()
        self.on_evict = on_evict  # told the client id of each evicted peer (the arbiter forgets it too)
        self._peers: dict[str, Peer] = {}
        self.evicted = 0
        self.refused = 0
        self.retired = dict.fromkeys(_SEQ_FIELDS, 0)  # hand-stream counters of evicted peers

    def __len__(self) -> int:
        return len(self._peers)

    def __contains__(self, client_id: object) -> bool:
        return client_id in self._peers

    def get(self, client_id: str | None) -> Peer | None:
        return self._peers.get(client_id) if client_id is not None else None

    def peers(self) -> list[Peer]:
        return list(self._peers.values())

    def admit(self, client_id: str, role: str | None, arrival_ns: int,
              protected: Collection[str] = ()) -> Peer | None:
        """The peer for `client_id` (created if new: evicting the least recently heard unprotected peer when the
        table is full), its last arrival updated; None when the table is full of protected peers (refused).
        role None keeps a known peer's role ("operator" for a new one)."""
        p = self._peers.get(client_id)
        if p is None:
            if len(self._peers) >= self.config.max_peers and not self._evict_one(protected):
                self.refused = min(self.refused + 1, UINT64_MAX)
                return None
            cfg = self.config
            window_ns = int(cfg.offset_window_s * 1e9)
            p = Peer(client_id, role or "operator", arrival_ns, arrival_ns, offset=ClockOffset(window_ns),
                     hb_offset=ClockOffset(window_ns))
            self._peers[client_id] = p
        if role is not None:
            p.role = role
        p.last_arrival_ns = max(p.last_arrival_ns, arrival_ns)
        return p

    def _evict_one(self, protected: Collection[str]) -> str | None:
        candidates = [p for cid, p in self._peers.items() if cid not in protected]
        if not candidates:
            return None
        victim = min(candidates, key=lambda p: (p.last_arrival_ns, p.client_id))
        self.remove(victim.client_id)
        self.evicted = min(self.evicted + 1, UINT64_MAX)
        if self.on_evict is not None:
            self.on_evict(victim.client_id)
        return victim.client_id

    def remove(self, client_id: str) -> None:
        p = self._peers.pop(client_id, None)
        if p is not None:
            for k in _SEQ_FIELDS:
                self.retired[k] = min(self.retired[k] + getattr(p.hand_seq, k), UINT64_MAX)

    def hand_totals(self) -> dict[str, int]:
        """Hand-stream counters summed over every peer ever tracked (evicted ones included)."""
        out = dict(self.retired)
        for p in self._peers.values():
            for k in _SEQ_FIELDS:
                out[k] = min(out[k] + getattr(p.hand_seq, k), UINT64_MAX)
        return out
