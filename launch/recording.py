"""Writing and reading signalfree's MCAP logs (``docs/logs.md`` describes the layout).

One channel per topic (the full Zenoh key), message encoding ``msgpack``, no schema; chunked
and compressed; metadata records ``signalfree`` (written by every :class:`LogWriter`),
``scenario``, ``params`` and whatever else the caller adds. Times are nanoseconds.

Writing (thread-safe: Zenoh callbacks call ``write`` from their own threads)::

    with LogWriter("run.mcap") as log:
        log.add_metadata("scenario", scenario_metadata(scenario_dict))
        log.write("sf/r1/cav/v1/plan", payload, publish_time_ns=t_ns, log_time_ns=t_ns)

The open chunk is closed and the file flushed at least every ``flush_interval_s`` of wall time
(a background thread sees to it even when no message arrives), so a writer killed with
``kill -9`` loses about that much. A clean close writes the summary and footer.

Reading any log, complete or truncated::

    with LogReader("run.mcap") as log:
        log.truncated                       # True: no valid footer; complete chunks recovered
        log.metadata()["scenario"]          # {name: str}
        log.topics()                        # {topic: message count}
        for rec in log.messages(["sf/r1/cav/*/plan"]):   # key expressions allowed
            rec.topic, rec.payload, rec.publish_time_ns, rec.log_time_ns
        for rec, msg in log.decoded():      # signalfree.common.messages objects
            ...

    stats = recover("killed.mcap", "fixed.mcap")   # a valid file with what survived

A file that is not MCAP raises :class:`~signalfree.common.errors.NotALogError`; a log or
message of a newer schema raises :class:`~signalfree.common.errors.SchemaVersionError`.
"""

from __future__ import annotations

import io
import json
import logging
import os
import struct
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Metadata
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

from signalfree.common.bus import key_expr_regex
from signalfree.common.errors import (
    LogError,
    MessageError,
    MissingTopicError,
    NotALogError,
    SchemaVersionError,
)
from signalfree.common.messages import SCHEMA_VERSION, decode_message
from signalfree.common.version import __version__

log = logging.getLogger(__name__)

