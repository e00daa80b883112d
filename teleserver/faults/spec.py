"""`--inject SPEC`: which streams to shape, and how.

    SPEC    := STREAM ("; " STREAM)*
    STREAM  := NAME "=" ITEM ("," ITEM)*
    ITEM    := DELAY ["+-" JITTER]          e.g. 150ms+-40ms  (also "±"); a bare number is milliseconds
             | KEY "=" VALUE

    keys: delay=150ms  jitter=40ms  loss=5%  burst=LENxPROB (5x1%: Gilbert bursts of mean 5 messages, entered
          with probability 1%)  dup=1%  reorder=2%[@30ms] (held back 30 ms, default 20 ms)  fifo=1|0 (0: jitter
          may reorder, as netem does)  seed=N
    names: operator heartbeat state haptics setpoint camera control

Examples: `operator=150ms+-40ms,loss=5%`, `operator=50ms,dup=1%,reorder=2%,burst=5x1%; state=30ms`.
Percentages may also be written as fractions (`loss=0.05`). Durations take `us`, `ms` or `s`.
"""

from __future__ import annotations

import re

from teleserver.faults.shaper import STREAMS, ShaperConfig

KEYS: tuple[str, ...] = ("delay", "jitter", "loss", "burst", "dup", "reorder", "fifo", "seed")
_UNITS = {"us": 1e-3, "ms": 1.0, "s": 1e3}


class InjectSpecError(ValueError):
    """A malformed --inject SPEC; the message says which part and lists what is valid."""


def _duration_ms(text: str, what: str) -> float:
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*(us|ms|s)?\s*", text)
    if m is None:
        raise InjectSpecError(f"{what}: {text!r} is not a duration (e.g. 150ms, 0.2s, 500us)")
    return float(m.group(1)) * _UNITS[m.group(2) or "ms"]


def _probability(text: str, what: str) -> float:
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*(%?)\s*", text)
    if m is None:
        raise InjectSpecError(f"{what}: {text!r} is not a probability (e.g. 5% or 0.05)")
    p = float(m.group(1)) / (100.0 if m.group(2) else 1.0)
    if not 0.0 <= p <= 1.0:
        raise InjectSpecError(f"{what}: {text!r} is outside 0..100% (write 5% or 0.05)")
    return p


def _delay_item(text: str, fields: dict[str, object], where: str) -> None:
    parts = re.split(r"\+-|±|\+/-", text)
    if len(parts) > 2:
        raise InjectSpecError(f"{where}: {text!r}: one DELAY[+-JITTER] per stream")
    fields["delay_ms"] = _duration_ms(parts[0], f"{where} delay")
    if len(parts) == 2:
        fields["jitter_ms"] = _duration_ms(parts[1], f"{where} jitter")


def _key_item(key: str, value: str, fields: dict[str, object], where: str) -> None:
    w = f"{where} {key}"
    if key == "delay":
        fields["delay_ms"] = _duration_ms(value, w)
    elif key == "jitter":
        fields["jitter_ms"] = _duration_ms(value, w)
    elif key == "loss":
        fields["loss"] = _probability(value, w)
    elif key == "dup":
        fields["duplicate"] = _probability(value, w)
    elif key == "reorder":
        prob, _, extra = value.partition("@")
        fields["reorder"] = _probability(prob, w)
        if extra:
            fields["reorder_ms"] = _duration_ms(extra, w)
    elif key == "burst":
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*[xX*]\s*(.+)", value)
        if m is None:
            raise InjectSpecError(f"{w}: {value!r} must be LENxPROB, e.g. 5x1% (mean 5 messages, entered 1%)")
        fields["burst_len"] = float(m.group(1))
        fields["burst_prob"] = _probability(m.group(2), w)
    elif key == "fifo":
        if value.strip() not in ("0", "1"):
            raise InjectSpecError(f"{w}: {value!r} must be 1 (jitter keeps order) or 0 (jitter may reorder)")
        fields["fifo"] = value.strip() == "1"
    elif key == "seed":
        if not re.fullmatch(r"\s*-?[0-9]+\s*", value):
            raise InjectSpecError(f"{w}: {value!r} is not an integer")
        fields["seed"] = int(value)
    else:
        raise InjectSpecError(f"{where}: unknown key {key!r}; valid keys: {', '.join(KEYS)} "
                              "(or a leading DELAY[+-JITTER] such as 150ms+-40ms)")


def parse_link(items: str, where: str = "link", seed: int = 0) -> ShaperConfig:
    """One link's ShaperConfig from its ITEMs (the part after `STREAM=`, e.g. `150ms+-40ms,loss=5%`); `seed`
    unless the items give one. Raises InjectSpecError naming `where`."""
    fields: dict[str, object] = {"seed": seed}
    for item in (i.strip() for i in items.split(",")):
        if not item:
            raise InjectSpecError(f"{where}: empty item in {items!r}")
        key, eq, value = item.partition("=")
        if eq:
            _key_item(key.strip(), value, fields, where)
        else:
            _delay_item(item, fields, where)
    try:
        return ShaperConfig(**fields)  # type: ignore[arg-type]
    except ValueError as e:
        raise InjectSpecError(f"{where}: {e}") from e


def parse_inject(spec: str, seed: int = 0) -> dict[str, ShaperConfig]:
    """{stream name: ShaperConfig} from an --inject SPEC (see the module docstring). Streams without a `seed=`
    get one derived from `seed` and their name, so two streams never share a random sequence. An empty SPEC
    gives {}. Raises InjectSpecError."""
    out: dict[str, ShaperConfig] = {}
    for part in (p.strip() for p in spec.split(";")):
        if not part:
            continue
        name, eq, rest = part.partition("=")
        name = name.strip()
        if not eq or not rest.strip():
            raise InjectSpecError(f"{part!r}: expected STREAM=ITEMS, e.g. operator=150ms+-40ms,loss=5%; "
                                  f"streams: {', '.join(STREAMS)}")
        if name not in STREAMS:
            raise InjectSpecError(f"unknown stream {name!r}; valid streams: {', '.join(STREAMS)}")
        if name in out:
            raise InjectSpecError(f"stream {name!r} given twice")
        out[name] = parse_link(rest, where=name, seed=seed * 1009 + STREAMS.index(name) + 1)
    return out


def format_link(c: ShaperConfig) -> str:
    """The ITEMs text of one link (parse_link reads it back)."""
    items = [f"{c.delay_ms:g}ms" + (f"+-{c.jitter_ms:g}ms" if c.jitter_ms else "")]
    if c.loss:
        items.append(f"loss={c.loss * 100:g}%")
    if c.burst_prob:
        items.append(f"burst={c.burst_len:g}x{c.burst_prob * 100:g}%")
    if c.duplicate:
        items.append(f"dup={c.duplicate * 100:g}%")
    if c.reorder:
        items.append(f"reorder={c.reorder * 100:g}%@{c.reorder_ms:g}ms")
    if not c.fifo:
        items.append("fifo=0")
    items.append(f"seed={c.seed}")
    return ",".join(items)


def format_inject(links: dict[str, ShaperConfig]) -> str:
    """The SPEC text of `links` (what the server / client print at start); parse_inject reads it back."""
    return "; ".join(f"{name}={format_link(c)}" for name, c in links.items())


def describe(links: dict[str, ShaperConfig]) -> str:
    """One line for logs: what is injected where ("no faults injected" when empty)."""
    return format_inject(links) if links else "no faults injected"

