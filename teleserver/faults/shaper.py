"""In-software link shaper: delay, jitter, loss (independent and Gilbert bursts), duplication and reordering of
messages where a process hands them to Zenoh (publishers, `put`, `get`) or receives them (subscriber and
queryable callbacks).

- `LinkModel`: the seeded per-message decisions (no thread, no clock of its own); also used by the proxies.
- `LinkShaper`: a scheduler thread with a heap of (release time, seq, delivery); `wrap_callback`, `wrap_put`,
  `wrap_query`; counters; `close()`.
- `ShapedSession`: a `zenoh.Session` wrapper that routes the protocol's streams (operator, heartbeat, state,
  haptics, setpoint, camera, control) through one `LinkShaper` each; `TeleServer` and `TeleClient` take it as
  their `session=` unchanged.

Times are seconds on `time.monotonic()` unless a name says `_ms`.
"""

from __future__ import annotations

import heapq
import logging
import math
import random
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

STREAMS: tuple[str, ...] = ("operator", "heartbeat", "state", "haptics", "setpoint", "camera", "control")


@dataclass(frozen=True)
class ShaperConfig:
    """One direction of one link.

    delay_ms: base one-way delay [ms]. jitter_ms: a uniform extra in [-jitter_ms, +jitter_ms] [ms] (the total is
    kept >= 0). loss: probability [0, 1] that a message is lost. burst_len / burst_prob: Gilbert-style loss bursts:
    with probability burst_prob a message starts a burst in which every message is lost; each lost message ends
    the burst with probability 1 / burst_len (mean burst length burst_len messages). duplicate: probability that a
    message is delivered twice (the copy with its own jitter, never before the original). reorder: probability
    that a message is held back an extra reorder_ms [ms], so later ones overtake it. fifo: jitter alone keeps the
    order (a FIFO link, the default); False lets jitter reorder too (as netem does). seed: the random stream; the
    same seed and the same sequence of messages give the same decisions.
    """

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    burst_len: float = 0.0
    burst_prob: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_ms: float = 20.0
    fifo: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("delay_ms", "jitter_ms", "reorder_ms"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 60_000.0):
                raise ValueError(f"{name} must be in [0, 60000] ms, got {v}")
        for name in ("loss", "burst_prob", "duplicate", "reorder"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} is a probability in [0, 1], got {v}")
        if self.burst_prob > 0 and not (math.isfinite(self.burst_len) and self.burst_len >= 1):
            raise ValueError(f"burst_len must be >= 1 message when burst_prob > 0, got {self.burst_len}")

    @property
    def is_noop(self) -> bool:
        """True when the link changes nothing (messages can be delivered inline)."""
        return (self.delay_ms == 0 and self.jitter_ms == 0 and self.loss == 0 and self.burst_prob == 0
                and self.duplicate == 0 and self.reorder == 0)


@dataclass
class ShaperCounters:
    """submitted: messages offered; passed: deliveries made (duplicates included); dropped: lost messages;
    duplicated / reordered: messages so treated; delayed_max_ms: the longest submit-to-delivery time measured
    [ms]; errors: deliveries that raised; pending: deliveries scheduled, not made yet."""

    submitted: int = 0
    passed: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    delayed_max_ms: float = 0.0
    errors: int = 0
    pending: int = 0


class LinkModel:
    """Per-message decisions of one ShaperConfig. `decide(now)` returns the release times (same clock as `now`,
    seconds) of the copies to deliver: () lost, one, or two (duplicated). Not thread-safe: one caller at a time."""

    def __init__(self, config: ShaperConfig) -> None:
        self.config = config
        self._rng = random.Random(config.seed)
        self._in_burst = False
        self._last_release = -math.inf  # FIFO: no in-order message leaves before the previous one
        self.dropped = self.duplicated = self.reordered = 0

    def decide(self, now: float) -> tuple[float, ...]:
        c, r = self.config, self._rng
        # Always draw the same seven numbers per message: the decisions depend on the seed and the message index
        # only, never on timing.
        u_loss, u_burst, u_end, u_dup, u_reorder, j1, j2 = (r.random() for _ in range(7))
        if not self._in_burst and c.burst_prob > 0 and u_burst < c.burst_prob:
            self._in_burst = True
        if self._in_burst:
            lost = True
            if u_end < 1.0 / c.burst_len:  # each lost message ends the burst with p = 1 / mean length
                self._in_burst = False
        else:
            lost = u_loss < c.loss
        if lost:
            self.dropped += 1
            return ()
        t1 = self._release(now, j1)
        if u_reorder < c.reorder:
            self.reordered += 1
            t1 += c.reorder_ms / 1e3  # held back: later messages overtake it (the FIFO clock ignores it)
        else:
            t1 = self._fifo(t1)
        if u_dup >= c.duplicate:
            return (t1,)
        self.duplicated += 1
        return t1, self._fifo(max(self._release(now, j2), t1))

    def _release(self, now: float, u: float) -> float:
        c = self.config
        return now + max(0.0, c.delay_ms + (2.0 * u - 1.0) * c.jitter_ms) / 1e3

    def _fifo(self, t: float) -> float:
        if self.config.fifo:
            t = max(t, self._last_release)
            self._last_release = t
        return t


