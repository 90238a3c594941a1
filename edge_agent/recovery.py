"""Recovery of flight recordings the edge never finished (kill -9, power loss, a full disk).

An unfinished MCAP file has no summary and no footer, so indexed readers (``mcap.reader.make_reader``,
Foxglove) refuse it, although every chunk closed before the cut is intact. ``recover`` rewrites what is
readable into a finished file, the way the Go CLI's ``mcap recover`` does: the records are read in file
order with the mcap library's ``StreamReader`` (chunks emitted whole, each checked against its CRC and
skipped when it fails), written again with its ``Writer`` (one output chunk per input chunk, so the
time layout is kept) and finished with index, statistics and footer. Reading stops at the first
record that is cut short or unreadable: only the chunk that was being written at the cut is lost.

In place (no ``output``), the finished copy is written beside the original as a hidden temporary file,
fsynced, checked by opening it with the indexed reader, and renamed over the original (then the folder
is fsynced): at every moment the file is either the original or the whole recovery. That needs about
the file's size of free space; ``output`` writes the copy elsewhere and leaves the original as it is.

Locks (``flock``, released by the kernel when the process dies, so a kill -9 leaves none): the recorder
holds an exclusive lock on the file it is writing, and a shared one on a file it stopped writing after a
full disk or a write error until it recovers it itself (``Hold``). ``recover`` in place takes the
exclusive lock without waiting and refuses a file anybody holds; to ``output`` it takes a shared one and
refuses only a file being written. A file is never rewritten under its writer, and two recoveries of
one file never race.

Raises ``RecordingInUseError`` (the file is locked), ``RecordingRecoveryError`` (not an MCAP file,
nothing readable, the copy could not be written or checked: the original is untouched), both
``RuntimeError``\\ s; ``OSError`` of the file system (ENOSPC …) arrives as ``RecordingRecoveryError``.
"""

from __future__ import annotations

import contextlib
import enum
import errno
import fcntl
import os
import struct
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO

from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

# Metadata record the recovered file gets, beside the recorder's own (edge_agent.recorder).
RECOVERY_METADATA = "bilivla.recovery"
MCAP_MAGIC = b"\x89MCAP0\r\n"
_FOOTER_RECORD = 1 + 8 + 8 + 8 + 4  # opcode, length, summary start, summary offset start, summary CRC
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "": CompressionType.NONE}
_NO_CHUNK_LIMIT = 2**62  # the writer closes a chunk where the source's ended, never by size
TEMP_SUFFIX = ".recovering"


class RecordingRecoveryError(RuntimeError):
    """The file could not be recovered; the original is unchanged. The message says why."""


class RecordingInUseError(RecordingRecoveryError):
    """A running edge holds the file (it is being written or recovered): it is left alone."""


@dataclass(frozen=True, slots=True)
class Recovery:
    """What ``recover`` did. ``already_finished``: the file had its footer and was left as it was."""

    source: Path
    output: Path
    already_finished: bool
    messages: int = 0
    chunks: int = 0
    skipped_chunks: int = 0
    # Bytes of the source up to the end of its last readable record, and its whole size.
    kept_bytes: int = 0
    source_bytes: int = 0
    # Why reading stopped (e.g. "a record cut short at byte 1234567").
    ended: str = ""


