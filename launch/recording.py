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

Split logs (``docs/logs.md``, *Split logs*): :class:`LogSetWriter` has the writer's interface
and closes a part and opens the next at a log-time or size limit (``run.mcap``,
``run_1.mcap``, ... : :func:`part_path`); :class:`LogReader` given the first part or its
folder reads the set as one log (``reader.parts()``, ``reader.missing_parts``);
:class:`LogFileReader` reads one file::

    with LogSetWriter("run.mcap", run_id="r1", max_duration_s=600, max_bytes=50_000_000) as log:
        log.add_metadata("scenario", ...)   # into every part
        log.write(topic, payload, publish_time_ns=t_ns, log_time_ns=t_ns)

:func:`decode_payload` is how every reader decodes: it never raises, and gives the reason a
payload is skipped (undecodable, foreign schema, oversized). A file that is not MCAP raises
:class:`~signalfree.common.errors.NotALogError`; a log whose metadata has a newer schema
raises :class:`~signalfree.common.errors.SchemaVersionError` from :meth:`LogReader.decoded`
and :meth:`LogReader.check_schema` (one message of a newer schema is skipped and counted).
"""

from __future__ import annotations

import heapq
import io
import json
import logging
import math
import os
import re
import struct
import tempfile
import threading
import time
import zlib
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
from mcap import writer as mcap_writer
from mcap.writer import CompressionType, IndexType, Writer
import zstandard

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
META_PART = "part"  # every part of a split set (LogSetWriter): index, run id, set, times
MAX_PAYLOAD_BYTES = 1024 * 1024  # [bytes] readers skip longer payloads (a plan is ~2 KB)
SKIP_UNDECODABLE = "undecodable"  # decode_payload's reasons for skipping a payload
SKIP_FOREIGN = "foreign_schema"
SKIP_OVERSIZED = "oversized"
DEFAULT_CHUNK_SIZE = 1024 * 1024  # [bytes] uncompressed; the flush interval usually ends a chunk
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}
ZSTD_LEVEL = 9  # chunks: 6 % smaller than zstd's default 3, at ~4 ms a 400 kB chunk


class _ZstdAtLevel:
    """What mcap's Writer calls to compress a chunk (``zstandard.compress(data)``, which takes
    zstd's default level 3; the Writer has no level option), at :data:`ZSTD_LEVEL`. Installed
    as ``mcap.writer.zstandard`` when this module is imported, so it applies to every mcap
    Writer of the process (any level is read the same way)."""

    def __init__(self, level: int) -> None:
        self._level = level
        self._local = threading.local()  # a compressor is not safe to share across threads

    def compress(self, data: bytes) -> bytes:
        compressor = getattr(self._local, "compressor", None)
        if compressor is None:
            compressor = self._local.compressor = zstandard.ZstdCompressor(level=self._level)
        return compressor.compress(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(zstandard, name)


mcap_writer.zstandard = _ZstdAtLevel(ZSTD_LEVEL)

LOG_INDEXES = IndexType.CHUNK | IndexType.METADATA | IndexType.ATTACHMENT  # no MESSAGE
_FOOTER_LEN = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc
_MAX_TIME_NS = 2**64 - 1


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a log. ``topic`` is the full key expression it was published on."""

    topic: str
    payload: bytes
    publish_time_ns: int  # the sender's sim-time stamp
    log_time_ns: int  # sim time (mode "sim") or receipt wall time (mode "wall")
    # the publisher's sequence number + 1 (0: none recorded): gaps on a topic are messages
    # the log lacks (LogReader.sequence_gaps)
    sequence: int = 0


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
            # No message index records: 16 bytes a message, stored uncompressed beside each
            # chunk (8 % of a run's log); the readers here do not need them, and MCAP readers
            # (mcap's, Foxglove) read a chunk without them.
            self._writer = Writer(self._file, chunk_size=chunk_size,
                                  compression=COMPRESSIONS[compression],
                                  index_types=LOG_INDEXES)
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

    def write(self, topic: str, payload: bytes, publish_time_ns: int, log_time_ns: int,
              sequence: int = 0) -> None:
        """Append one message on channel ``topic`` (created on first use). ``sequence``: the
        MCAP message's sequence field (the recorder's: the publisher's number + 1)."""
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
                                     publish_time=publish_time_ns, sequence=sequence)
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

    @property
    def bytes_on_disk(self) -> int:
        """Bytes written so far: the complete chunks and records, not the open chunk."""
        with self._cond:
            return self._file.tell()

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
        messages.append(RecordedMessage(topic, bytes(msg.data), msg.publish_time, msg.log_time,
                                        msg.sequence))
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
    known = set(known)  # once: a run of hours has thousands of topics
    out: set[str] = set()
    for pattern in patterns:
        if "*" in pattern:
            rx = key_expr_regex(pattern)
            hits = {t for t in known if rx.match(t)}
        else:
            hits = {pattern} & known
        if not hits:
            raise MissingTopicError(f"no topic matches {pattern!r} in the log")
        out |= hits
    return out


