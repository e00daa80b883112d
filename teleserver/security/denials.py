"""The router's report of refused traffic, read from Zenoh's own access-control log.

Zenoh does not hand denials to the application; its access-control interceptor logs its decisions at TRACE
(target `zenoh::net::routing::interceptor::access_control`), in three shapes:
- `ACL (ingress): caching permissions for `KEY` ...`, then one line per message kind, `ZID on SUBJECT is
  (un)authorized to KIND (FLOW) on KEY`: the evaluation of a newly declared key, not traffic. SUBJECT names the
  identity (`CertCommonName(..)+Username(..)`): we keep ZID -> identity.
- `Using cached result: ZID is unauthorized to KIND (FLOW) on KEY`: a real message, denied (ZID only).
- `ZID on SUBJECT is unauthorized to KIND (FLOW) on KEY` outside such a burst: a real message (queries), denied.
and, at INFO, a node that matches no subject at all (everything it sends is then denied, with no detail).
Refused connections come from other targets: the TLS link (WARN: no client certificate, a certificate of another
CA, a plain-TCP client) and the session establishment (DEBUG: no or a wrong user/password); the TLS link's DEBUG
line `Accepted TLS connection on ..: PEER. Common Name: CN.` says who tried.
`DenialLog.feed` counts real denials per (identity, message, flow, key) and refusals per reason, and returns a
line worth printing the first time a combination is seen (later ones are only counted, so a 120 Hz stream does
not flood the output).
"""

from __future__ import annotations

import re
import threading
from collections import Counter
from dataclasses import dataclass

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_THREAD = re.compile(r"ThreadId\((\d+)\)")
_CACHING = re.compile(r"ACL \((?P<flow>ingress|egress)\): caching permissions for `(?P<key>[^`]*)`")
_DECISION = re.compile(r"(?P<cached>Using cached result: )?(?P<zid>[0-9a-f]+)(?: on (?P<subject>\S+))? is "
                       r"(?P<verdict>unauthorized|authorized) to (?P<message>.+?) \((?P<flow>ingress|egress)\) "
                       r"on (?P<key>\S+)")
_UNMATCHED = re.compile(r"(?P<zid>[0-9a-f]+) did not match any configured ACL subject")
_ACCEPTED = re.compile(r"Accepted TLS connection on \S+: (?P<peer>\S+?)\.? Common Name: (?P<cn>[^.\s]*)")
_TLS_REFUSAL = re.compile(r"zenoh_link_tls::unicast: (?P<why>peer sent no certificates|invalid peer certificate: "
                          r"\w+|received fatal alert: \w+|received corrupt message[^.]*)")
_USRPWD_REFUSAL = re.compile(r"UsrPwd extension - Recv \w+\. (?P<why>Expected extension|Invalid password|.+?)\.? at ")
_FIELD = re.compile(r"(CertCommonName|Username)\(([^)]*)\)")
# What the interceptor logs as a message kind -> the ACL's name for it.
_KINDS = {"Put": "put", "Delete": "delete", "Query": "query", "Reply": "reply",
          "Declare Subscriber": "declare_subscriber", "Declare/Undeclare Subscriber": "declare_subscriber",
          "Declare Queryable": "declare_queryable", "Declare/Undeclare Queryable": "declare_queryable",
          "Declare/Undeclare Liveliness Token": "liveliness_token", "Liveliness Token": "liveliness_token",
          "Liveliness Query": "liveliness_query", "Declare Liveliness Subscriber": "declare_liveliness_subscriber"}


@dataclass(frozen=True)
class Denial:
    """One refused kind of traffic: who (certificate CN and/or username, else the Zenoh id), what, where."""

    who: str
    message: str
    flow: str
    key: str

    def describe(self) -> str:
        direction = "from" if self.flow == "ingress" else "to"
        return f"DENIED {self.message} on {self.key} {direction} {self.who} ({self.flow})"