MESSAGE_ENCODING = "msgpack"
MAGIC = b"\x89MCAP0\r\n"
META_SOFTWARE = "signalfree"  # written by every LogWriter: version, schema_version
META_SCENARIO = "scenario"
META_PARAMS = "params"
META_RECOVERED = "recovered"  # added by recover()
DEFAULT_CHUNK_SIZE = 1024 * 1024  # [bytes] uncompressed; the flush interval usually ends a chunk
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}
_FOOTER_LEN = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc
_MAX_TIME_NS = 2**64 - 1


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a log. ``topic`` is the full key expression it was published on."""

    topic: str
    payload: bytes
    publish_time_ns: int  # the sender's sim-time stamp
    log_time_ns: int  # sim time (mode "sim") or receipt wall time (mode "wall")


@dataclass(frozen=True)
class RecoverStats:
    """What :func:`recover` kept from its source."""

    truncated: bool  # the source had no valid footer/summary
    messages: int  # messages written to the destination
    topics: int
    metadata: int  # metadata records copied (``recovered`` not counted)
    chunks: int  # complete chunks read from the source
    corrupt_chunks: int  # complete-length chunks that failed to decompress or their CRC
    bytes_read: int  # bytes of the source up to the end of its last complete record
    bytes_total: int  # size of the source


# -- metadata helpers ----------------------------------------------------------------------
def scenario_metadata(data: Mapping[str, Any]) -> dict[str, str]:
    """A mapping as an MCAP metadata record (values must be strings): every value as JSON.

    Strings too (``"N"`` becomes ``'"N"'``), so :func:`metadata_values` gives back exactly
    what went in. Used for both the ``scenario`` and the ``params`` records
    (``scenario_metadata(params.to_dict())``: one key per parameter group).
    """
    out: dict[str, str] = {}
    for key, value in data.items():
        if not isinstance(key, str):
            raise LogError(f"metadata keys must be strings, got {key!r}")
        try:
            out[key] = json.dumps(value, sort_keys=True, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise LogError(f"metadata value of {key!r} is not JSON-able: {exc}") from exc
    return out


def metadata_values(record: Mapping[str, str]) -> dict[str, Any]:
    """The inverse of :func:`scenario_metadata`. Raises LogError for a value that is not JSON."""
    out: dict[str, Any] = {}
    for key, text in record.items():
        try:
            out[key] = json.loads(text)
        except (TypeError, ValueError) as exc:
            raise LogError(f"metadata value of {key!r} is not JSON: {text[:60]!r}") from exc
    return out


def _check_metadata(name: str, data: Mapping[str, str]) -> dict[str, str]:
    if not isinstance(name, str) or not name:
        raise LogError(f"metadata name must be a non-empty string, got {name!r}")
    bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
    if bad:
        raise LogError(f"metadata {name!r}: keys and values must be strings "
                       f"(use scenario_metadata); offending keys {bad[:5]!r}")
    return dict(data)


def _check_time(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= _MAX_TIME_NS:
        raise LogError(f"{name} must be an integer number of ns in [0, 2^64), got {value!r}")
    return value


# -- writing -------------------------------------------------------------------------------
class LogWriter:
    """An MCAP file being written. Thread-safe; close it (or use ``with``).

    ``chunk_size``: uncompressed bytes after which a chunk is closed early.
    ``flush_interval_s``: the longest a written message stays only in memory [s, wall time].
    ``clock``: for tests, a fake monotonic clock [s]; with one, no background thread runs and
    the interval is checked on :meth:`write` and :meth:`flush_if_due` only.
    ``stamp``: write the ``signalfree`` metadata record (version, schema version) first.
    ``overwrite``: replace an existing file (False: an existing file is a LogError).
    """

    def __init__(self, path: str | os.PathLike[str], *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 compression: str = "zstd", flush_interval_s: float = 1.0,
                 clock: Callable[[], float] | None = None, stamp: bool = True,
                 overwrite: bool = True) -> None:
        if compression not in COMPRESSIONS:
            raise LogError(f"compression must be one of {sorted(COMPRESSIONS)}, "
                           f"got {compression!r}")
        if not (isinstance(flush_interval_s, (int, float)) and flush_interval_s > 0):
            raise LogError(f"flush_interval_s must be > 0, got {flush_interval_s!r}")
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
            raise LogError(f"chunk_size must be a positive integer, got {chunk_size!r}")
        self.path = Path(path)
        self._interval = float(flush_interval_s)
        self._clock = clock if clock is not None else time.monotonic
        self._cond = threading.Condition(threading.RLock())
        self._channels: dict[str, int] = {}
        self._pending_since: float | None = None  # clock() at the first unflushed message
        self._closed = False
        self.messages_written = 0
        self.flushes = 0  # flushes that ended a chunk (or wrote metadata)
        try:
            # closed in close(): the writer outlives any one block
            self._file = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115
        except FileExistsError as exc:
            raise LogError(f"{self.path} exists; not overwriting it") from exc
        except OSError as exc:
            raise LogError(f"cannot write {self.path}: {exc}") from exc
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size,
                                  compression=COMPRESSIONS[compression])
            self._writer.start(profile="", library=f"signalfree {__version__}")
            self._file.flush()
            if stamp:
                self.add_metadata(META_SOFTWARE, {"version": __version__,
                                                  "schema_version": str(SCHEMA_VERSION)})
        except BaseException:
            self._file.close()
            raise
        self._thread: threading.Thread | None = None
        if clock is None:
            self._thread = threading.Thread(target=self._flush_loop, name="log-flusher",
                                            daemon=True)
            self._thread.start()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a metadata record now (flushed to disk at once, so a killed writer keeps it)."""
        data = _check_metadata(name, data)
        with self._cond:
            self._check_open()
            self._writer.add_metadata(name, data)
            self._flush_locked()

    def write(self, topic: str, payload: bytes, publish_time_ns: int, log_time_ns: int) -> None:
        """Append one message on channel ``topic`` (created on first use)."""
        if not isinstance(topic, str) or not topic:
            raise LogError(f"topic must be a non-empty string, got {topic!r}")
        _check_time("publish_time_ns", publish_time_ns)
        _check_time("log_time_ns", log_time_ns)
        with self._cond:
            self._check_open()
            channel = self._channels.get(topic)
            if channel is None:
                channel = self._writer.register_channel(topic, MESSAGE_ENCODING, 0)
                self._channels[topic] = channel
            self._writer.add_message(channel, log_time=log_time_ns, data=bytes(payload),
                                     publish_time=publish_time_ns)
            self.messages_written += 1
            now = self._clock()
            if self._pending_since is None:
                self._pending_since = now
                self._cond.notify_all()  # the flusher now has a deadline
            elif now - self._pending_since >= self._interval:
                self._flush_locked()

    def flush(self) -> None:
        """End the open chunk and flush the file now."""
        with self._cond:
            self._check_open()
            self._flush_locked()

    def flush_if_due(self) -> bool:
        """Flush if a message has waited ``flush_interval_s`` or more. True if it flushed."""
        with self._cond:
            if self._closed or not self._due():
                return False
            self._flush_locked()
            return True

    def wait_for_flush(self, count: int, timeout_s: float) -> bool:
        """Block until :attr:`flushes` reaches ``count`` (for tests). False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self.flushes >= count, timeout=timeout_s)

    def close(self) -> None:
        """Write the last chunk, the summary and the footer; close the file. Idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join()
        with self._cond:
            try:
                self._writer.finish()
                self._file.flush()
            finally:
                self._file.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise LogError(f"{self.path}: the log writer is closed")

    def _due(self) -> bool:
        return (self._pending_since is not None
                and self._clock() - self._pending_since >= self._interval)

    def _flush_locked(self) -> None:
        self._writer.flush()  # ends the open chunk (if any) and flushes the stream
        self._pending_since = None
        self.flushes += 1
        self._cond.notify_all()

    def _flush_loop(self) -> None:
        with self._cond:
            while not self._closed:
                if self._pending_since is None:
                    self._cond.wait()
                    continue
                remaining = self._pending_since + self._interval - self._clock()
                if remaining > 0:
                    self._cond.wait(remaining)
                    continue
                try:
                    self._flush_locked()
                except (OSError, ValueError):  # disk full, file closed under us
                    log.exception("%s: periodic flush failed", self.path)
                    return


