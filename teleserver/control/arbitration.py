"""Control arbitration: which source drives the set-point (operator | policy | hold), and who holds it.

Pure logic behind a lock, called from Zenoh's threads (control requests, liveliness) and from the 120 Hz tick
(watchdog). Times are time.time_ns() values passed in, so tests can drive the clock.

Rules:
- One operator holds control at a time. `engage` from another client is refused while the holder is alive (seen
  within the silence timeout and, if it declared one, its liveliness token present); a silent or vanished holder can
  be replaced.
- `hold` acts at once, from anyone (a stop button must never be refused). `release_hold` resumes the source that was
  active before, if it is still alive.
- `disengage` by the holder releases control (hold); while the policy drives, the policy drives on and nobody
  holds control (stopping it is `hold`). `set_source policy` needs a live policy worker and is allowed to the
  holder or when nobody holds control.
- Watchdog: the active source silent past `silence_timeout_s` (`policy_silence_timeout_s` for a policy worker) or
  its liveliness token gone -> hold, with the reason.
  Hold keeps the last set-point: the server's twin stops moving, nothing jumps.
- A hold caused by silence (a network stall) ends by itself when that same source is heard again (the server
  re-anchors the clutch on every change of control, so resuming never jumps). A requested hold, a disengage or a
  vanished token never resumes by itself; a vanished operator also stops being the holder, so its client engages
  again once it is back (TeleClient re-engages when the status names another holder or none).
- `fault_hold(reason)`: the server holds when the active source misbehaves (the policy's actions fail validation
  or run past their horizon); it never resumes by itself either, `release_hold` resumes that source.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

SOURCES: tuple[str, ...] = ("operator", "policy", "hold")
ACTIONS: tuple[str, ...] = ("engage", "disengage", "set_source", "hold", "release_hold")


@dataclass(frozen=True)
class ArbiterConfig:
    silence_timeout_s: float = 0.25  # operators: their hands or heartbeats
    # Policy workers: heartbeats at 10 Hz from a process busy with inference; their action chunks have a horizon
    # of their own (the policy source holds when the newest chunk runs out), so this only needs to catch a hung
    # worker whose token stays up.
    policy_silence_timeout_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("silence_timeout_s", "policy_silence_timeout_s"):
            v = getattr(self, name)
            if not 0.01 <= v <= 60:
                raise ValueError(f"{name} must be in [0.01, 60] s, got {v}")


@dataclass(frozen=True)
class Decision:
    ok: bool
    action: str
    source: str  # after the request
    holder: str | None  # operator client id in control, if any
    reason: str


@dataclass(frozen=True)
class Change:
    """A change of control, for the status and the recorder (interventions)."""

    t_ns: int
    source: str
    holder: str | None
    reason: str


@dataclass
class _Client:
    role: str
    last_seen_ns: int = 0
    token: bool = False  # liveliness token present now
    had_token: bool = False  # declared one at some point (clients without tokens rely on the timeout alone)


class Arbiter:
    def __init__(self, config: ArbiterConfig | None = None) -> None:
        self.config = config or ArbiterConfig()
        self._lock = threading.Lock()
        self._clients: dict[str, _Client] = {}
        self._source = "hold"
        self._holder: str | None = None
        self._policy: str | None = None
        self._before_hold: str | None = None
        self._hold_cause = "startup"  # "request" | "silence" | "vanished" | "released" | "fault" | "startup"
        self._reason = "startup: waiting for an operator to engage"
        self.changes: deque[Change] = deque(maxlen=1000)
        self.change_count = 0  # all changes ever (the deque keeps the last 1000)

    # -- observations from the network -----------------------------------------------------------------------
    def seen(self, client_id: str, role: str, now_ns: int) -> None:
        """Any valid message or heartbeat from `client_id`."""
        with self._lock:
            c = self._clients.setdefault(client_id, _Client(role))
            c.role = role
            silent_ms = (now_ns - c.last_seen_ns) / 1e6
            c.last_seen_ns = max(c.last_seen_ns, now_ns)
            if self._source == "hold" and self._hold_cause == "silence":
                prev = self._before_hold
                back = (prev == "operator" and client_id == self._holder) or (prev == "policy" and
                                                                              client_id == self._policy)
                if back and not (c.had_token and not c.token):
                    self._hold_cause = ""
                    self._set(prev, self._holder, f"{prev} {client_id} back after {silent_ms:.0f} ms of silence",
                              now_ns)

    def liveliness(self, client_id: str, role: str, alive: bool, now_ns: int) -> Change | None:
        """A liveliness token appeared (alive) or disappeared. Returns the resulting change of control, if any."""
        with self._lock:
            c = self._clients.setdefault(client_id, _Client(role))
            c.role, c.token = role, alive
            if alive:
                c.had_token = True
                c.last_seen_ns = max(c.last_seen_ns, now_ns)
                return None
            if (self._source == "hold" and self._hold_cause == "silence" and self._before_hold == "operator"
                    and client_id == self._holder):
                # Silent, then gone: the same as vanishing while driving (no resuming by itself, no holder).
                self._hold_cause = "vanished"
                self._set("hold", None, f"operator {client_id} vanished (liveliness token gone) while silent",
                          now_ns)
                return self.changes[-1]
            return self._check_locked(now_ns)

    def forget(self, client_id: str) -> bool:
        """Drop what is known of a client (the control core's peer table evicted it); never the holder or the
        policy in control. Returns whether it was dropped."""
        with self._lock:
            if client_id in (self._holder, self._policy if self._source == "policy" else None):
                return False
            return self._clients.pop(client_id, None) is not None

    def protected(self) -> set[str]:
        """Client ids whose state must be kept: the holder and the chosen policy worker."""
        with self._lock:
            return {c for c in (self._holder, self._policy) if c is not None}

    # -- requests ---------------------------------------------------------------------------------------------
    def request(self, client_id: str, action: str, source: str | None, now_ns: int) -> Decision:
        with self._lock:
            if action not in ACTIONS:
                return self._decide(False, action, f"unknown action {action!r}; valid: {', '.join(ACTIONS)}")
            if action == "hold" or (action == "set_source" and source == "hold"):
                if self._source != "hold":
                    self._before_hold = self._source
                self._hold_cause = "request"
                self._set("hold", self._holder, f"hold requested by {client_id}", now_ns)
                return self._decide(True, action, self._reason)
            if action == "release_hold":
                return self._release_hold(client_id, now_ns)
            if action == "disengage":
                if self._holder != client_id:
                    return self._decide(False, action, f"{client_id} does not hold control (holder: {self._holder})")
                if self._source == "policy":  # the holder leaves; the policy it chose drives on (stop = hold)
                    self._set("policy", None, f"{client_id} disengaged; policy {self._policy} drives on", now_ns)
                    return self._decide(True, action, self._reason)
                self._before_hold = None
                self._hold_cause = "released"
                self._set("hold", None, f"{client_id} disengaged", now_ns)
                return self._decide(True, action, self._reason)
            if action == "engage" or (action == "set_source" and source == "operator"):
                return self._engage(client_id, action, now_ns)
            if action == "set_source" and source == "policy":
                return self._to_policy(client_id, now_ns)
            return self._decide(False, action, f"unknown source {source!r}; valid: {', '.join(SOURCES)}")

    def _engage(self, client_id: str, action: str, now_ns: int) -> Decision:
        holder = self._holder
        if holder is not None and holder != client_id and self._alive(holder, now_ns):
            return self._decide(False, action, f"operator {holder} holds control; it must disengage first")
        c = self._clients.setdefault(client_id, _Client("operator"))
        c.last_seen_ns = max(c.last_seen_ns, now_ns)
        why = f"{client_id} engaged" if holder in (None, client_id) else f"{client_id} took over from gone {holder}"
        if self._source == "policy":  # an intervention: the recording marks who took control back from whom
            why = f"{why}, taking over from policy {self._policy}"
        self._set("operator", client_id, why, now_ns)
        return self._decide(True, action, why)

    def _to_policy(self, client_id: str, now_ns: int) -> Decision:
        if self._holder is not None and self._holder != client_id and self._alive(self._holder, now_ns):
            return self._decide(False, "set_source", f"operator {self._holder} holds control")
        live = sorted(cid for cid, c in self._clients.items() if c.role == "policy" and self._alive(cid, now_ns))
        if not live:
            return self._decide(False, "set_source", "no policy worker is alive")
        self._policy = live[0]
        self._set("policy", self._holder, f"policy {live[0]} in control (requested by {client_id})", now_ns)
        return self._decide(True, "set_source", self._reason)

    def _release_hold(self, client_id: str, now_ns: int) -> Decision:
        if self._source != "hold":
            return self._decide(False, "release_hold", f"not holding (source is {self._source})")
        prev = self._before_hold
        if prev == "operator" and self._holder is not None and self._alive(self._holder, now_ns):
            self._set("operator", self._holder, f"hold released by {client_id}", now_ns)
            return self._decide(True, "release_hold", self._reason)
        if prev == "policy" and self._policy is not None and self._alive(self._policy, now_ns):
            self._set("policy", self._holder, f"hold released by {client_id}", now_ns)
            return self._decide(True, "release_hold", self._reason)
        return self._decide(False, "release_hold", "nothing to resume: the previous source is gone; engage again")

    def fault_hold(self, reason: str, now_ns: int) -> Change | None:
        """Hold now because the active source misbehaved (e.g. the policy's actions failed validation or ran past
        their horizon). Like a requested hold it never resumes by itself; `release_hold` resumes that source.
        Returns the change (None if already holding)."""
        with self._lock:
            if self._source == "hold":
                return None
            self._before_hold = self._source
            self._hold_cause = "fault"
            self._set("hold", self._holder, reason, now_ns)
            return self.changes[-1]

    # -- watchdog ---------------------------------------------------------------------------------------------
    def check(self, now_ns: int) -> Change | None:
        """Hold if the active source went silent or lost its liveliness token. Returns the change, if any."""
        with self._lock:
            return self._check_locked(now_ns)

    def _check_locked(self, now_ns: int) -> Change | None:
        active = {"operator": self._holder, "policy": self._policy}.get(self._source)
        if active is None:
            return None
        c = self._clients.get(active)
        if c is not None and c.had_token and not c.token:
            why = f"{self._source} {active} vanished (liveliness token gone)"
            self._hold_cause = "vanished"
        elif c is None or now_ns - c.last_seen_ns > self._timeout_ns(c):
            silent_ms = (now_ns - (c.last_seen_ns if c else 0)) / 1e6
            why = f"{self._source} {active} silent for {silent_ms:.0f} ms"
            self._hold_cause = "silence"
        else:
            return None
        self._before_hold = self._source
        # A vanished operator no longer holds control: its client, once reconnected (a TCP reset, a route flap),
        # sees the holder cleared in the status and engages again, re-anchored; a stop button's hold keeps the
        # holder, so that client does not undo it. A vanished policy leaves the operator who chose it as holder.
        holder = None if self._hold_cause == "vanished" and self._source == "operator" else self._holder
        self._set("hold", holder, why, now_ns)
        return self.changes[-1]

    # -- helpers ------------------------------------------------------------------------------------------------
    def _alive(self, client_id: str, now_ns: int) -> bool:
        c = self._clients.get(client_id)
        if c is None or (c.had_token and not c.token):
            return False
        return now_ns - c.last_seen_ns <= self._timeout_ns(c)

    def _timeout_ns(self, c: _Client) -> float:
        cfg = self.config
        return (cfg.policy_silence_timeout_s if c.role == "policy" else cfg.silence_timeout_s) * 1e9

    def _set(self, source: str, holder: str | None, reason: str, now_ns: int) -> None:
        self._source, self._holder, self._reason = source, holder, reason
        self.changes.append(Change(now_ns, source, holder, reason))
        self.change_count += 1

    def _decide(self, ok: bool, action: str, reason: str) -> Decision:
        return Decision(ok, action, self._source, self._holder, reason)

    @property
    def policy(self) -> str | None:
        """The policy worker chosen by the last `set_source policy` (None before any)."""
        with self._lock:
            return self._policy

    @property
    def state(self) -> tuple[str, str | None, str]:
        """(source, holder, reason of the last change)."""
        with self._lock:
            return self._source, self._holder, self._reason