class _Payload:
    """Stands in for zenoh.ZBytes: the bytes captured when the message was received."""

    __slots__ = ("_data",)

    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data

    def to_string(self) -> str:
        return self._data.decode()

    def __bytes__(self) -> bytes:
        return self._data

    def __len__(self) -> int:
        return len(self._data)


@dataclass(frozen=True)
class ShapedSample:
    """Stands in for zenoh.Sample in a delayed delivery: `.payload.to_bytes()`, `.key_expr` (a str: callers use
    `str(sample.key_expr)`), `.kind` (the original zenoh.SampleKind), `.timestamp`, `.attachment`."""

    payload: _Payload
    key_expr: str
    kind: Any = None
    timestamp: Any = None
    attachment: _Payload | None = None

    @classmethod
    def capture(cls, sample: Any) -> "ShapedSample":
        att = getattr(sample, "attachment", None)
        return cls(payload=_Payload(bytes(sample.payload.to_bytes())), key_expr=str(sample.key_expr),
                   kind=getattr(sample, "kind", None), timestamp=getattr(sample, "timestamp", None),
                   attachment=None if att is None else _Payload(bytes(att.to_bytes())))


class LinkShaper:
    """Delays, drops, duplicates and reorders deliveries on one scheduler thread (started on first use).

    Deliveries run on the scheduler thread, in release-time order; an exception in one is logged and counted,
    and the next ones go on. A no-op config delivers inline on the caller's thread.
    """

    def __init__(self, config: ShaperConfig | None = None, name: str = "link") -> None:
        self.name = name
        self._cv = threading.Condition()
        self._heap: list[tuple[float, int, float, Callable[[], None], bool]] = []  # (release, seq, sent, fn, counted)
        self._seq = 0
        self._thread: threading.Thread | None = None
        self._closed = False
        self.stats = ShaperCounters()
        self.configure(config or ShaperConfig())

    def configure(self, config: ShaperConfig) -> None:
        """Change the link's behaviour from now on (messages already scheduled keep their release times)."""
        with self._cv:
            self.config = config
            self._model = LinkModel(config)

    # -- core ------------------------------------------------------------------------------------------------
    def submit(self, deliver: Callable[[], None]) -> int:
        """Offer one message: `deliver()` is called 0, 1 or 2 times later. Returns the number of copies."""
        now = time.monotonic()
        with self._cv:
            if self._closed:
                return 0
            self.stats.submitted += 1
            model = self._model
            inline = model.config.is_noop
            if not inline:
                d0, u0, r0 = model.dropped, model.duplicated, model.reordered
                times = model.decide(now)
                self.stats.dropped += model.dropped - d0
                self.stats.duplicated += model.duplicated - u0
                self.stats.reordered += model.reordered - r0
                for t in times:
                    self._push(t, now, deliver, counted=True)
        if inline:
            self._deliver(now, deliver)
            return 1
        return len(times)

    def later(self, delay_s: float, fn: Callable[[], None]) -> None:
        """Run `fn` on the scheduler thread after `delay_s` [s], outside the link model and its counters."""
        now = time.monotonic()
        with self._cv:
            if not self._closed:
                self._push(now + delay_s, now, fn, counted=False)

    def _push(self, t: float, now: float, fn: Callable[[], None], counted: bool) -> None:
        """Schedule fn at t (caller holds the lock); starts the thread on first use."""
        self._seq += 1
        heapq.heappush(self._heap, (t, self._seq, now, fn, counted))
        self.stats.pending += counted
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"shaper-{self.name}", daemon=True)
            self._thread.start()
        self._cv.notify()

    def _deliver(self, submitted: float, deliver: Callable[[], None]) -> None:
        try:
            deliver()
        except Exception:
            with self._cv:
                self.stats.errors += 1
            log.exception("shaped delivery on %s failed", self.name)
        finally:
            took_ms = (time.monotonic() - submitted) * 1e3
            with self._cv:
                self.stats.passed += 1
                self.stats.delayed_max_ms = max(self.stats.delayed_max_ms, took_ms)

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._closed and (not self._heap or self._heap[0][0] > time.monotonic()):
                    self._cv.wait(None if not self._heap else max(0.0, self._heap[0][0] - time.monotonic()))
                if self._closed:
                    return
                _, _, submitted, fn, counted = heapq.heappop(self._heap)
                self.stats.pending -= counted
            if counted:
                self._deliver(submitted, fn)
            else:
                try:
                    fn()
                except Exception:
                    log.exception("scheduled call on %s failed", self.name)

    def close(self) -> None:
        """Stop the thread; pending deliveries are discarded (counted as dropped)."""
        with self._cv:
            if self._closed:
                return
            self._closed = True
            self.stats.dropped += sum(1 for *_, counted in self._heap if counted)
            self.stats.pending = 0
            self._heap.clear()
            self._cv.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(2.0)

    def counters(self) -> dict[str, float]:
        with self._cv:
            return dict(vars(self.stats))

    # -- adapters --------------------------------------------------------------------------------------------
    def wrap_callback(self, cb: Callable[[Any], Any]) -> Callable[[Any], None]:
        """A subscriber callback whose samples go through the link. The sample's bytes and key are captured at
        once (Zenoh's sample is only valid during its callback); `cb` gets a ShapedSample (or the original
        sample itself when the link is a no-op)."""

        def shaped(sample: Any) -> None:
            if self.config.is_noop:
                self.submit(lambda: cb(sample))
                return
            captured = ShapedSample.capture(sample)
            self.submit(lambda: cb(captured))

        return shaped

    def wrap_put(self, put: Callable[..., Any]) -> Callable[..., None]:
        """A publisher's `put(payload, **kw)` through the link (payload bytes copied at call time)."""

        def shaped(payload: Any, *args: Any, **kw: Any) -> None:
            data = payload if isinstance(payload, (str, bytes)) else bytes(payload)
            self.submit(lambda: put(data, *args, **kw))

        return shaped

    def wrap_query(self, cb: Callable[[Any], Any], lost_hold_s: float = 30.0) -> Callable[[Any], None]:
        """A queryable callback through the link: delay or loss (a duplicate is answered once). The zenoh.Query
        object itself is handed on: it stays answerable until dropped. A lost query is held unanswered for
        `lost_hold_s` [s] before it is dropped, so the asker sees what a lost request looks like: no reply
        until its own timeout (dropping it at once would end the asker's replies at once)."""

        def shaped(query: Any) -> None:
            if self.config.is_noop:
                cb(query)
                return
            holder = [query]
            copies = self.submit(lambda: holder and cb(holder.pop()))  # a duplicate finds the list empty
            if copies == 0:
                self.later(lost_hold_s, holder.clear)

        return shaped