class LogFileReader:
    """One MCAP file, complete or truncated (:class:`LogReader` reads a split set of them).
    Close it (or use ``with``).

    A complete file is read through its index. A file without a valid footer and summary
    (its writer was killed) is read record by record instead: every complete chunk is kept,
    the cut-off tail is not, and ``truncated`` is True.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.truncated = False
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
        yield from self.iter_topics(_match_topics(topics, self.topics()))

    def iter_topics(self, wanted: set[str] | None) -> Iterator[RecordedMessage]:
        """Messages on the topics in ``wanted`` (None: all), in log-time order; a topic this
        file does not have is no error (a split set's parts need not share topics)."""
        if wanted is not None:
            wanted = wanted & set(self.topics())
            if not wanted:
                return
        if self._scan is not None:
            for rec in self._scan.messages:
                if wanted is None or rec.topic in wanted:
                    yield rec
            return
        if self._reader is None:  # pragma: no cover - _open sets one of _scan and _reader
            raise LogError(f"{self.path}: reader not open")
        try:
            yield from self._indexed(wanted)
        except (McapError, struct.error, ValueError, zstandard.ZstdError) as exc:
            raise LogError(f"{self.path}: corrupt chunk: {exc}") from exc

    def _indexed(self, wanted: set[str] | None) -> Iterator[RecordedMessage]:
        """A complete file's messages through its chunk index, in the order of mcap's
        ``SeekingReader.iter_messages(log_time_order=True)`` (log time, then chunk offset,
        then position in the chunk), but each message record's channel is read before the
        rest of it, so a topic not wanted costs almost nothing (3/4 of a run's messages are
        relayed copies that most readers skip), and the merge compares plain tuples."""
        summary = self._summary
        channels = {cid: ch.topic for cid, ch in summary.channels.items()
                    if wanted is None or ch.topic in wanted}
        queue: list[tuple] = []  # (log time, chunk offset, index in chunk, ...)
        for ci in summary.chunk_indexes:
            if wanted is not None and ci.message_index_offsets \
                    and not any(cid in channels for cid in ci.message_index_offsets):
                continue  # nothing wanted in this chunk (by its message index)
            queue.append((ci.message_start_time, ci.chunk_start_offset, -1, ci))
        heapq.heapify(queue)
        unpack_head, unpack_msg = struct.Struct("<BQ").unpack_from, \
            struct.Struct("<HIQQ").unpack_from
        while queue:
            item = heapq.heappop(queue)
            if item[2] >= 0:
                yield RecordedMessage(item[3], item[4], item[5], item[0], item[6])
                continue
            ci = item[3]
            offset = ci.chunk_start_offset
            self._file.seek(offset + 1 + 8)
            data = _chunk_data(Chunk.read(ReadDataStream(self._file)))
            pos, end, index = 0, len(data), 0
            while pos < end:
                opcode, length = unpack_head(data, pos)
                body, pos = pos + 9, pos + 9 + length
                if pos > end:
                    raise ValueError("a record runs past the end of its chunk")
                if opcode == Opcode.MESSAGE:
                    cid, sequence, log_time, publish_time = unpack_msg(data, body)
                    topic = channels.get(cid)
                    if topic is not None:
                        heapq.heappush(queue, (log_time, offset, index, topic,
                                               data[body + 22:pos], publish_time, sequence))
                index += 1

    def schema_version(self) -> int | None:
        """The message schema the log was written with (None if not recorded)."""
        raw = self.metadata().get(META_SOFTWARE, {}).get("schema_version")
        if raw is None:
            return None
        try:
            return int(raw)
        except ValueError as exc:
            raise LogError(f"{self.path}: bad schema_version {raw!r}") from exc

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> LogFileReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _chunk_data(chunk: Chunk) -> bytes:
    """A chunk's records, decompressed and checked against its CRC (as mcap's readers)."""
    if chunk.compression == "zstd":
        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = bytes(chunk.data)
    else:
        raise ValueError(f"unknown chunk compression {chunk.compression!r}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError(f"chunk CRC mismatch: {zlib.crc32(data):#x}, "
                         f"recorded {chunk.uncompressed_crc:#x}")
    return data


# -- what every reader does with a payload ----------------------------------------------------
def decode_payload(payload: bytes) -> tuple[Any, str | None]:
    """``(message, None)``, or ``(None, reason)`` for a payload no reader may act on: reason
    :data:`SKIP_OVERSIZED` (longer than :data:`MAX_PAYLOAD_BYTES`), :data:`SKIP_FOREIGN` (a
    message of a newer ``schema``) or :data:`SKIP_UNDECODABLE` (anything else that
    ``decode_message`` rejects). Never raises: one bad record cannot make a log unreadable."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        return None, SKIP_OVERSIZED
    try:
        return decode_message(payload), None
    except SchemaVersionError:
        return None, SKIP_FOREIGN
    except (MessageError, ValueError, TypeError, KeyError, OverflowError, RecursionError):
        # decode_message raises MessageError; the rest guard against a decoder gap: a
        # reader counts what it cannot read, it never stops on it
        return None, SKIP_UNDECODABLE


# -- split sets ------------------------------------------------------------------------------
def part_path(first: str | os.PathLike[str], index: int) -> Path:
    """Where part ``index`` of the set whose first part is ``first`` lives: ``first`` itself
    for part 0, else beside it with ``_<index>`` before the suffix (``run.mcap``,
    ``run_1.mcap``, ``run_2.mcap``, ...)."""
    first = Path(first)
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise LogError(f"a part index is an integer >= 0, got {index!r}")
    return first if index == 0 else first.with_name(f"{first.stem}_{index}{first.suffix}")


def _later_parts(first: Path) -> dict[int, Path]:
    """index -> path of the files beside ``first`` named as its later parts (not opened)."""
    rx = re.compile(re.escape(first.stem) + r"_([1-9][0-9]*)" + re.escape(first.suffix) + "$")
    out: dict[int, Path] = {}
    try:
        names = os.listdir(first.parent if str(first.parent) else ".")
    except OSError:
        return out
    for name in names:
        m = rx.fullmatch(name)
        if m is not None:
            out[int(m.group(1))] = first.with_name(name)
    return out


@dataclass(frozen=True)
class PartRecord:
    """A part's ``part`` metadata record. ``first_ns``/``last_ns``/``messages``/``next`` are
    known only from the record written when the part was closed (None in a cut-off part)."""

    index: int
    run_id: str
    set_name: str  # the file name of the set's first part
    first_ns: int | None = None  # smallest log time in the part [ns]
    last_ns: int | None = None  # largest log time in the part [ns]
    messages: int | None = None
    next: bool | None = None  # the writer went on in part index + 1

    def to_metadata(self) -> dict[str, str]:
        out = {"index": str(self.index), "run_id": self.run_id, "set": self.set_name}
        if self.messages is not None:
            out.update({"first_log_time_ns": "" if self.first_ns is None else str(self.first_ns),
                        "last_log_time_ns": "" if self.last_ns is None else str(self.last_ns),
                        "messages": str(self.messages), "next": json.dumps(bool(self.next))})
        return out

    @staticmethod
    def from_metadata(data: Mapping[str, str]) -> PartRecord | None:
        """The record, or None if it is not a usable ``part`` record (then the file is read
        as a log of its own)."""
        try:
            index = int(data["index"])
            run_id, set_name = str(data["run_id"]), str(data["set"])
            if index < 0 or not set_name:
                return None
            first = data.get("first_log_time_ns") or None
            last = data.get("last_log_time_ns") or None
            messages = data.get("messages")
            nxt = data.get("next")
            return PartRecord(index, run_id, set_name,
                              None if first is None else int(first),
                              None if last is None else int(last),
                              None if messages is None else int(messages),
                              None if nxt is None else nxt == "true")
        except (KeyError, ValueError, TypeError):
            return None


def _part_record(reader: LogFileReader) -> PartRecord | None:
    """The file's last ``part`` record (the closing one if the part was closed)."""
    found = None
    for name, data in reader.metadata_records():
        if name == META_PART:
            found = PartRecord.from_metadata(data) or found
    return found


class LogSetWriter:
    """A log written as a split set, as rosbag2 splits a bag: same interface as
    :class:`LogWriter` (``add_metadata``, ``write``, ``flush``, ``close``), thread-safe.

    Part ``i`` is :func:`part_path` ``(path, i)``. Every part starts with the ``signalfree``
    record, a ``part`` record (index, run id, set name) and every metadata record added so
    far (so any part alone is auditable as far as it goes), and ends, when closed, with a
    second ``part`` record that adds its first/last log time, message count and ``next``.
    A part is closed (valid, indexed) and the next one opened before the first message whose
    log time reaches the end of the part's window (windows of ``max_duration_s`` of log time
    counted from the first message; a late message with an earlier log time stays in the
    part being written, so in sim mode the parts' time ranges may overlap) or once the part
    holds ``max_bytes`` on disk (checked per message, so it may overshoot by one chunk);
    a part always holds at least one message. Neither limit: one file, as :class:`LogWriter`.

    ``resume``: continue an existing set in a new part (the next free index; a restarted
    recorder), never touching the parts on disk. Otherwise an existing part is replaced
    only with ``overwrite`` (then stale later parts of the same set are removed first).
    Other keyword arguments go to each part's :class:`LogWriter`.
    """

    def __init__(self, path: str | os.PathLike[str], *, run_id: str,
                 max_duration_s: float | None = None, max_bytes: int | None = None,
                 resume: bool = False, overwrite: bool = True, **writer_args: Any) -> None:
        if not isinstance(run_id, str) or not run_id:
            raise LogError(f"run_id must be a non-empty string, got {run_id!r}")
        if max_duration_s is not None and (isinstance(max_duration_s, bool) or not isinstance(
                max_duration_s, (int, float)) or not math.isfinite(max_duration_s)
                or max_duration_s <= 0):
            raise LogError(f"max_duration_s must be a positive number, got {max_duration_s!r}")
        if max_bytes is not None and (isinstance(max_bytes, bool)
                                      or not isinstance(max_bytes, int) or max_bytes < 1):
            raise LogError(f"max_bytes must be a positive integer, got {max_bytes!r}")
        self.path = Path(path)
        self.run_id = run_id
        self._max_ns = None if max_duration_s is None else round(max_duration_s * 1e9)
        self._max_bytes = max_bytes
        self._args = writer_args
        self._lock = threading.RLock()
        self._sticky: list[tuple[str, dict[str, str]]] = []
        self._anchor = 0  # [ns] log time of the first message: the duration windows' origin
        self._window_end: int | None = None  # [ns] the part being written ends here
        self.part_paths: list[Path] = []
        self.messages_written = 0
        later = _later_parts(self.path)
        if resume:
            on_disk = set(later) | ({0} if self.path.exists() else set())
            index, replace = (max(on_disk) + 1 if on_disk else 0), False
        else:
            index, replace = 0, overwrite
            if later and not overwrite:
                raise LogError(f"{later[min(later)]} exists (a part of an earlier {self.path.name}"
                               f" set); not overwriting it")
            for p in later.values() if overwrite else ():
                self._remove_stale(p)
        self._open(index, overwrite=replace)

    # -- the LogWriter interface --------------------------------------------------------
    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a metadata record to this part and to every later one."""
        if name == META_PART:
            raise LogError(f"the {META_PART!r} record is the set writer's own")
        data = _check_metadata(name, data)
        with self._lock:
            self._writer.add_metadata(name, data)
            self._sticky.append((name, data))

    def write(self, topic: str, payload: bytes, publish_time_ns: int, log_time_ns: int,
              sequence: int = 0) -> None:
        with self._lock:
            _check_time("log_time_ns", log_time_ns)
            if self._full(log_time_ns) and self._count:
                self._close_part(next_part=True)
                self._open(self._index + 1, overwrite=False)
            self._writer.write(topic, payload, publish_time_ns, log_time_ns, sequence)
            self._count += 1
            self.messages_written += 1
            self._first = log_time_ns if self._first is None else min(self._first, log_time_ns)
            self._last = log_time_ns if self._last is None else max(self._last, log_time_ns)

    def flush(self) -> None:
        with self._lock:
            self._writer.flush()

    def flush_if_due(self) -> bool:
        with self._lock:
            return self._writer.flush_if_due()

    def close(self) -> None:
        """Close the part being written (its closing ``part`` record says ``next: false``)."""
        with self._lock:
            if self._writer.closed:
                return
            self._close_part(next_part=False)

    @property
    def closed(self) -> bool:
        return self._writer.closed

    @property
    def current_path(self) -> Path:
        return self._writer.path

    @property
    def flushes(self) -> int:
        return self._writer.flushes

    def __enter__(self) -> LogSetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------
    def _full(self, log_time_ns: int) -> bool:
        if self._max_ns is not None:
            if self._window_end is None:
                self._anchor, self._window_end = log_time_ns, log_time_ns + self._max_ns
            elif log_time_ns >= self._window_end:
                # windows of max_ns from the first message, so a part never ends before its
                # window does, however out of order the log times come (sim mode: every
                # agent keeps its own sim time); empty windows are skipped
                n = (log_time_ns - self._anchor) // self._max_ns + 1
                self._window_end = self._anchor + n * self._max_ns
                return True
        return self._max_bytes is not None and self._writer.bytes_on_disk >= self._max_bytes

    def _open(self, index: int, *, overwrite: bool) -> None:
        path = part_path(self.path, index)
        writer = LogWriter(path, overwrite=overwrite, **self._args)
        try:
            writer.add_metadata(META_PART, PartRecord(index, self.run_id,
                                                      self.path.name).to_metadata())
            for name, data in self._sticky:
                writer.add_metadata(name, data)
        except BaseException:
            writer.close()
            raise
        self._writer, self._index = writer, index
        self._count, self._first, self._last = 0, None, None
        self.part_paths.append(path)

    def _close_part(self, *, next_part: bool) -> None:
        try:
            self._writer.add_metadata(META_PART, PartRecord(
                self._index, self.run_id, self.path.name, self._first, self._last,
                self._count, next_part).to_metadata())
        finally:
            self._writer.close()

    def _remove_stale(self, path: Path) -> None:
        try:
            with LogFileReader(path) as old:
                rec = _part_record(old)
        except LogError:
            return  # not a log of ours: left alone (and never read as a part: no record)
        if rec is not None and rec.set_name == self.path.name:
            path.unlink(missing_ok=True)


@dataclass(frozen=True)
class PartInfo:
    """One part of the set a :class:`LogReader` read."""

    index: int
    path: Path
    truncated: bool
    messages: int
    record: PartRecord | None  # its ``part`` record (None: not written as a part)


def _resolve_first(path: Path) -> Path:
    """The first part named by ``path``: the path itself, or for a folder the one log in it
    (its ``.mcap`` files that are not ``<name>_<n>.mcap`` parts of another one)."""
    if not path.is_dir():
        return path
    try:
        names = sorted(n for n in os.listdir(path) if n.endswith(".mcap"))
    except OSError as exc:
        raise LogError(f"cannot read {path}: {exc}") from exc
    rx = re.compile(r"(.+)_[1-9][0-9]*\.mcap")
    firsts = set()
    for name in names:
        m = rx.fullmatch(name)
        firsts.add(f"{m.group(1)}.mcap" if m is not None else name)
    # a name that looks like a part but has no set beside it is a log of its own
    if len(firsts) == 1 and not (path / next(iter(firsts))).exists() and len(names) == 1:
        return path / names[0]  # one file that merely looks like a part
    if len(firsts) != 1:
        what = "no .mcap file" if not firsts else f"{len(firsts)} logs ({', '.join(sorted(firsts)[:4])})"
        raise LogError(f"{path} is a folder with {what}; give one log")
    return path / firsts.pop()


class LogReader:
    """Any signalfree log, complete or truncated, one file or a split set read as one run.
    Close it (or use ``with``).

    ``path``: a log file; the first part of a split set (``run.mcap``, whose ``part`` record
    names it part 0: its later parts ``run_1.mcap``, ... beside it are read too); or a folder
    holding one such log. A later part given by its own name is read alone (its metadata
    makes it auditable as far as it goes). A part whose run id or set name differs from the
    first's is not joined. Messages of the parts are merged in log-time order (ties: file
    order, earlier part first), exactly as one unsplit file would give them; metadata is the
    first readable part's. A missing part (a gap in the indices, or the last part's closing
    record says another followed) is logged as one warning, listed in :attr:`missing_parts`,
    and the rest is read; a missing first part too (then the next part's metadata serves).
    Only when no part is left is it an error.

    ``truncated``: some part has no valid footer (see :class:`LogFileReader`);
    ``undecodable`` counts what :meth:`decoded` skipped (``skipped``: by reason).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        given = Path(path)
        first = _resolve_first(given)
        self.path = first
        self.undecodable = 0
        self.skipped: dict[str, int] = {}
        self.missing_parts: list[int] = []
        self._files: list[LogFileReader] = []
        self._infos: list[PartInfo] = []
        try:
            self._open(first)
        except BaseException:
            self.close()
            raise
        self.truncated = any(f.truncated for f in self._files)

    def _open(self, first: Path) -> None:
        later = _later_parts(first)
        head: LogFileReader | None = None
        if first.exists() or not later:
            head = LogFileReader(first)  # raises for a missing or non-MCAP file
            rec = _part_record(head)
            self._add(head, 0 if rec is None else rec.index, rec)
            if rec is None or rec.index != 0 or rec.set_name != first.name:
                return  # not a set's first part: the file alone
        set_rec = None if head is None else self._infos[0].record
        for index in sorted(later):
            try:
                part = LogFileReader(later[index])
            except LogError as exc:
                log.warning("%s: part %d unreadable (%s); reading the rest", first, index, exc)
                continue
            rec = _part_record(part)
            if (rec is None or rec.index != index or rec.set_name != first.name
                    or (set_rec is not None and rec.run_id != set_rec.run_id)):
                log.warning("%s: %s is not a part of this set; not read", first, part.path)
                part.close()
                continue
            set_rec = set_rec or rec
            self._add(part, index, rec)
        if not self._files:
            raise LogError(f"{first}: no part of the split set could be read")
        have = [i.index for i in self._infos]
        expected = set(range(max(have) + 1))
        if self._infos[-1].record is not None and self._infos[-1].record.next:
            expected.add(max(have) + 1)
        self.missing_parts = sorted(expected - set(have))
        if self.missing_parts:
            names = ", ".join(part_path(first, i).name for i in self.missing_parts[:5])
            log.warning("%s: split set is missing %d part(s) (%s); read the other %d",
                        first, len(self.missing_parts), names, len(self._files))

    def _add(self, reader: LogFileReader, index: int, rec: PartRecord | None) -> None:
        self._files.append(reader)
        self._infos.append(PartInfo(index, reader.path, reader.truncated,
                                    reader.message_count(), rec))

    # -- queries -----------------------------------------------------------------------
    def parts(self) -> list[PartInfo]:
        """The parts read, by index (one for an unsplit log)."""
        return list(self._infos)

    def read_stats(self) -> dict[str, int]:
        """chunks, corrupt_chunks, orphans (messages whose channel was lost), bytes_read (up to
        the end of the last complete record) and bytes_total, summed over the parts."""
        total: dict[str, int] = {}
        for f in self._files:
            for k, v in f.read_stats().items():
                total[k] = total.get(k, 0) + v
        return total

    def metadata(self) -> dict[str, dict[str, str]]:
        """Every metadata record of the first part read, by name (a repeated name: the last
        one wins)."""
        return self._files[0].metadata()

    def metadata_records(self) -> list[tuple[str, dict[str, str]]]:
        """Every metadata record of the first part read, in file order, repeats included."""
        return self._files[0].metadata_records()

    def topics(self) -> dict[str, int]:
        """Message count per topic, topics in first-seen (channel) order, part by part."""
        out: dict[str, int] = {}
        for f in self._files:
            for topic, n in f.topics().items():
                out[topic] = out.get(topic, 0) + n
        return out

    def message_count(self) -> int:
        return sum(self.topics().values())

    def messages(self, topics: Iterable[str] | str | None = None) -> Iterator[RecordedMessage]:
        """Messages in log-time order (ties in file order, across parts too). ``topics``:
        topics or Zenoh key expressions (``sf/r1/cav/*/plan``); one that matches nothing
        raises MissingTopicError."""
        wanted = _match_topics(topics, self.topics())
        if len(self._files) == 1:
            yield from self._files[0].iter_topics(wanted)
            return
        yield from heapq.merge(*(f.iter_topics(wanted) for f in self._files),
                               key=lambda rec: rec.log_time_ns)

    def sequence_gaps(self) -> dict[str, int]:
        """{topic: messages the log lacks} from the publishers' sequence numbers the
        recorder logged (``RecordedMessage.sequence``): on each topic with numbers, those
        below its highest that are absent. A topic's messages after its last recorded one
        are not seen here. A key published by two processes in turn (a restarted node)
        restarts its numbers: counted over their union, which may hide a gap."""
        seen: dict[str, set[int]] = {}
        for rec in self.messages():
            if rec.sequence > 0:
                seen.setdefault(rec.topic, set()).add(rec.sequence)
        return {topic: max(s) - len(s) for topic, s in seen.items() if max(s) > len(s)}

    def sequences(self) -> set[tuple[str, int]]:
        """Every (topic, sequence) the log holds (sequence > 0): what a restarted recorder
        need not write again."""
        return {(rec.topic, rec.sequence) for rec in self.messages() if rec.sequence > 0}

    def schema_version(self) -> int | None:
        """The newest message schema a part was written with (None if none recorded)."""
        versions = [v for v in (f.schema_version() for f in self._files) if v is not None]
        return max(versions) if versions else None

    def check_schema(self) -> None:
        """Raise SchemaVersionError if a part's metadata says a newer message schema wrote it
        (its layout may differ: refused, unlike one foreign message, which is skipped)."""
        version = self.schema_version()
        if version is not None and version > SCHEMA_VERSION:
            raise SchemaVersionError(
                f"{self.path} was written with message schema {version}; this software "
                f"reads {SCHEMA_VERSION}")

    def decoded(self, topics: Iterable[str] | str | None = None, *,
                strict: bool = False) -> Iterator[tuple[RecordedMessage, Any]]:
        """``(record, message)`` pairs, decoded by :func:`decode_payload`.

        Raises SchemaVersionError if the log's metadata has a newer schema than this software
        (:meth:`check_schema`). A payload that is undecodable, of a newer message schema or
        oversized is skipped and counted in :attr:`undecodable` and :attr:`skipped`
        (``strict=True``: raises MessageError instead).
        """
        self.check_schema()
        for rec in self.messages(topics):
            msg, reason = decode_payload(rec.payload)
            if reason is not None:
                if strict:
                    where = f"{rec.topic} at {rec.log_time_ns} ns"
                    if reason == SKIP_OVERSIZED:
                        raise MessageError(f"{where}: payload of {len(rec.payload)} bytes "
                                           f"exceeds {MAX_PAYLOAD_BYTES}")
                    try:
                        decode_message(rec.payload)
                    except MessageError as exc:
                        raise type(exc)(f"{where}: {exc}") from exc
                    raise MessageError(f"{where}: undecodable payload")
                self.undecodable += 1
                self.skipped[reason] = self.skipped.get(reason, 0) + 1
                continue
            yield rec, msg

    def close(self) -> None:
        for f in self._files:
            f.close()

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
        parts = reader.parts()
        records = reader.metadata_records()
        if (len(parts) > 1 or reader.missing_parts) and any(
                dst.resolve() == p.path.resolve() for p in parts):
            raise LogError(f"{dst} is a part of the split set {reader.path.name}; recover "
                           f"the set into a new file (it merges the parts)")
        if len(parts) > 1 or dst.name != parts[0].path.name:
            # a merged set, or a part under another name, is no part of a set any more
            records = [(name, data) for name, data in records if name != META_PART]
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
                    writer.write(rec.topic, rec.payload, rec.publish_time_ns, rec.log_time_ns,
                                 rec.sequence)
                    count += 1
                n_topics = len(reader.topics())
                writer.add_metadata(META_RECOVERED, {
                    "source": str(Path(src).name),
                    "truncated": json.dumps(reader.truncated),
                    "messages": str(count),
                    "bytes_read": str(stats["bytes_read"]),
                    "bytes_total": str(stats["bytes_total"]),
                    "parts": str(len(parts)),
                    "missing_parts": json.dumps(reader.missing_parts),
                })
            os.replace(tmp, dst)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    return RecoverStats(truncated=reader.truncated, messages=count, topics=n_topics,
                        metadata=len(records), chunks=stats["chunks"],
                        corrupt_chunks=stats["corrupt_chunks"], bytes_read=stats["bytes_read"],
                        bytes_total=stats["bytes_total"])



def compact(path: str | os.PathLike[str], *, compression: str = "zstd") -> tuple[int, int]:
    """Rewrite a closed log (each part of a split set, under its own name) with its messages
    in log-time order; return (bytes before, bytes after).

    The recorder writes messages as they arrive. A run's relayed copies are byte-identical to
    plans recorded earlier, and a CAV assigned late gets its predecessors' history replayed:
    in arrival order those copies are seconds (chunks) away from their originals, where zstd
    cannot see them. In log-time order each copy sits beside its original (same time), and
    the log is about 40 % smaller. Every reader sees the same messages in the same order
    (log time, ties in file order: the order is stable) and the same metadata records; only
    the channel ids (and :meth:`LogFileReader.topics`' order) follow the new order. Each part
    appears atomically (written beside it, then renamed), so a crash leaves the original. A
    truncated part is left as it is (``recover`` is the tool for it)."""
    first = Path(path)
    with LogReader(first) as reader:
        files = [p.path for p in reader.parts()]
    before = after = 0
    for part in files:
        with LogFileReader(part) as src:
            size = src.read_stats()["bytes_total"]
            before += size
            if src.truncated:
                after += size
                continue
            fd, tmp = tempfile.mkstemp(prefix=part.name + ".", suffix=".tmp", dir=part.parent)
            os.close(fd)
            try:
                # chunks end by size only: the result does not depend on how fast this runs
                with LogWriter(tmp, compression=compression, stamp=False,
                               clock=time.monotonic, flush_interval_s=math.inf) as writer:
                    for name, data in src.metadata_records():
                        writer.add_metadata(name, data)
                    for rec in src.iter_topics(None):
                        writer.write(rec.topic, rec.payload, rec.publish_time_ns,
                                     rec.log_time_ns, sequence=rec.sequence)
                os.replace(tmp, part)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
        after += part.stat().st_size
    return before, after
