"""MCAP files of a proxgate cell: CAN frames and zenoh messages, with their JSON schemas.

Written by ``proxgate record``, read by ``proxgate replay`` and any MCAP tool (Foxglove,
``mcap`` CLI).  Layout of one file:

- one channel per zenoh key: topic = the key (``proxgate/ur10/proximity/3``),
  ``message_encoding`` ``json``, schema = that topic's JSON schema (``jsonschema``
  encoding, name ``proxgate.<topic>.v1``); the data is the payload exactly as received.
  A payload that is not JSON goes to a second channel of the same key with
  ``message_encoding`` ``application/octet-stream`` and no schema, so nothing is lost.
- one channel per CAN bus: topic ``can/<channel>``, schema ``proxgate.CanFrame``: a JSON
  object ``{"timestamp", "id", "dlc", "data": [bytes], "flags": {...}}``.
- topic ``proxgate/<robot>/alive`` (schema ``proxgate.Liveliness``): one message per
  liveliness change ``{"key", "process", "alive"}``.
- ``log_time``: receive time in ns since the epoch (the kernel timestamp of a CAN frame,
  the recorder's clock for zenoh); ``publish_time``: the payload's ``t_pub`` if any.
- a ``proxgate`` metadata record (robot, version, host, start) and the config file as an
  attachment, in every file of a rotated series.

Everything here is pure over its arguments (time comes in as ``log_time_ns``); the
recorder shell is ``proxgate/record.py``.
"""

from __future__ import annotations

import heapq
import json
import math
import struct
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import can
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from proxgate import __version__

JSON = "json"
RAW = "application/octet-stream"
CAN_SCHEMA_NAME = "proxgate.CanFrame"
LIVELINESS_SCHEMA_NAME = "proxgate.Liveliness"

# ---------------------------------------------------------------------------
# JSON schemas (docs/topics.md; consumers ignore unknown fields, so objects stay open)

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}
_STR = {"type": "string"}
_INT = {"type": "integer"}


def _vec(n: int) -> dict[str, Any]:
    return {"type": "array", "items": _NUM, "minItems": n, "maxItems": n}


def _envelope(title: str, props: dict[str, Any] | None = None,
              required: Sequence[str] = ()) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": {
            "v": {"type": "integer", "const": 1, "description": "schema version of the topic"},
            "seq": {**_INT, "description": "per publisher and key, +1 per message"},
            "t_pub": {**_NUM, "description": "publish time [s]"},
            **(props or {}),
        },
        "required": ["v", "seq", "t_pub", *required],
        "additionalProperties": True,
    }


HEALTH_STATES = ["unknown", "ok", "stale", "lost", "fault"]
TOPIC_SCHEMAS: dict[str, dict[str, Any]] = {
    "proximity": _envelope("proxgate proximity of one board", {
        "board": _INT, "t_rx": _NUM, "counter": _INT, "distance_mm": _NUM_OR_NULL,
        "material": {"enum": ["human", "metal", "none"]},
        "approach_speed_mm_s": _NUM, "cap_ff": _NUM, "ind_shift_ppm": _NUM,
        "sensor_flags": {"type": "array", "items": _STR},
        "health": {"enum": HEALTH_STATES},
    }, ["board", "distance_mm", "material", "health"]),
    "health": _envelope("proxgate health of one board", {
        "board": _INT, "state": {"enum": HEALTH_STATES}, "reason": _STR, "since": _NUM,
        "t_last_frame": _NUM_OR_NULL,
        "board_state": {"enum": ["boot", "operational", "fault", None]},
        "fw_version": {"type": ["string", "null"]}, "temperature_c": _NUM_OR_NULL,
        "board_errors": {"type": ["integer", "null"]},
    }, ["board", "state"]),
    "gateway/stats": _envelope("proxgate gateway statistics"),
    "gateway/command": _envelope("proxgate request for a board command frame"),
    "gateway/command_ack": _envelope("proxgate board's answer to a command", {
        "board": _INT, "command": _STR, "result": _STR,
    }, ["board", "command", "result"]),
    "state/joints": _envelope("proxgate measured joint state", {
        "t_meas": _NUM, "q": _vec(6), "qd": _vec(6), "source": _STR,
    }, ["t_meas", "q", "qd"]),
    "cmd/joint_velocity": _envelope("proxgate joint velocity command", {
        "qd": _vec(6), "algorithm": _STR, "mode": {"enum": ["run", "stopping", "stopped"]},
        "reason": _STR, "t_state": _NUM,
    }, ["qd", "mode", "t_state"]),
    "controller/status": _envelope("proxgate controller status"),
    "robot/status": _envelope("proxgate robot interface status"),
    "world/truth": _envelope("proxgate simulated ground truth per sensor", {
        "sensors": {"type": "object", "additionalProperties": {
            "type": "object", "properties": {
                "distance_mm": _NUM_OR_NULL,
                "material": {"enum": ["human", "metal", "plastic", "none"]}}}},
    }, ["sensors"]),
    "world/contacts": _envelope("proxgate simulated contacts"),
    "world/clearance": _envelope("proxgate simulated true clearance per obstacle", {
        "t_sim": _NUM,
        "clearance": {"type": "array", "items": {"type": "object", "properties": {
            "obstacle": _STR, "clearance_m": _NUM_OR_NULL,
            "link": {"type": ["string", "null"]}}}},
    }, ["clearance"]),
}
GENERIC_SCHEMA = _envelope("proxgate message (topic without a specific schema)")