# ---------------------------------------------------------------------------------------- session wrapper
def stream_of(key: str, robot: str) -> str | None:
    """The stream name (one of STREAMS) of a protocol key expression of `robot` (wildcards as the server
    subscribes them included), or None for keys that are never shaped (status, liveliness, policy, recorder)."""
    prefix = f"tele/{robot}/"
    if not key.startswith(prefix):
        return None
    rest = key[len(prefix):]
    fixed = {"robot/state": "state", "glove/haptics": "haptics", "twin/setpoint": "setpoint"}
    if rest in fixed:
        return fixed[rest]
    # Keys naming their sender (`<base>/<client_id>`; the server declares `<base>/**`)
    per_client = {"operator/hand": "operator", "control/request": "control"}
    base, _, tail = rest.rpartition("/")
    if tail and base in per_client:
        return per_client[base]
    head = rest.split("/", 1)[0]
    return {"heartbeat": "heartbeat", "camera": "camera"}.get(head) if "/" in rest else None


class ShapedPublisher:
    """A zenoh.Publisher whose `put` goes through a LinkShaper; everything else is the publisher's own."""

    def __init__(self, publisher: Any, shaper: LinkShaper) -> None:
        self._pub = publisher
        self.put = shaper.wrap_put(publisher.put)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._pub, name)


