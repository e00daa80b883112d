"""One episode = one MCAP file. Synchronous: the recorder thread calls it; nothing here runs on the event loop.

Crash tolerance: small chunks (256 KiB by default, ~0.1 s of two 480x640 JPEG streams) and a flush of the file
every `flush_period_s`, so a killed process loses at most the chunk in memory plus what was not flushed (well under
a second); `teleserver recover` rewrites the rest into a valid, indexed file.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, BinaryIO

from mcap.writer import CompressionType, Writer

from teleserver import __version__
from teleserver.recording.schemas import (COMPRESSED_IMAGE, FRAME_TRANSFORMS, STRING, dumps, infer_schema)
from teleserver.recording.topics import Topic

_WELL_KNOWN = {s["title"]: s for s in (COMPRESSED_IMAGE, FRAME_TRANSFORMS, STRING)}
PROFILE = ""  # plain MCAP with JSON channels (no ROS profile)
LIBRARY = f"haptic-act-teleop/{__version__}"


class EpisodeWriter:
    def __init__(self, stream: BinaryIO, path: Path, chunk_size: int = 256 * 1024, flush_period_s: float = 0.25):
        self.path = path
        self._stream = stream
        self._writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._flush_period = flush_period_s
        self._last_flush = time.monotonic()
        self.messages = 0
        self.bytes_in = 0
        self.finished = False

    def use_schema(self, title: str, schema: dict[str, Any]) -> None:
        """Register `schema` under `title` now (instead of inferring it from the first message)."""
        if title not in self._schemas:
            self._schemas[title] = self._writer.register_schema(title, "jsonschema", dumps(schema))

    def _channel(self, topic: Topic, first: dict[str, Any], description: str) -> int:
        cid = self._channels.get(topic.name)
        if cid is not None:
            return cid
        sid = self._schemas.get(topic.schema)
        if sid is None:
            schema = _WELL_KNOWN.get(topic.schema) or infer_schema(topic.schema, first, description)
            sid = self._writer.register_schema(topic.schema, "jsonschema", dumps(schema))
            self._schemas[topic.schema] = sid
        cid = self._writer.register_channel(topic.name, "json", sid, {"description": topic.description})
        self._channels[topic.name] = cid
        return cid

    def write(self, topic: Topic, log_time_ns: int, payload: dict[str, Any], publish_time_ns: int | None = None,
              description: str = "") -> None:
        """Append one JSON message. log_time: the server's clock when recorded; publish_time: the sender's."""
        cid = self._channel(topic, payload, description)
        data = dumps(payload)
        seq = self._seq.get(topic.name, 0)
        self._seq[topic.name] = seq + 1
        self._writer.add_message(cid, log_time_ns, data, publish_time_ns or log_time_ns, seq)
        self.messages += 1
        self.bytes_in += len(data)
        now = time.monotonic()
        if now - self._last_flush >= self._flush_period:
            self.flush()
            self._last_flush = now

    @property
    def by_topic(self) -> dict[str, int]:
        """Messages written so far per topic (they sum to `messages`)."""
        return dict(self._seq)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def attachment(self, name: str, media_type: str, data: bytes, t_ns: int) -> None:
        self._writer.add_attachment(t_ns, t_ns, name, media_type, data)

    def flush(self) -> None:
        self._stream.flush()

    def finish(self) -> None:
        """Write the summary (index, statistics) and close the file."""
        if self.finished:
            return
        self.finished = True
        self._writer.finish()
        self._stream.flush()
        self._stream.close()

    def abandon(self) -> None:
        """After a write error: close what can be closed, write nothing more (recover the file later)."""
        self.finished = True
        try:
            self._stream.close()
        except OSError:
            pass