def is_finished(path: Path) -> bool:
    """True when the file ends with a footer record and the MCAP magic (what a finished writer leaves)."""
    try:
        with path.open("rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            if size < len(MCAP_MAGIC) * 2 + _FOOTER_RECORD:
                return False
            f.seek(size - len(MCAP_MAGIC) - _FOOTER_RECORD)
            tail = f.read()
    except OSError:
        return False
    return tail[0] == 0x02 and tail.endswith(MCAP_MAGIC)  # 0x02: the footer's opcode


class Hold(enum.Enum):
    """Who holds a recording (module docstring)."""

    # Nobody: a finished file, or one left by a process that is gone (kill -9, power loss).
    NONE = "none"
    # A running recorder is writing it, or a recovery is rewriting it in place (exclusive lock).
    WRITING = "writing"
    # A running recorder stopped writing it (full disk, write error) and recovers it once there is room,
    # or a recovery is copying it elsewhere (shared lock).
    WAITING = "waiting"


def lock(stream: IO[bytes], *, shared: bool = False) -> bool:
    """Take the recording's lock (exclusive, or ``shared``) without waiting; False when another open
    file holds a conflicting one. Closing ``stream`` releases it."""
    try:
        fcntl.flock(stream.fileno(), (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def hold(path: Path) -> Hold:
    """Who holds the file now (``Hold.NONE`` too for a file that cannot be opened)."""
    try:
        with path.open("rb") as f:  # closing the file releases the lock taken here
            if lock(f):
                return Hold.NONE
            return Hold.WAITING if lock(f, shared=True) else Hold.WRITING
    except OSError:
        return Hold.NONE


def unfinished_files(directory: Path) -> list[Path]:
    """The recordings in ``directory`` that have no footer and that nobody holds, oldest first (empty
    files, cut before their header, hold nothing to recover and are not listed)."""
    try:
        candidates = sorted(p for p in directory.glob("*.mcap") if p.is_file() and p.stat().st_size > 0)
    except OSError:
        return []
    return [p for p in candidates if not is_finished(p) and hold(p) is Hold.NONE]


def recover(path: str | Path, output: str | Path | None = None, *, reason: str = "") -> Recovery:
    """Rewrite the readable part of an unfinished recording as a finished one (module docstring).

    ``reason`` (why the file was left unfinished, if known) goes into the ``bilivla.recovery`` metadata.
    Raises ``RecordingInUseError``, ``RecordingRecoveryError``."""
    source = Path(path)
    target = Path(output) if output is not None else None
    try:
        src = source.open("rb")
    except OSError as exc:
        raise RecordingRecoveryError(f"cannot open {source}: {exc.strerror or exc}") from exc
    with src:
        if not lock(src, shared=target is not None):
            raise RecordingInUseError(
                f"{source} is held by a running edge (being written, or waiting for room to be recovered by the "
                "edge itself): it is left alone"
                + ("" if target is not None else "; --output copies what it holds so far elsewhere")
            )
        if is_finished(source):
            return Recovery(source, source, already_finished=True, source_bytes=source.stat().st_size)
        size = os.fstat(src.fileno()).st_size
        if size == 0:
            raise RecordingRecoveryError(
                f"{source} is empty (the edge stopped before its first write): nothing to recover"
            )
        temp = target if target is not None else source.with_name(f".{source.name}{TEMP_SUFFIX}")
        if target is None:  # a copy left by a recovery that died: ours to remove (we hold the lock)
            with contextlib.suppress(FileNotFoundError):
                temp.unlink()
        try:
            out = temp.open("xb")
        except FileExistsError as exc:
            raise RecordingRecoveryError(f"{temp} exists: choose another output") from exc
        except OSError as exc:
            raise RecordingRecoveryError(f"cannot create {temp}: {exc.strerror or exc}") from exc
        try:
            with out:
                result = _rewrite(src, size, source, out, target or source, reason)
            _check(temp, result.messages)
            if target is None:
                os.replace(temp, source)
                fsync_directory(source.parent)
        except BaseException as exc:
            with contextlib.suppress(OSError):
                temp.unlink()
            if isinstance(exc, OSError):
                why = "no space left for the copy" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else exc.strerror
                raise RecordingRecoveryError(
                    f"could not write the recovered copy of {source} to {temp.parent}: {why or exc} "
                    "(the original is unchanged; free space, or recover it to another disk with --output)"
                ) from exc
            raise
    return result


def _rewrite(src: IO[bytes], size: int, source: Path, out: IO[bytes], output: Path, reason: str) -> Recovery:
    """Copy ``src`` into ``out`` record by record, up to the first unreadable one; finish and fsync it."""
    reader = StreamReader(src, emit_chunks=True, record_size_limit=size)
    schemas: dict[int, int] = {}  # source id → output id (0, no schema, stays 0)
    channels: dict[int, int] = {}
    messages = chunks = skipped = 0
    kept = 0
    ended = "the end of the file"
    writer: Writer | None = None
    try:
        for record in reader.records:
            if isinstance(record, Header):
                writer = Writer(out, chunk_size=_NO_CHUNK_LIMIT, compression=_compression(src, size))
                writer.start(profile=record.profile, library=record.library)
            elif writer is None:
                raise RecordingRecoveryError(f"{source} has no MCAP header")
            elif isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception:  # a torn chunk (CRC, compression): skipped, the next one may be whole
                    skipped += 1
                    kept = src.tell()
                    continue
                for item in inner:
                    messages += _copy(writer, item, schemas, channels)
                writer.flush()  # one output chunk per input chunk
                chunks += 1
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
            elif isinstance(record, Attachment):
                writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
            elif isinstance(record, DataEnd | Footer):
                ended = "the end of its data section"
                kept = src.tell()
                break
            else:
                messages += _copy(writer, record, schemas, channels)
            kept = src.tell()
    except EndOfFile:
        ended = f"a record cut short at byte {kept}" if kept < size else "the end of the file"
    except (McapError, struct.error, ValueError) as exc:
        ended = f"an unreadable record at byte {kept} ({exc})"
    if writer is None:
        raise RecordingRecoveryError(f"{source} is not an MCAP recording (no readable header)")
    info = {
        "recovered_utc": datetime.now(UTC).isoformat(timespec="milliseconds"),
        "reason": reason or "ended without a footer (crash or power loss, or the disk filled up)",
        "source": source.name,
        "source_bytes": str(size),
        "kept_bytes": str(kept),
        "ended_at": ended,
        "messages": str(messages),
        "chunks": str(chunks),
        "skipped_chunks": str(skipped),
    }
    writer.add_metadata(RECOVERY_METADATA, info)
    writer.finish()
    out.flush()
    os.fsync(out.fileno())
    return Recovery(source, output, False, messages, chunks, skipped, kept, size, ended)


def _copy(writer: Writer, record: object, schemas: dict[int, int], channels: dict[int, int]) -> int:
    """Write one schema, channel or message with the output's ids; 1 for a message written, else 0."""
    if isinstance(record, Schema):
        if record.id not in schemas:
            schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
    elif isinstance(record, Channel):
        if record.id not in channels:
            schema_id = schemas.get(record.schema_id, 0)
            channels[record.id] = writer.register_channel(
                record.topic, record.message_encoding, schema_id, dict(record.metadata)
            )
    elif isinstance(record, McapMessage):
        channel = channels.get(record.channel_id)
        if channel is None:
            return 0  # a message whose channel was in a skipped chunk cannot be decoded: dropped
        writer.add_message(channel, record.log_time, record.data, record.publish_time, record.sequence)
        return 1
    return 0


def _compression(src: IO[bytes], size: int) -> CompressionType:
    """The compression of the source's first chunk (zstd when there is none or it is unknown)."""
    position = src.tell()
    try:
        for record in StreamReader(src, skip_magic=True, emit_chunks=True, record_size_limit=size).records:
            if isinstance(record, Chunk):
                return _COMPRESSION.get(record.compression, CompressionType.ZSTD)
    except (McapError, struct.error, ValueError):
        pass
    finally:
        src.seek(position)
    return CompressionType.ZSTD


def _check(path: Path, messages: int) -> None:
    """Open the copy the way viewers do (indexed) and compare its statistics with what was written."""
    try:
        with path.open("rb") as f:
            summary = make_reader(f).get_summary()
    except (McapError, struct.error, ValueError) as exc:
        raise RecordingRecoveryError(f"the recovered copy {path} does not open with the indexed reader: {exc}") from exc
    if summary is None or summary.statistics is None or summary.statistics.message_count != messages:
        found = summary.statistics.message_count if summary and summary.statistics else None
        raise RecordingRecoveryError(f"the recovered copy {path} indexes {found} messages, not {messages}")


def fsync_directory(directory: Path) -> None:
    """Make a file's creation or rename in ``directory`` survive a power loss. Raises ``OSError``."""
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


__all__ = [
    "RECOVERY_METADATA",
    "Hold",
    "RecordingInUseError",
    "RecordingRecoveryError",
    "Recovery",
    "fsync_directory",
    "hold",
    "is_finished",
    "lock",
    "recover",
    "unfinished_files",
]