class ShapedSession:
    """Wraps a zenoh.Session so that the protocol streams named in `links` ({stream: ShaperConfig}, see
    teleserver.faults.spec.parse_inject) go through a LinkShaper each, in whichever direction this process uses
    them: declared publishers and `put` (sending), subscriber callbacks (receiving), the control queryable
    (server) and control `get`s (client: the request's delay is waited out before asking; a lost request returns
    no reply after the timeout). Liveliness, status, info and everything else pass through. `close()` closes the
    shapers and the session."""

    def __init__(self, session: Any, links: Mapping[str, ShaperConfig], robot: str = "xarm7") -> None:
        unknown = sorted(set(links) - set(STREAMS))
        if unknown:
            raise ValueError(f"unknown stream(s) {unknown}; valid: {', '.join(STREAMS)}")
        self.session = session
        self.robot = robot
        self.shapers: dict[str, LinkShaper] = {s: LinkShaper(c, name=s) for s, c in links.items()}

    def _shaper(self, key: Any) -> LinkShaper | None:
        stream = stream_of(str(key), self.robot)
        return self.shapers.get(stream) if stream else None

    def declare_publisher(self, key: Any, *args: Any, **kw: Any) -> Any:
        pub = self.session.declare_publisher(key, *args, **kw)
        sh = self._shaper(key)
        return pub if sh is None else ShapedPublisher(pub, sh)

    def declare_subscriber(self, key: Any, handler: Any = None, *args: Any, **kw: Any) -> Any:
        sh = self._shaper(key)
        if sh is not None and callable(handler):
            handler = sh.wrap_callback(handler)
        elif sh is not None:
            log.warning("stream of %s not shaped: only callback subscribers can be", key)
        return self.session.declare_subscriber(key, handler, *args, **kw)

    def declare_queryable(self, key: Any, handler: Any = None, *args: Any, **kw: Any) -> Any:
        sh = self._shaper(key)
        if sh is not None and callable(handler):
            handler = sh.wrap_query(handler)
        return self.session.declare_queryable(key, handler, *args, **kw)

    def put(self, key: Any, payload: Any, *args: Any, **kw: Any) -> None:
        sh = self._shaper(key)
        if sh is None:
            return self.session.put(key, payload, *args, **kw)
        sh.wrap_put(lambda p, *a, **k: self.session.put(key, p, *a, **k))(payload, *args, **kw)
        return None

    def get(self, selector: Any, *args: Any, timeout: float | None = None, **kw: Any) -> Iterable[Any]:
        """A blocking `get`; on a shaped stream the request's delay is waited out here, a lost request waits
        for the timeout and returns no replies."""
        sh = self._shaper(selector)
        if timeout is not None:
            kw["timeout"] = timeout
        if sh is None or sh.config.is_noop:
            return self.session.get(selector, *args, **kw)
        wait_s = timeout if timeout is not None else 10.0
        done = threading.Event()
        if sh.submit(done.set) == 0:  # lost: the asker sees no reply within its timeout
            time.sleep(wait_s)
            return []
        if not done.wait(wait_s):
            return []
        return list(self.session.get(selector, *args, **kw))

    def counters(self) -> dict[str, int]:
        """`faults.<stream>.<counter>` for the server status (integers; delayed_max_ms rounded)."""
        out: dict[str, int] = {}
        for s, sh in self.shapers.items():
            for k, v in sh.counters().items():
                out[f"faults.{s}.{k}"] = int(round(v))
        return out

    def close(self) -> None:
        for sh in self.shapers.values():
            sh.close()
        self.session.close()

    def __getattr__(self, name: str) -> Any:  # only called for names not found on the wrapper
        if name in ("session", "shapers", "robot"):
            raise AttributeError(name)
        return getattr(self.session, name)

    def __enter__(self) -> "ShapedSession":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