def _who(zid: str, subject: str) -> str:
    """The identity in a SUBJECT like `Interface(lo)+CertCommonName(op)+Username(op)+Transport(Tls)+ZID`."""
    fields = dict(_FIELD.findall(subject))
    cn, user = fields.get("CertCommonName"), fields.get("Username")
    if cn and user and cn != user:
        return f"cert {cn}/user {user}"
    return cn or user or f"zid {zid}"


class DenialLog:
    """Thread-safe counters of denials and of nodes that match no subject (their Zenoh ids)."""

    def __init__(self) -> None:
        self.counts: Counter[Denial] = Counter()
        self.unmatched: list[str] = []
        self.refused: Counter[str] = Counter()  # refused connections, per reason
        self._peer: dict[str, str] = {}  # log thread -> the TLS peer it accepted last
        self.who: dict[str, str] = {}  # Zenoh id -> identity, learnt from evaluation lines
        self._burst: dict[str, tuple[str, str]] = {}  # log thread -> (flow, key) being evaluated
        self._lock = threading.Lock()

    def feed(self, line: str) -> str | None:
        """Parse one log line; a report line the first time a denial (or an unknown node) is seen, else None."""
        if not any(t in line for t in ("access_control", "zenoh_link_tls", "UsrPwd")):
            return None
        text = _ANSI.sub("", line)
        t = _THREAD.search(text)
        thread = t.group(1) if t else ""
        with self._lock:
            if (m := _CACHING.search(text)) is not None:
                self._burst[thread] = (m["flow"], m["key"])
                return None
            if (m := _DECISION.search(text)) is not None:
                if m["subject"]:
                    self.who[m["zid"]] = _who(m["zid"], m["subject"])
                if not m["cached"] and self._burst.get(thread) == (m["flow"], m["key"]):
                    return None  # evaluating a new key, not a message
                self._burst.pop(thread, None)
                if m["verdict"] != "unauthorized":
                    return None
                who = self.who.get(m["zid"], f"zid {m['zid']}")
                d = Denial(who, _KINDS.get(m["message"], m["message"]), m["flow"], m["key"])
                self.counts[d] += 1
                return d.describe() if self.counts[d] == 1 else None
            self._burst.pop(thread, None)
            if (m := _ACCEPTED.search(text)) is not None:
                self._peer[thread] = f"{m['peer']} (cert {m['cn']})"
                return None
            if (m := _USRPWD_REFUSAL.search(text)) is not None:
                why = {"Expected extension": "no user/password", "Invalid password": "wrong user/password"}.get(
                    m["why"], m["why"])
                return self._refuse(why, self._peer.pop(thread, "a peer"))
            if (m := _TLS_REFUSAL.search(text)) is not None:
                why = m["why"]
                if why.startswith("received corrupt message"):
                    why = "not TLS (a plain-TCP client?)"
                elif why.startswith("received fatal alert"):
                    why = f"the peer rejected our certificate ({why}: it trusts another CA?)"
                elif why.startswith("invalid peer certificate"):
                    why = f"{why} (not signed by this deployment's CA)"
                else:
                    why = "no client certificate"
                return self._refuse(why, "a TLS peer")
            if (m := _UNMATCHED.search(text)) is not None:
                self.unmatched.append(m["zid"])
                return f"DENIED everything from zid {m['zid']}: it matches no identity of the access-control rules"
        return None

    def _refuse(self, why: str, who: str) -> str:
        """Count a refused connection (the lock is held)."""
        self.refused[why] += 1
        return f"REFUSED a connection from {who}: {why}"

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def summary(self) -> list[str]:
        with self._lock:
            items = sorted(self.counts.items(), key=lambda kv: -kv[1])
            lines = [f"{n:8d} x {d.describe()}" for d, n in items]
            if self.unmatched:
                lines.append(f"{len(self.unmatched):8d} x a node that matches no identity (all its traffic denied)")
            lines += [f"{n:8d} x REFUSED a connection: {why}" for why, n in self.refused.most_common()]
        return lines