# -- reading -------------------------------------------------------------------------------
@dataclass
class _Scan:
    """What a record-by-record read of a (possibly truncated) file found."""

    metadata: list[tuple[str, dict[str, str]]]
    messages: list[RecordedMessage]  # in log-time order (stable: ties in file order)
    chunks: int
    corrupt_chunks: int
    orphans: int  # messages whose channel record was lost
    complete_bytes: int
    footer: bool


def _scan(f: io.BufferedReader, size: int) -> _Scan:
    """Read every complete record after the magic; stop at the footer or the first record
    that does not fit in the file.

    Not mcap's StreamReader or NonSeekingReader: they recover the same from a cut file, but
    their generator ends at the first corrupt record (a corrupt chunk, for NonSeekingReader),
    losing every later chunk that this scan keeps, and they were 20 % slower here.
    """
    f.seek(len(MAGIC))
    pos = len(MAGIC)
    channels: dict[int, str] = {}
    metadata: list[tuple[str, dict[str, str]]] = []
    found: list[tuple[int, int, Message]] = []  # (log_time, file order, message)
    chunks = corrupt = 0
    footer = False

    def add_message(msg: Message) -> None:
        found.append((msg.log_time, len(found), msg))

    while True:
        head = f.read(9)
        if len(head) < 9:
            break
        opcode, length = struct.unpack("<BQ", head)
        if pos + 9 + length > size:
            break  # the record was cut off
        body = f.read(length)
        pos += 9 + length
        stream = ReadDataStream(io.BytesIO(body))
        try:
            if opcode == Opcode.CHUNK:
                try:
                    records = breakup_chunk(Chunk.read(stream), validate_crc=True)
                except Exception as exc:  # decompression and CRC failures have many types
                    corrupt += 1
                    log.warning("chunk ending at byte %d is corrupt: %s", pos, exc)
                    continue
                chunks += 1
                for rec in records:
                    if isinstance(rec, Channel):
                        channels[rec.id] = rec.topic
                    elif isinstance(rec, Message):
                        add_message(rec)
            elif opcode == Opcode.CHANNEL:
                rec = Channel.read(stream)
                channels[rec.id] = rec.topic
            elif opcode == Opcode.MESSAGE:
                add_message(Message.read(stream, length))
            elif opcode == Opcode.METADATA:
                rec = Metadata.read(stream)
                metadata.append((rec.name, dict(rec.metadata)))
            elif opcode == Opcode.DATA_END:
                pass  # the summary that follows repeats what the data section held
            elif opcode == Opcode.FOOTER:
                footer = True
                break
        except (McapError, struct.error, UnicodeDecodeError) as exc:
            log.warning("record with opcode %#x ending at byte %d is corrupt: %s",
                        opcode, pos, exc)
    found.sort(key=lambda item: (item[0], item[1]))
    messages, orphans = [], 0
    for _, _, msg in found:
        topic = channels.get(msg.channel_id)
        if topic is None:
            orphans += 1
            continue
        messages.append(RecordedMessage(topic, bytes(msg.data), msg.publish_time, msg.log_time))
    return _Scan(metadata, messages, chunks, corrupt, orphans, pos, footer)