CAN_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "CAN frame as received (python-can Message)",
    "type": "object",
    "properties": {
        "timestamp": {**_NUM, "description": "receive time [s since the epoch]"},
        "id": {**_INT, "minimum": 0, "maximum": 0x1FFFFFFF},
        "dlc": {**_INT, "minimum": 0, "maximum": 64},
        "data": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255},
                 "maxItems": 64},
        "flags": {"type": "object", "properties": {
            k: {"type": "boolean"}
            for k in ("extended", "remote", "error", "fd", "brs", "esi", "rx")}},
        "channel": {"type": ["string", "integer", "null"]},
    },
    "required": ["timestamp", "id", "dlc", "data", "flags"],
}

LIVELINESS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "liveliness token of a proxgate process appeared (alive) or went away",
    "type": "object",
    "properties": {"key": _STR, "process": _STR, "alive": {"type": "boolean"}},
    "required": ["key", "process", "alive"],
}


def topic_kind(key: str) -> str | None:
    """``proxgate/ur10/proximity/3`` -> ``proximity``; ``.../gateway/stats`` ->
    ``gateway/stats``; None for a key outside ``proxgate/<robot>/``."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != "proxgate":
        return None
    rest = parts[2:]
    if rest[0] in ("proximity", "health"):
        return rest[0]
    if rest[:2] in (["gateway", "command"], ["gateway", "command_ack"]):
        return "/".join(rest[:2])
    return "/".join(rest)


def schema_for_key(key: str) -> tuple[str, dict[str, Any]]:
    """The (name, JSON schema) recorded for a zenoh key."""
    kind = topic_kind(key)
    if kind in TOPIC_SCHEMAS:
        return f"proxgate.{kind.replace('/', '.')}.v1", TOPIC_SCHEMAS[kind]
    return "proxgate.message.v1", GENERIC_SCHEMA


def can_frame_to_json(msg: can.Message) -> dict[str, Any]:
    return {
        "timestamp": float(msg.timestamp),
        "id": int(msg.arbitration_id),
        "dlc": int(msg.dlc),
        "data": list(bytes(msg.data or b"")),
        "flags": {
            "extended": bool(msg.is_extended_id), "remote": bool(msg.is_remote_frame),
            "error": bool(msg.is_error_frame), "fd": bool(msg.is_fd),
            "brs": bool(msg.bitrate_switch), "esi": bool(msg.error_state_indicator),
            "rx": bool(msg.is_rx),
        },
        "channel": msg.channel if isinstance(msg.channel, (str, int)) else None,
    }


def can_frame_from_json(d: dict[str, Any]) -> can.Message:
    f = d.get("flags", {})
    return can.Message(
        timestamp=float(d["timestamp"]), arbitration_id=int(d["id"]),
        is_extended_id=bool(f.get("extended", False)),
        is_remote_frame=bool(f.get("remote", False)),
        is_error_frame=bool(f.get("error", False)), is_fd=bool(f.get("fd", False)),
        bitrate_switch=bool(f.get("brs", False)),
        error_state_indicator=bool(f.get("esi", False)), is_rx=bool(f.get("rx", True)),
        dlc=int(d["dlc"]), data=bytes(d["data"]), channel=d.get("channel"),
        check=False,
    )


def _ns(t: float) -> int:
    return max(0, int(round(t * 1e9)))


def utc_stamp(t_ns: int) -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(t_ns / 1e9))


# ---------------------------------------------------------------------------
# Writing


_MSG_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8  # opcode, length, channel, sequence, two times
_INDEX_ENTRY = 16  # message index entry (time, offset) written after each chunk


def _schema_of(topic: str, encoding: str) -> tuple[str, dict[str, Any]] | None:
    """The (name, JSON schema) of a channel; None for raw channels."""
    if encoding == RAW:
        return None
    if topic.startswith("can/"):
        return CAN_SCHEMA_NAME, CAN_SCHEMA
    if topic.endswith("/alive"):
        return LIVELINESS_SCHEMA_NAME, LIVELINESS_SCHEMA
    return schema_for_key(topic)


def _schema_bytes(name: str, schema: dict[str, Any]) -> int:
    return len(json.dumps(schema, sort_keys=True)) + len(name) + len("jsonschema") + 24


def _channel_bytes(topic: str, encoding: str, meta: dict[str, str]) -> int:
    return 32 + len(topic) + len(encoding) + sum(len(k) + len(v) + 8 for k, v in meta.items())


@dataclass
class _OpenFile:
    path: Path
    stream: IO[bytes]
    writer: Writer
    start_ns: int
    schemas: dict[str, int] = field(default_factory=dict)
    channels: dict[tuple[str, str], int] = field(default_factory=dict)
    messages: int = 0
    pending: int = 0  # bytes in the open chunk (uncompressed), not yet in the stream
    last_tell: int = 0
    summary_bytes: int = 600  # statistics, offsets, footer, magic; grows with content


class McapRecorder:
    """Write CAN frames and zenoh messages to MCAP files, rotating by size or time.

    ``directory`` / ``name``: rotated files are ``<name>-<UTC start>-<index>.mcap``
    (``index`` from 0000, the start is the first message's log time); ``single_file``
    writes exactly that path instead (no rotation).  ``max_bytes``: a file is closed
    before it would grow beyond this size (summary included; a file holds at least one
    message); ``max_seconds``: a file is closed once its messages span this long.
    Existing files are never overwritten.
    """

    def __init__(self, directory: str | Path = ".", name: str = "proxgate", *,
                 single_file: str | Path | None = None, max_bytes: int | None = None,
                 max_seconds: float | None = None, compression: str = "zstd",
                 chunk_size: int | None = None, metadata: dict[str, str] | None = None,
                 attachments: Sequence[tuple[str, str, bytes]] = ()):
        if single_file is not None and (max_bytes or max_seconds):
            raise ValueError("a single output file cannot rotate: give a directory instead")
        if max_bytes is not None and max_bytes < 4096:
            raise ValueError(f"max_bytes must be at least 4096, got {max_bytes}")
        if max_seconds is not None and not (max_seconds > 0 and math.isfinite(max_seconds)):
            raise ValueError(f"max_seconds must be a positive number, got {max_seconds}")
        try:
            self._compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                                 "none": CompressionType.NONE}[compression]
        except KeyError:
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}"
                             ) from None
        self.directory = Path(directory)
        self.name = name
        self.single_file = Path(single_file) if single_file is not None else None
        self.max_bytes = max_bytes
        self.max_seconds = max_seconds
        default_chunk = 1 << 20
        if max_bytes:
            default_chunk = min(default_chunk, max(1024, max_bytes // 8))
        self.chunk_size = chunk_size or default_chunk
        self.metadata = dict(metadata or {})
        self.attachments = list(attachments)
        self.files: list[Path] = []
        self.counts: dict[str, int] = {}
        self.raw_payloads = 0  # zenoh payloads that were not JSON (kept on a raw channel)
        self._cur: _OpenFile | None = None
        self._index = 0
        self._closed = False

    # --- public API

    def write_zenoh(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """One zenoh sample as received: JSON payloads on the key's channel, others raw."""
        data = bytes(payload)
        publish_ns = log_time_ns
        encoding = JSON
        try:
            msg = json.loads(data)
            t_pub = msg.get("t_pub") if isinstance(msg, dict) else None
            if isinstance(t_pub, (int, float)) and not isinstance(t_pub, bool) \
                    and math.isfinite(t_pub) and t_pub >= 0:
                publish_ns = _ns(t_pub)
        except (ValueError, UnicodeDecodeError):
            encoding = RAW
            self.raw_payloads += 1
        self._write(key, encoding, data, log_time_ns, publish_ns)

    def write_can(self, frame: can.Message, bus: str, log_time_ns: int | None = None) -> None:
        """One CAN frame; ``log_time_ns`` defaults to the frame's own timestamp."""
        t = log_time_ns if log_time_ns is not None else _ns(frame.timestamp)
        data = json.dumps(can_frame_to_json(frame), separators=(",", ":")).encode()
        self._write(f"can/{bus}", JSON, data, t, t)

    def write_liveliness(self, key: str, alive: bool, log_time_ns: int) -> None:
        parts = key.split("/")
        topic = "/".join(parts[:2] + ["alive"]) if len(parts) >= 3 else "proxgate/alive"
        data = json.dumps({"key": key, "process": parts[-1], "alive": bool(alive)},
                          separators=(",", ":")).encode()
        self._write(topic, JSON, data, log_time_ns, log_time_ns)

    def flush(self) -> None:
        """End the open chunk and push it to the file: a crash loses nothing before this."""
        if self._cur is not None:
            self._cur.writer.flush()
            self._sync_size(self._cur)

    def close(self) -> list[Path]:
        """Finish the open file (summary, footer); returns every file written."""
        if not self._closed:
            self._finish()
            self._closed = True
        return list(self.files)

    @property
    def current_file(self) -> Path | None:
        return self._cur.path if self._cur else None

    # --- internals

    def _write(self, topic: str, encoding: str, data: bytes, log_ns: int, pub_ns: int) -> None:
        if self._closed:
            raise ValueError("recorder is closed")
        log_ns = max(0, int(log_ns))
        cur = self._cur
        if cur is not None and cur.messages > 0 and \
                self._should_rotate(cur, topic, encoding, data, log_ns):
            self._finish()
            cur = None
        if cur is None:
            cur = self._open(log_ns)
        chan = self._channel(cur, topic, encoding)
        seq = self.counts.get(topic, 0)
        cur.writer.add_message(channel_id=chan, log_time=log_ns, data=data,
                               publish_time=max(0, int(pub_ns)), sequence=seq & 0xFFFFFFFF)
        self.counts[topic] = seq + 1
        cur.messages += 1
        cur.pending += _MSG_OVERHEAD + len(data) + _INDEX_ENTRY
        self._sync_size(cur)

    def _size(self, cur: _OpenFile) -> int:
        return cur.last_tell + cur.pending + cur.summary_bytes

    def _should_rotate(self, cur: _OpenFile, topic: str, encoding: str, data: bytes,
                       log_ns: int) -> bool:
        if self.max_seconds is not None and log_ns - cur.start_ns >= self.max_seconds * 1e9:
            return True
        if self.max_bytes is not None:
            extra = _MSG_OVERHEAD + len(data) + _INDEX_ENTRY
            if (topic, encoding) not in cur.channels:
                extra += 2 * _channel_bytes(topic, encoding, self._channel_meta(topic))
                sch = _schema_of(topic, encoding)
                if sch is not None and sch[0] not in cur.schemas:
                    extra += 2 * _schema_bytes(*sch)
            return self._size(cur) + extra > self.max_bytes
        return False

    def _sync_size(self, cur: _OpenFile) -> None:
        tell = cur.stream.tell()
        if tell != cur.last_tell:  # a chunk went out: what was pending is in the stream now
            cur.summary_bytes += 100  # its chunk index in the summary
            cur.last_tell = tell
            cur.pending = 0

    def _open(self, log_ns: int) -> _OpenFile:
        if self.single_file is not None:
            if self.files:
                raise ValueError("single-file recorder cannot open a second file")
            path = self.single_file
        else:
            path = self.directory / f"{self.name}-{utc_stamp(log_ns)}-{self._index:04d}.mcap"
        path.parent.mkdir(parents=True, exist_ok=True)
        stream = open(path, "xb")  # never overwrite a recording
        writer = Writer(stream, chunk_size=self.chunk_size, compression=self._compression)
        writer.start(profile="", library=f"proxgate/{__version__}")
        meta = {**self.metadata, "file_index": str(self._index),
                "file_start_ns": str(log_ns)}
        writer.add_metadata("proxgate", meta)
        for name, media_type, blob in self.attachments:
            writer.add_attachment(create_time=log_ns, log_time=log_ns, name=name,
                                  media_type=media_type, data=blob)
        self._index += 1
        self.files.append(path)
        cur = _OpenFile(path=path, stream=stream, writer=writer, start_ns=log_ns)
        cur.last_tell = stream.tell()
        cur.summary_bytes += sum(len(b) + len(n) + 64 for n, _, b in self.attachments) // 50
        cur.summary_bytes += 64 + sum(len(k) + len(v) + 8 for k, v in meta.items())
        self._cur = cur
        return cur

    def _channel_meta(self, topic: str) -> dict[str, str]:
        return {"robot": self.metadata.get("robot", "")} if topic.startswith("proxgate/") \
            else {}

    def _channel(self, cur: _OpenFile, topic: str, encoding: str) -> int:
        ck = (topic, encoding)
        if ck in cur.channels:
            return cur.channels[ck]
        sid = 0
        sch = _schema_of(topic, encoding)
        if sch is not None:
            name, schema = sch
            if name not in cur.schemas:
                blob = json.dumps(schema, sort_keys=True).encode()
                cur.schemas[name] = cur.writer.register_schema(name, "jsonschema", blob)
                cur.pending += _schema_bytes(name, schema)
                cur.summary_bytes += _schema_bytes(name, schema)
            sid = cur.schemas[name]
        meta = self._channel_meta(topic)
        cid = cur.writer.register_channel(topic, encoding, sid, meta)
        cur.channels[ck] = cid
        size = _channel_bytes(topic, encoding, meta)
        cur.pending += size
        cur.summary_bytes += size + 10  # its entry in the statistics too
        return cid

    def _finish(self) -> None:
        cur, self._cur = self._cur, None
        if cur is None:
            return
        try:
            cur.writer.finish()
            cur.stream.flush()
        finally:
            cur.stream.close()


# ---------------------------------------------------------------------------
# Reading


@dataclass(frozen=True)
class Record:
    """One message of a recording, with its channel's topic, encoding and schema name."""

    topic: str
    encoding: str
    schema: str | None
    log_time_ns: int
    publish_time_ns: int
    data: bytes

    @property
    def log_time(self) -> float:
        return self.log_time_ns / 1e9


@dataclass(frozen=True)
class ZenohRecord:
    """A zenoh sample as recorded: ``payload`` is exactly what was on the wire."""

    key: str
    payload: bytes
    log_time: float
    publish_time: float
    encoding: str

    def json(self) -> Any:
        return json.loads(self.payload)


def mcap_files(paths: str | Path | Iterable[str | Path]) -> list[Path]:
    """A file, a directory (its ``*.mcap`` in name order: start time, index) or a list."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(sorted(p.glob("*.mcap")))
        elif p.is_file():
            out.append(p)
        else:
            raise FileNotFoundError(f"no MCAP file or directory {p}")
    return out


def _file_records(path: Path) -> Iterator[tuple[int, int, Record]]:
    """One file's messages in log-time order.  A file whose writer was killed (no summary)
    is read linearly up to its last complete chunk."""
    def rec(schema: Schema | None, ch: Channel, m: Message) -> Record:
        return Record(ch.topic, ch.message_encoding, schema.name if schema else None,
                      m.log_time, m.publish_time, bytes(m.data))

    with open(path, "rb") as f:
        try:
            reader = SeekingReader(f)
            if reader.get_summary() is not None:
                for i, (s, ch, m) in enumerate(reader.iter_messages(log_time_order=True)):
                    yield m.log_time, i, rec(s, ch, m)
                return
        except (McapError, struct.error, ValueError, OSError):
            pass
    out: list[tuple[int, int, Record]] = []
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        try:
            for r in StreamReader(f, skip_magic=False).records:
                if isinstance(r, Schema):
                    schemas[r.id] = r
                elif isinstance(r, Channel):
                    channels[r.id] = r
                elif isinstance(r, Message) and r.channel_id in channels:
                    ch = channels[r.channel_id]
                    out.append((r.log_time, len(out), rec(schemas.get(ch.schema_id), ch, r)))
        except (McapError, struct.error, ValueError, EOFError):
            pass  # truncated tail: everything before it is kept
    out.sort(key=lambda x: (x[0], x[1]))
    yield from out


def iter_records(paths: str | Path | Iterable[str | Path],
                 topics: Sequence[str] | None = None) -> Iterator[Record]:
    """Every message of the files, merged in log-time order across files; ``topics``
    filters by topic pattern (zenoh-style: ``*`` one chunk, ``**`` any number)."""
    def keyed(fi: int, path: Path) -> Iterator[tuple[tuple[int, int, int], Record]]:
        for t, i, r in _file_records(path):
            yield (t, fi, i), r

    its = [keyed(fi, p) for fi, p in enumerate(mcap_files(paths))]
    for _, r in heapq.merge(*its, key=lambda x: x[0]):
        if topics is None or any(key_matches(pat, r.topic) for pat in topics):
            yield r


def iter_can_frames(paths: str | Path | Iterable[str | Path],
                    bus: str | None = None) -> Iterator[can.Message]:
    """The recorded CAN frames as ``can.Message`` (timestamps as received), in order."""
    pattern = f"can/{bus}" if bus else "can/**"
    for r in iter_records(paths, [pattern]):
        if r.schema == CAN_SCHEMA_NAME:
            yield can_frame_from_json(json.loads(r.data))


def iter_zenoh_messages(paths: str | Path | Iterable[str | Path],
                        keys: str | Sequence[str] = "proxgate/**",
                        include_raw: bool = True) -> Iterator[ZenohRecord]:
    """The recorded zenoh samples (not liveliness), in log-time order."""
    pats = [keys] if isinstance(keys, str) else list(keys)
    for r in iter_records(paths, pats):
        if r.schema in (CAN_SCHEMA_NAME, LIVELINESS_SCHEMA_NAME) or r.topic.startswith("can/"):
            continue
        if r.encoding == RAW and not include_raw:
            continue
        yield ZenohRecord(r.topic, r.data, r.log_time_ns / 1e9, r.publish_time_ns / 1e9,
                          r.encoding)


def iter_liveliness(paths: str | Path | Iterable[str | Path]
                    ) -> Iterator[tuple[float, str, bool]]:
    """``(log_time, key, alive)`` for every recorded liveliness change."""
    for r in iter_records(paths):
        if r.schema == LIVELINESS_SCHEMA_NAME:
            d = json.loads(r.data)
            yield r.log_time, d["key"], bool(d["alive"])


def summarize(paths: str | Path | Iterable[str | Path]) -> dict[str, Any]:
    """Per topic: message count, encoding and schema name, plus first/last log time."""
    topics: dict[str, dict[str, Any]] = {}
    first = last = None
    for r in iter_records(paths):
        t = topics.setdefault(r.topic, {"count": 0, "encodings": set(), "schema": None})
        t["count"] += 1
        t["encodings"].add(r.encoding)
        t["schema"] = t["schema"] or r.schema
        first = r.log_time if first is None else min(first, r.log_time)
        last = r.log_time if last is None else max(last, r.log_time)
    for t in topics.values():
        t["encodings"] = sorted(t["encodings"])
    return {"topics": topics, "first": first, "last": last,
            "messages": sum(t["count"] for t in topics.values())}


def key_matches(pattern: str, key: str) -> bool:
    """zenoh key-expression inclusion for plain patterns: ``*`` is one chunk, ``**`` any
    number of chunks (zero included)."""
    return _match(pattern.split("/"), key.split("/"))


def _match(p: list[str], k: list[str]) -> bool:
    if not p:
        return not k
    if p[0] == "**":
        return any(_match(p[1:], k[i:]) for i in range(len(k) + 1))
    if not k:
        return False
    return (p[0] == "*" or p[0] == k[0]) and _match(p[1:], k[1:])
