"""Read a flight.mcap back into per-topic numpy columns.

Chunks are decompressed and their message records walked directly (faster than decoding every
message through the generic reader); all JSON messages of a topic are then decoded in one
``json.loads`` call.  Files without a summary section (cut short) are read sequentially up to the
last complete record; ``cf log recover`` rewrites them properly.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader

from groundstation.telemetry import topics as topic_names

_OP_MESSAGE = 0x05
_OP_CHANNEL = 0x04
_OP_SCHEMA = 0x03
_MSG_HEAD = struct.Struct("<HIQQ")


@dataclass
class TopicData:
    """All messages of one topic: ``log_time`` (ns), decoded ``messages`` (dicts)."""

    topic: str
    schema: str
    log_time: np.ndarray
    publish_time: np.ndarray
    messages: list[dict]
    _columns: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.messages)

    def column(self, name: str) -> np.ndarray:
        """Float column ``name`` (NaN where a message lacks it)."""
        if name not in self._columns:
            nan = float("nan")
            self._columns[name] = np.fromiter(
                (m.get(name, nan) for m in self.messages), dtype=float, count=len(self.messages))
        return self._columns[name]

    def has(self, name: str) -> bool:
        return any(name in m for m in self.messages[:50]) or (
            bool(self.messages) and name in self.messages[-1])

    def fields(self) -> list[str]:
        keys: dict[str, None] = {}
        for m in self.messages[:: max(1, len(self.messages) // 50)]:
            keys.update(dict.fromkeys(m))
        return list(keys)


@dataclass
class Flight:
    """A decoded recording: topics by name, drones in channel order."""

    path: str
    topics: dict[str, TopicData]
    drones: list[str]

    def get(self, drone: str, kind: str) -> TopicData | None:
        return self.topics.get(topic_names.drone_topic(drone, kind))

    @property
    def events(self) -> list[dict]:
        data = self.topics.get("/events")
        return [] if data is None else data.messages

    @property
    def start_ns(self) -> int:
        """Earliest log time of any message (the plots' zero)."""
        starts = [int(d.log_time.min()) for d in self.topics.values() if len(d)]
        return min(starts) if starts else 0


def _walk_chunk(data: bytes, wanted: set[int], out: dict[int, list]) -> None:
    pos, end = 0, len(data)
    unpack = _MSG_HEAD.unpack_from
    while pos + 9 <= end:
        op = data[pos]
        length = int.from_bytes(data[pos + 1:pos + 9], "little")
        body = pos + 9
        if body + length > end:
            return
        if op == _OP_MESSAGE:
            cid, _seq, log_t, pub_t = unpack(data, body)
            if cid in wanted:
                out[cid].append((log_t, pub_t, data[body + 22:body + length]))
        pos = body + length


def _records_tolerant(stream) -> Iterator:
    """StreamReader records, stopping quietly at a truncated tail."""
    try:
        yield from StreamReader(stream, record_size_limit=None).records
    except (McapError, EOFError, struct.error, ValueError, zstandard.ZstdError):
        return


def _collect(path: str, wanted_topics: set[str] | None):
    """(channels {id: Channel}, schemas {id: Schema}, raw {id: [(log, pub, data)]})."""
    with open(path, "rb") as stream:
        try:
            summary = make_reader(stream).get_summary()
        except (McapError, EOFError, struct.error, ValueError):
            summary = None
        if summary is not None and summary.chunk_indexes:
            channels, schemas = dict(summary.channels), dict(summary.schemas)
            wanted = {cid for cid, c in channels.items()
                      if wanted_topics is None or c.topic in wanted_topics}
            raw: dict[int, list] = {cid: [] for cid in wanted}
            decompress = zstandard.ZstdDecompressor()
            for index in summary.chunk_indexes:
                stream.seek(index.chunk_start_offset)
                chunk = next(iter(StreamReader(stream, skip_magic=True, emit_chunks=True).records))
                if not isinstance(chunk, Chunk):
                    continue
                data = _decompress(chunk, decompress)
                _walk_chunk(data, wanted, raw)
            return channels, schemas, raw
        stream.seek(0)
        channels, schemas, raw = {}, {}, {}
        for record in _records_tolerant(stream):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
                if wanted_topics is None or record.topic in wanted_topics:
                    raw.setdefault(record.id, [])
            elif isinstance(record, Message) and record.channel_id in raw:
                raw[record.channel_id].append((record.log_time, record.publish_time, record.data))
        return channels, schemas, raw


def _decompress(chunk: Chunk, decompress) -> bytes:
    if chunk.compression == "zstd":
        return decompress.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    if chunk.compression == "":
        return chunk.data
    raise McapError(f"unsupported chunk compression {chunk.compression!r}")


def read_flight(path: str, topics: Iterable[str] | None = None) -> Flight:
    """Decode ``path`` (all topics, or only ``topics``)."""
    wanted = None if topics is None else set(topics)
    channels, schemas, raw = _collect(str(path), wanted)
    data: dict[str, TopicData] = {}
    drones: list[str] = []
    for cid, channel in sorted(channels.items()):
        drone, _kind = topic_names.split_topic(channel.topic)
        if drone and drone not in drones:
            drones.append(drone)
        if cid not in raw:
            continue
        records = sorted(raw[cid], key=lambda r: r[0])
        messages = json.loads(b"[" + b",".join(r[2] for r in records) + b"]") if records else []
        schema = schemas.get(channel.schema_id)
        data[channel.topic] = TopicData(
            channel.topic, schema.name if schema else "",
            np.fromiter((r[0] for r in records), dtype=np.int64, count=len(records)),
            np.fromiter((r[1] for r in records), dtype=np.int64, count=len(records)),
            messages)
    return Flight(str(path), data, drones)
