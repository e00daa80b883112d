"""Reading recordings, including truncated ones (a killed recorder), and `teleserver recover`.

The MCAP stream reader walks records front to back, so everything up to the last complete chunk of a truncated
file is readable; a seeking reader would need the summary a killed writer never wrote.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from mcap import records as R
from mcap.stream_reader import StreamReader


@dataclass(frozen=True)
class RecordedMessage:
    topic: str
    schema: str
    log_time_ns: int
    publish_time_ns: int
    data: dict[str, Any]


@dataclass
class Recording:
    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    messages: list[RecordedMessage] = field(default_factory=list)
    schemas: dict[str, dict[str, Any]] = field(default_factory=dict)  # title -> JSON schema
    channels: dict[str, str] = field(default_factory=dict)  # topic -> schema title
    complete: bool = False  # a footer was read: the writer finished cleanly
    truncated_error: str = ""  # why reading stopped early, for a truncated file

    def topic(self, name: str) -> list[RecordedMessage]:
        return [m for m in self.messages if m.topic == name]

    @property
    def topics(self) -> list[str]:
        return sorted(self.channels)


def _records(path: Path) -> Iterator[Any]:
    with open(path, "rb") as f:
        yield from StreamReader(f, validate_crcs=True).records


def read_recording(path: str | Path, topics: set[str] | None = None) -> Recording:
    """Everything readable in `path`; messages in file order (per topic, time order). Tolerates truncation."""
    path = Path(path)
    rec = Recording(path)
    schemas: dict[int, R.Schema] = {}
    channels: dict[int, R.Channel] = {}
    try:
        for r in _records(path):
            if isinstance(r, R.Schema):
                schemas[r.id] = r
                rec.schemas[r.name] = json.loads(r.data) if r.data else {}
            elif isinstance(r, R.Channel):
                channels[r.id] = r
                rec.channels[r.topic] = schemas[r.schema_id].name if r.schema_id in schemas else ""
            elif isinstance(r, R.Message):
                ch = channels.get(r.channel_id)
                if ch is None or (topics is not None and ch.topic not in topics):
                    continue
                rec.messages.append(RecordedMessage(ch.topic, rec.channels[ch.topic], r.log_time, r.publish_time,
                                                    json.loads(r.data)))
            elif isinstance(r, R.Metadata):
                rec.metadata[r.name] = dict(r.metadata)
            elif isinstance(r, R.Attachment):
                rec.attachments[r.name] = bytes(r.data)
            elif isinstance(r, R.Footer):
                rec.complete = True
    except Exception as e:  # a truncated tail: keep what came before it
        rec.truncated_error = f"{type(e).__name__}: {e}"
    return rec


@dataclass(frozen=True)
class RecoverReport:
    source: Path
    output: Path
    messages: int
    topics: dict[str, int]
    was_complete: bool
    truncated_error: str


def recover(path: str | Path, output: str | Path | None = None) -> RecoverReport:
    """Rewrite everything readable of `path` (e.g. after a crash) into a valid, indexed MCAP file.

    Default output: `<name>.recovered.mcap` beside the input. The recording's metadata gains a `recovery` entry.
    """
    from teleserver.recording.topics import Topic
    from teleserver.recording.writer import EpisodeWriter

    path = Path(path)
    out = Path(output) if output else path.with_suffix(".recovered.mcap")
    if out.resolve() == path.resolve():
        raise ValueError("recover writes a new file; give an output path other than the input")
    rec = read_recording(path)
    with open(out, "wb") as f:
        w = EpisodeWriter(f, out)
        for name, data in rec.metadata.items():
            w.metadata(name, data)
        for name, data in rec.attachments.items():
            w.attachment(name, "application/octet-stream" if not name.endswith(".urdf") else "application/xml",
                         data, 0)
        counts: dict[str, int] = {}
        for m in sorted(rec.messages, key=lambda m: m.log_time_ns):
            if m.schema in rec.schemas:
                w.use_schema(m.schema, rec.schemas[m.schema])  # keep the original schema
            w.write(Topic(m.topic, m.schema, ""), m.log_time_ns, m.data, m.publish_time_ns)
            counts[m.topic] = counts.get(m.topic, 0) + 1
        w.metadata("recovery", {"source": str(path), "was_complete": str(rec.complete),
                                "truncated_error": rec.truncated_error, "messages": str(len(rec.messages))})
        w.finish()
    return RecoverReport(path, out, len(rec.messages), counts, rec.complete, rec.truncated_error)