def _has_footer(f: io.BufferedReader, size: int) -> bool:
    if size < 2 * len(MAGIC) + _FOOTER_LEN:
        return False
    f.seek(size - len(MAGIC) - _FOOTER_LEN)
    tail = f.read(_FOOTER_LEN + len(MAGIC))
    opcode, length = struct.unpack("<BQ", tail[:9])
    return tail[-len(MAGIC):] == MAGIC and opcode == Opcode.FOOTER and length == 20


def _match_topics(patterns: Iterable[str] | str | None, known: Iterable[str]) -> set[str] | None:
    if patterns is None:
        return None
    if isinstance(patterns, str):
        patterns = [patterns]
    known = list(known)
    out: set[str] = set()
    for pattern in patterns:
        if "*" in pattern:
            rx = key_expr_regex(pattern)
            hits = {t for t in known if rx.match(t)}
        else:
            hits = {pattern} & set(known)
        if not hits:
            raise MissingTopicError(f"no topic matches {pattern!r} in the log")
        out |= hits
    return out


class LogReader:
    """Any signalfree MCAP log, complete or truncated. Close it (or use ``with``).

    A complete file is read through its index. A file without a valid footer and summary
    (its writer was killed) is read record by record instead: every complete chunk is kept,
    the cut-off tail is not, and ``truncated`` is True. ``undecodable`` counts the messages
    :meth:`decoded` skipped.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.truncated = False
        self.undecodable = 0
        try:
            self._file = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise LogError(f"cannot read {self.path}: {exc}") from exc
        try:
            self._open()
        except BaseException:
            self._file.close()
            raise

    def _open(self) -> None:
        self._size = os.fstat(self._file.fileno()).st_size
        if self._file.read(len(MAGIC)) != MAGIC:
            raise NotALogError(f"{self.path} is not an MCAP file (no MCAP magic)")
        self._reader: SeekingReader | None = None
        self._scan: _Scan | None = None
        bad_summary = False
        if _has_footer(self._file, self._size):
            try:
                self._file.seek(0)
                reader = SeekingReader(self._file, validate_crcs=True)
                summary = reader.get_summary()
                if summary is not None and summary.statistics is not None:
                    self._reader, self._summary = reader, summary
                    self._meta = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
                    return
            except (McapError, struct.error, UnicodeDecodeError, ValueError) as exc:
                log.warning("%s: bad summary (%s); reading record by record", self.path, exc)
                bad_summary = True
        self._scan = _scan(self._file, self._size)
        self._meta = self._scan.metadata
        # A footer right before the closing magic and a readable summary (or none at all,
        # which MCAP allows) is a complete file; anything else lost its end.
        complete = self._scan.footer and self._scan.complete_bytes + len(MAGIC) == self._size
        self.truncated = bad_summary or not complete
        if self.truncated:
            log.info("%s: truncated log; recovered %d message(s) from %d complete chunk(s), "
                     "%d of %d bytes", self.path, len(self._scan.messages), self._scan.chunks,
                     self._scan.complete_bytes, self._size)

    # -- queries -----------------------------------------------------------------------
    def read_stats(self) -> dict[str, int]:
        """chunks, corrupt_chunks, orphans (messages whose channel was lost), bytes_read (up to
        the end of the last complete record) and bytes_total of the file."""
        if self._scan is None:
            return {"chunks": len(self._summary.chunk_indexes), "corrupt_chunks": 0,
                    "orphans": 0, "bytes_read": self._size, "bytes_total": self._size}
        s = self._scan
        return {"chunks": s.chunks, "corrupt_chunks": s.corrupt_chunks, "orphans": s.orphans,
                "bytes_read": s.complete_bytes, "bytes_total": self._size}

    def metadata(self) -> dict[str, dict[str, str]]:
        """Every metadata record by name (a repeated name: the last one wins)."""
        return {name: dict(data) for name, data in self._meta}

    def metadata_records(self) -> list[tuple[str, dict[str, str]]]:
        """Every metadata record in file order, repeats included."""
        return [(name, dict(data)) for name, data in self._meta]

    def topics(self) -> dict[str, int]:
        """Message count per topic, topics in first-seen (channel) order."""
        if self._scan is not None:
            counts: dict[str, int] = {}
            for rec in self._scan.messages:
                counts[rec.topic] = counts.get(rec.topic, 0) + 1
            return counts
        stats = self._summary.statistics
        out: dict[str, int] = {}
        for cid, channel in sorted(self._summary.channels.items()):
            out[channel.topic] = out.get(channel.topic, 0) + stats.channel_message_counts.get(
                cid, 0)
        return out

    def message_count(self) -> int:
        return sum(self.topics().values())

    def messages(self, topics: Iterable[str] | str | None = None) -> Iterator[RecordedMessage]:
        """Messages in log-time order (ties in file order). ``topics``: topics or Zenoh key
        expressions (``sf/r1/cav/*/plan``); one that matches nothing raises MissingTopicError.
        """
        wanted = _match_topics(topics, self.topics())
        if self._scan is not None:
            for rec in self._scan.messages:
                if wanted is None or rec.topic in wanted:
                    yield rec
            return
        if self._reader is None:  # pragma: no cover - _open sets one of _scan and _reader
            raise LogError(f"{self.path}: reader not open")
        try:
            for _, channel, msg in self._reader.iter_messages(
                    topics=None if wanted is None else sorted(wanted), log_time_order=True):
                yield RecordedMessage(channel.topic, bytes(msg.data), msg.publish_time,
                                      msg.log_time)
        except (McapError, struct.error, ValueError) as exc:
            raise LogError(f"{self.path}: corrupt chunk: {exc}") from exc

    def schema_version(self) -> int | None:
        """The message schema the log was written with (None if not recorded)."""
        raw = self.metadata().get(META_SOFTWARE, {}).get("schema_version")
        if raw is None:
            return None
        try:
            return int(raw)
        except ValueError as exc:
            raise LogError(f"{self.path}: bad schema_version {raw!r}") from exc

    def decoded(self, topics: Iterable[str] | str | None = None, *,
                strict: bool = False) -> Iterator[tuple[RecordedMessage, Any]]:
        """``(record, message)`` pairs, decoded with ``messages.decode_message``.

        Raises SchemaVersionError if the log or a message has a newer schema than this
        software. A payload that does not decode is skipped and counted in
        :attr:`undecodable` (``strict=True``: raises MessageError instead).
        """
        version = self.schema_version()
        if version is not None and version > SCHEMA_VERSION:
            raise SchemaVersionError(
                f"{self.path} was written with message schema {version}; this software "
                f"reads {SCHEMA_VERSION}")
        for rec in self.messages(topics):
            try:
                msg = decode_message(rec.payload)
            except SchemaVersionError:
                raise  # a MessageError too, but never skipped
            except MessageError as exc:
                if strict:
                    raise MessageError(f"{rec.topic} at {rec.log_time_ns} ns: {exc}") from exc
                self.undecodable += 1
                continue
            yield rec, msg

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- recovery ------------------------------------------------------------------------------
def recover(src: str | os.PathLike[str], dst: str | os.PathLike[str], *,
            compression: str = "zstd") -> RecoverStats:
    """Rewrite ``src`` (typically truncated) as a valid, indexed log at ``dst``.

    Keeps every message of every complete chunk (in log-time order) and every metadata record
    that survived, and adds a ``recovered`` record. ``dst`` appears atomically (written to a
    temporary file beside it, then renamed), so ``dst`` may be ``src``.
    """
    dst = Path(dst)
    with LogReader(src) as reader:
        records = reader.metadata_records()
        stats = reader.read_stats()
        fd, tmp = tempfile.mkstemp(prefix=dst.name + ".", suffix=".tmp", dir=dst.parent)
        os.close(fd)
        try:
            count = 0
            with LogWriter(tmp, compression=compression, stamp=False,
                           clock=time.monotonic) as writer:
                for name, data in records:
                    writer.add_metadata(name, data)
                for rec in reader.messages():
                    writer.write(rec.topic, rec.payload, rec.publish_time_ns, rec.log_time_ns)
                    count += 1
                n_topics = len(reader.topics())
                writer.add_metadata(META_RECOVERED, {
                    "source": str(Path(src).name),
                    "truncated": json.dumps(reader.truncated),
                    "messages": str(count),
                    "bytes_read": str(stats["bytes_read"]),
                    "bytes_total": str(stats["bytes_total"]),
                })
            os.replace(tmp, dst)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    return RecoverStats(truncated=reader.truncated, messages=count, topics=n_topics,
                        metadata=len(records), chunks=stats["chunks"],
                        corrupt_chunks=stats["corrupt_chunks"], bytes_read=stats["bytes_read"],
                        bytes_total=stats["bytes_total"])

