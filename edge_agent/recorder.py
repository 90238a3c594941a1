"""The flight recorder: every step of the edge to MCAP files with protobuf schemas, off the control thread.

Topics (``<c>`` is ``/cart/<cart_id>``), each a protobuf channel whose schema travels in the file, so
Foxglove and the ``mcap`` readers decode them without our code::

    <c>/camera        foxglove.CompressedImage    the JPEG the model was sent (and the frames that
                                                  triggered a wall-contact retreat), format "jpeg"
    <c>/observation   bilivla.v1.Observation      as sent, *without* its JPEG: the bytes are on
                                                  <c>/camera once (half the file), and the frame whose
                                                  log time is the observation's capture time is its frame
    <c>/decision      bilivla.v1.Decision         every valid decision the edge received
    <c>/executed      bilivla.v1.ExecutedDecision what went to the drives (or was held) and why
    <c>/state         bilivla.v1.EdgeState        every state the edge published
    <c>/stage         bilivla.v1.StageCommand     as received, including those the edge ignored
    <c>/control       bilivla.v1.Control          as received, including those the edge ignored
    <c>/can/setpoint  bilivla.v1.JointState       every set-point sent to the drives (MOVE)
    <c>/can/actual    bilivla.v1.JointState       the drives' reported position, with every EdgeState
                                                  that knows it (none while a drive is not fresh)
    <c>/log           foxglove.Log                why a request failed, and the edge's warnings and errors

Clock: ``log_time`` (= ``publish_time``) is the edge's ``CLOCK_MONOTONIC`` at the event the message
describes (capture of the frame for camera and observation, arrival of a decision, the command sent to
the drives for executed and set-points, ``state_mono_ns`` for state, arrival of an operator command),
shifted onto UTC nanoseconds by one offset taken when the recorder starts. Foxglove shows wall-clock
time, messages keep the loop's order even if NTP steps the wall clock, and every ``*_mono_ns`` field is
``log_time - utc_minus_monotonic_ns`` (metadata ``bilivla`` of every file; the same for all files of a run).

Threads: ``on_step`` and ``on_message`` (edge loop, camera thread, Zenoh callbacks) take a timestamp and
append to a bounded queue, dropping the oldest entry when it is full (counted); they never block, never
raise and never serialise. The writer thread converts, serialises and writes. It closes the MCAP chunk in
progress at least every ``flush_period_s`` (≤ 1 s) and fsyncs the file after every chunk it closes (by
time or by ``chunk_size``; ``bilivla_edge_recorder_fsync_seconds``), and the folder after creating a file.
So a ``kill -9`` of the edge loses at most the last ``flush_period_s`` (the page cache survives the
process) and a power cut at most ``flush_period_s`` plus one fsync (on storage that honours flushes; with
``fsync = false`` a power cut can lose whatever the kernel had not yet written back, typically up to 30 s).
Files rotate by size and by age and are named ``<cart>_<UTC start>.mcap``. The recorder holds an
exclusive ``flock`` on the file it writes, so readers can tell a file still being written
(``edge_agent.recovery.in_use``) and no recovery rewrites it under the writer.

Recovery (``edge_agent.recovery``): a file cut by a kill, a power loss or a full disk has no footer, and
indexed readers refuse it. At start the recorder recovers the unfinished files it finds in its folder
(left by an earlier run) in a thread of its own, neither the control thread nor the writer; when
recording resumes after a full disk it recovers the file the disk-full abandoned the same way. Each
becomes a finished file (index, footer, a ``bilivla.recovery`` metadata record saying what was kept and
why it was unfinished); ``bilivla_edge_recorder_recoveries_total`` counts them by outcome.

Failures never reach the loop: free space below ``min_free_bytes``, ``ENOSPC`` or any other write error
stops writing with an alarm (one error log line, ``bilivla_edge_recorder_alarm`` = 1, drops counted by
reason in ``bilivla_edge_recorder_dropped_total``) and recording resumes in a new file once there is
room again. Safety behaviour does not depend on the recorder.

Reading: ``RecordingReader`` reads a finished file or one the edge never closed (killed, power cut,
disk full) record by record, up to its last complete chunk, and says which it was. Raises
``RecordingReadError`` (a ``ValueError``) for what is not an MCAP file.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import re
import shutil
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, NamedTuple

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.Log_pb2 import Log
from google.protobuf.message import Message
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Channel, Footer, Header, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set
from prometheus_client import CollectorRegistry, Gauge, Histogram
from prometheus_client import Counter as PromCounter

from edge_agent import recovery
from edge_agent.config import RecorderConfig
from edge_agent.records import StepRecord
from edge_agent.supervisor import CommandKind
from edge_agent.telemetry import executed_message
from protos import pb
from services.codec import encode_jpeg
from services.wire import joints_to_pb

if TYPE_CHECKING:
    from edge_agent.agent import EdgeAgent

log = logging.getLogger(__name__)

# Topic names below /cart/<cart_id>/.
CAMERA, OBSERVATION, DECISION, EXECUTED, STATE = "camera", "observation", "decision", "executed", "state"
STAGE, CONTROL, CAN_SETPOINT, CAN_ACTUAL, LOG = "stage", "control", "can/setpoint", "can/actual", "log"
TOPICS: tuple[str, ...] = (
    CAMERA,
    OBSERVATION,
    DECISION,
    EXECUTED,
    STATE,
    STAGE,
    CONTROL,
    CAN_SETPOINT,
    CAN_ACTUAL,
    LOG,
)
# Metadata record names: the run (first in every file) and, when a file is finished, its message count and
# the records dropped since the recorder started (dropped_<reason>).
RUN_METADATA, STATS_METADATA = "bilivla", "bilivla.recorder"
FRAME_ID = "endoscope"

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_RETRY_S, _MAX_RETRY_S = 2.0, 60.0
# fsync durations, seconds: a healthy SSD syncs a chunk in a few ms; past flush_period_s the writer lags.
_FSYNC_BUCKETS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)
# Why a file the recorder recovers was left unfinished (the bilivla.recovery metadata's reason).
LEFT_BY_EARLIER_RUN = "ended without a footer (crash or power loss): left unfinished by an earlier run of the edge"
_RESUME_MARGIN_BYTES = 64 * 1024 * 1024


def topic(cart_id: str, name: str) -> str:
    return f"/cart/{cart_id}/{name}"


def topic_name(full_topic: str) -> str:
    """``/cart/<id>/can/actual`` → ``can/actual``."""
    parts = full_topic.split("/", 3)
    return parts[3] if len(parts) == 4 and parts[1] == "cart" else full_topic


def software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("bilivla-deploy")
    except PackageNotFoundError:
        return "unknown"


@dataclass(frozen=True, slots=True)
class RecorderStats:
    """A snapshot of what the recorder did; ``alarm`` is empty while it is writing normally."""

    messages: int
    bytes: int
    files: tuple[Path, ...]
    dropped: dict[str, int]
    alarm: str
    queue_depth: int


@dataclass(frozen=True, slots=True)
class _LogLine:
    level: int
    name: str
    text: str
    file: str
    line: int


class _LogTap(logging.Handler):
    """Puts the edge's warnings and errors into the recording (enqueue only)."""

    def __init__(self, recorder: FlightRecorder) -> None:
        super().__init__(logging.WARNING)
        self._recorder = recorder

    def emit(self, record: logging.LogRecord) -> None:
        if record.name == __name__:
            return  # the recorder's own alarms: written nowhere while it cannot write
        try:
            text = record.getMessage()
        except Exception:
            text = str(record.msg)
        self._recorder._offer(_LogLine(record.levelno, record.name, text, record.pathname, record.lineno))


class _OpenFile:
    """One MCAP file being written: schemas and channels are registered on first use."""

    def __init__(self, path: Path, stream: IO[bytes], writer: Writer, started_mono: float) -> None:
        self.path = path
        self.stream = stream
        self.writer = writer
        self.started_mono = started_mono
        self.channels: dict[str, int] = {}
        self.schemas: dict[str, int] = {}
        self.messages = 0
        self.reported_bytes = 0  # of this file, added to bilivla_edge_recorder_written_bytes_total
        self.pending_bytes = 0  # of messages in the chunk in progress


class FlightRecorder:
    """Records the edge to MCAP (module docstring). ``start()`` it, hand it to the agent with
    ``attach(agent)``, and ``close()`` it after the agent: close drains the queue and finishes the file."""

    def __init__(
        self,
        config: RecorderConfig,
        cart_id: str,
        registry: CollectorRegistry | None = None,
        *,
        run_info: dict[str, str] | None = None,
        jpeg_quality: int = 85,
        capture_log: bool = False,
    ) -> None:
        self.config = config
        self.cart_id = cart_id
        self.directory = Path(config.directory)
        self._run_info = dict(run_info or {})
        self._jpeg_quality = jpeg_quality
        # One offset for the whole run: log_time = monotonic ns + this (module docstring).
        self.utc_minus_monotonic_ns = time.time_ns() - time.monotonic_ns()
        self._topics = {name: topic(cart_id, name) for name in TOPICS}
        self._compression = _COMPRESSION[config.compression]
        self._resume_free = max(int(1.5 * config.min_free_bytes), config.min_free_bytes + _RESUME_MARGIN_BYTES)
        # The queue: producers append under this lock (O(1)), the writer swaps it out whole.
        self._cond = threading.Condition(threading.Lock())
        self._queue: deque[tuple[int, object]] = deque()
        self._closing = False
        self._thread: threading.Thread | None = None
        self._log_tap = _LogTap(self) if capture_log else None
        # Writer-thread state.
        self._file: _OpenFile | None = None
        self._files: list[Path] = []
        # Left unfinished by an alarm, held (shared lock) until recording resumes and they are recovered.
        self._abandoned: list[tuple[Path, str, IO[bytes] | None]] = []
        self._alarm = ""
        self._retry_at = 0.0
        self._retry_s = _RETRY_S
        self._retrying = False
        self._descriptor_sets: dict[str, bytes] = {}
        self._messages = 0
        self._bytes_closed = 0
        self._dropped: Counter[str] = Counter()
        self._dropped_queue = 0  # counted under the queue lock by producers
        registry = registry if registry is not None else CollectorRegistry()
        self._m_messages = PromCounter(
            "bilivla_edge_recorder_messages_total", "Messages written to the flight recorder.", registry=registry
        )
        self._m_bytes = PromCounter(
            "bilivla_edge_recorder_written_bytes_total",
            "Bytes of finished MCAP data handed to the OS.",
            registry=registry,
        )
        self._m_dropped = PromCounter(
            "bilivla_edge_recorder_dropped_total",
            "Records the flight recorder did not write, by reason: queue_full, disk_full, write_error.",
            ["reason"],
            registry=registry,
        )
        self._m_files = PromCounter(
            "bilivla_edge_recorder_files_total", "MCAP files the flight recorder opened.", registry=registry
        )
        self._m_alarm = Gauge(
            "bilivla_edge_recorder_alarm",
            "1 while the flight recorder is not writing (no free space or a write error: see the edge log).",
            registry=registry,
        )
        self._m_depth = Gauge(
            "bilivla_edge_recorder_queue_depth", "Records waiting for the writer thread.", registry=registry
        )
        self._m_fsync = Histogram(
            "bilivla_edge_recorder_fsync_seconds",
            "Time of one fsync of a recording after a chunk was closed (in the writer thread).",
            buckets=_FSYNC_BUCKETS,
            registry=registry,
        )
        self._m_recoveries = PromCounter(
            "bilivla_edge_recorder_recoveries_total",
            "Unfinished recordings (crash, power loss, full disk) the recorder rewrote as finished files, "
            "by outcome: recovered, failed (see the edge log).",
            ["outcome"],
            registry=registry,
        )
        for reason in ("queue_full", "disk_full", "write_error"):  # series at 0 from the start (alerts)
            self._m_dropped.labels(reason=reason)
        for outcome in ("recovered", "failed", "no_room"):
            self._m_recoveries.labels(outcome=outcome)
        # Files to recover, handed from the writer thread to the recovery thread: (path, why unfinished,
        # the open file that holds its shared lock until then, if any).
        self._to_recover: deque[tuple[Path, str, IO[bytes] | None]] = deque()
        self._recover_wake = threading.Event()
        self._recovery_thread: threading.Thread | None = None
        self.recovered: list[recovery.Recovery] = []

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        # Leftovers of an earlier run, listed before this run's first file exists (it would be held anyway).
        for path in recovery.unfinished_files(self.directory):
            self._to_recover.append((path, LEFT_BY_EARLIER_RUN, None))
        self._thread = threading.Thread(target=self._run, name="flight-recorder", daemon=True)
        self._thread.start()
        self._recovery_thread = threading.Thread(target=self._recover_files, name="recording-recovery", daemon=True)
        self._recovery_thread.start()
        self._recover_wake.set()
        if self._log_tap is not None:
            logging.getLogger().addHandler(self._log_tap)
        log.info(
            "recording to %s (chunks closed every %.2f s; new file every %.0f MiB or %.0f s)",
            self.directory,
            self.config.flush_period_s,
            self.config.rotate_bytes / 2**20,
            self.config.rotate_s,
        )

    def attach(self, agent: EdgeAgent) -> None:
        """Subscribe to the agent's steps and wire messages (before ``agent.start()``)."""
        agent.subscribers.append(self)
        agent.message_listeners.append(self.on_message)

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, finish the file (index and footer) and stop the writer thread."""
        if self._log_tap is not None:
            logging.getLogger().removeHandler(self._log_tap)
        with self._cond:
            self._closing = True
            self._cond.notify()
        end = time.monotonic() + timeout_s
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("the flight recorder did not finish within %.0f s: its last file stays unfinished", timeout_s)
            self._thread = None
        if self._recovery_thread is not None:
            self._recover_wake.set()  # it ends after the file in progress; the rest waits for the next start
            self._recovery_thread.join(max(0.1, end - time.monotonic()))
            self._recovery_thread = None
        for _path, _why, holder in [*self._to_recover, *self._abandoned]:
            if holder is not None:
                holder.close()
        self._to_recover.clear()
        self._abandoned.clear()

    # ------------------------------------------------------------------ producers (any thread)
    def on_step(self, record: StepRecord) -> None:
        """EdgeSubscriber: one command the edge executed, with its frame, decision and why."""
        self._offer(record)

    def on_message(self, message: Message) -> None:
        """A wire message the edge built or received (``EdgeAgent.message_listeners``)."""
        self._offer(message)

    def _offer(self, payload: object) -> None:
        item = (time.monotonic_ns(), payload)
        with self._cond:
            if self._closing:
                return  # the recorder is closed: nothing more is written
            if len(self._queue) >= self.config.queue_size:
                self._queue.popleft()
                self._dropped_queue += 1
            self._queue.append(item)
            self._cond.notify()

    # ------------------------------------------------------------------ state
    def stats(self) -> RecorderStats:
        with self._cond:
            depth = len(self._queue)
            dropped = Counter(self._dropped)
            if self._dropped_queue:
                dropped["queue_full"] += self._dropped_queue
        current = self._file
        size = self._bytes_closed + (_tell(current.stream) if current is not None else 0)
        return RecorderStats(self._messages, size, tuple(self._files), dict(dropped), self._alarm, depth)

    # ------------------------------------------------------------------ the writer thread
    def _run(self) -> None:
        period = self.config.flush_period_s
        next_flush = time.monotonic() + period
        seen_queue_drops = 0
        while True:
            with self._cond:
                if not self._queue and not self._closing:
                    self._cond.wait(max(0.0, next_flush - time.monotonic()))
                batch, self._queue = self._queue, deque()
                closing = self._closing
                queue_drops = self._dropped_queue
            if queue_drops != seen_queue_drops:
                self._m_dropped.labels(reason="queue_full").inc(queue_drops - seen_queue_drops)
                seen_queue_drops = queue_drops
            self._m_depth.set(len(batch))
            for handed_ns, payload in batch:
                try:
                    self._handle(handed_ns, payload)
                except Exception:  # never let the writer die: count and go on
                    log.exception("flight recorder: could not record a %s", type(payload).__name__)
                    self._drop("write_error")
            now = time.monotonic()
            if now >= next_flush or closing:
                self._flush(now)
                next_flush = now + period
            if closing and not batch:
                break
        self._close_file()

    def _handle(self, handed_ns: int, payload: object) -> None:
        if not self._writable():
            self._drop(self._alarm_reason)
            return
        for name, message, mono_ns, sequence in self._convert(handed_ns, payload):
            if not self._write(name, message, mono_ns, sequence):
                self._drop(self._alarm_reason)
                return

    def _convert(self, handed_ns: int, payload: object) -> Iterator[tuple[str, Message, int, int]]:
        """(topic name, message, edge monotonic ns, MCAP sequence) for one queued record."""
        if isinstance(payload, StepRecord):
            yield from self._step_messages(payload)
        elif isinstance(payload, pb.Observation):
            observation = pb.Observation()
            observation.CopyFrom(payload)
            observation.ClearField("jpeg")  # on <c>/camera (module docstring)
            yield OBSERVATION, observation, payload.capture_mono_ns, payload.seq
        elif isinstance(payload, pb.EdgeState):
            yield STATE, payload, payload.state_mono_ns, payload.seq
            if payload.joints_actual_known:  # unknown (a drive not fresh): no sample, never a 0
                actual = pb.JointState()
                actual.CopyFrom(payload.joints_actual)
                yield CAN_ACTUAL, actual, payload.state_mono_ns, 0
        elif isinstance(payload, pb.StageCommand):
            yield STAGE, payload, handed_ns, 0
        elif isinstance(payload, pb.Control):
            yield CONTROL, payload, handed_ns, 0
        elif isinstance(payload, _LogLine):
            yield (
                LOG,
                Log(
                    timestamp=self._timestamp(handed_ns),
                    level=_log_level(payload.level),
                    message=payload.text,
                    name=payload.name,
                    file=payload.file,
                    line=payload.line,
                ),
                handed_ns,
                0,
            )
        else:
            log.debug("flight recorder: nothing to record for a %s", type(payload).__name__)

    def _step_messages(self, record: StepRecord) -> Iterator[tuple[str, Message, int, int]]:
        seq = record.seq
        if record.frame is not None:
            jpeg = record.jpeg if record.jpeg is not None else encode_jpeg(record.frame.image, self._jpeg_quality)
            # The same expression as Observation.capture_mono_ns: the frame and its observation match exactly.
            captured_ns = int(record.frame.captured_mono * 1e9)
            image = CompressedImage(timestamp=self._timestamp(captured_ns), frame_id=FRAME_ID, data=jpeg, format="jpeg")
            yield CAMERA, image, captured_ns, seq
        result = record.result
        if result is not None:
            arrived_ns = int((result.started_mono + result.latency_s) * 1e9)
            if result.decision is not None:
                yield DECISION, result.decision.message, arrived_ns, seq
            elif result.failure is not None:
                text = f"request seq {seq}: {result.failure.value}"
                line = Log(
                    timestamp=self._timestamp(arrived_ns),
                    level=Log.WARNING,
                    message=f"{text}: {result.detail}" if result.detail else text,
                    name="edge_agent.inference",
                )
                yield LOG, line, arrived_ns, seq
        sent_ns = int(record.sent_mono * 1e9)
        yield EXECUTED, executed_message(self.cart_id, record), sent_ns, seq
        if record.command.kind is CommandKind.MOVE:
            yield CAN_SETPOINT, joints_to_pb(record.command.target), sent_ns, seq

    def _timestamp(self, mono_ns: int) -> Timestamp:
        utc_ns = mono_ns + self.utc_minus_monotonic_ns
        return Timestamp(seconds=utc_ns // 1_000_000_000, nanos=utc_ns % 1_000_000_000)

    # ------------------------------------------------------------------ files
    @property
    def _alarm_reason(self) -> str:
        return "disk_full" if self._alarm.startswith("disk full") else "write_error"

    def _writable(self) -> bool:
        """True when a file is open or one may be opened; retries after an alarm."""
        if not self._alarm:
            return True
        now = time.monotonic()
        if now < self._retry_at:
            return False
        free = _free_bytes(self.directory)
        if free is not None and free < self._resume_free:
            self._retry_at = now + self._retry_s
            return False
        alarm, self._alarm = self._alarm, ""
        self._retrying = True
        try:
            opened = self._open_file()
        finally:
            self._retrying = False
        if opened is None:
            self._retry_s = min(_MAX_RETRY_S, self._retry_s * 2)
            return False
        log.warning("recording resumed after %r; %s records were dropped", alarm, sum(self._dropped.values()))
        self._m_alarm.set(0)
        self._retry_s = _RETRY_S
        why = f"ended without a footer: the recorder stopped writing it ({alarm}) while the edge ran on"
        self._to_recover.extend((path, why, holder) for path, _, holder in self._abandoned)
        self._abandoned.clear()
        self._recover_wake.set()
        return True

    def _write(self, name: str, message: Message, mono_ns: int, sequence: int) -> bool:
        current = self._file or self._open_file()
        if current is None:
            return False
        try:
            channel = current.channels.get(name)
            if channel is None:
                channel = self._register(current, name, message)
            log_ns = mono_ns + self.utc_minus_monotonic_ns
            data = message.SerializeToString()
            written = current.stream.tell()
            current.writer.add_message(channel, log_ns, data, log_ns, sequence % 2**32)
            # The writer closed a chunk (by chunk_size), this message included, if the stream moved.
            closed_chunk = current.stream.tell() != written
            if closed_chunk:
                self._sync(current)
        except OSError as exc:
            self._raise_alarm(exc)
            return False
        current.messages += 1
        self._messages += 1
        self._m_messages.inc()
        # Bytes in the chunk in progress.
        current.pending_bytes = 0 if closed_chunk else current.pending_bytes + len(data) + 31
        if current.stream.tell() + current.pending_bytes >= self.config.rotate_bytes:
            self._close_file()  # by size: the next message opens the next file
        return True

    def _register(self, current: _OpenFile, name: str, message: Message) -> int:
        full_name = message.DESCRIPTOR.full_name
        schema = current.schemas.get(full_name)
        if schema is None:
            data = self._descriptor_sets.get(full_name)
            if data is None:
                data = build_file_descriptor_set(type(message)).SerializeToString()
                self._descriptor_sets[full_name] = data
            schema = current.writer.register_schema(full_name, "protobuf", data)
            current.schemas[full_name] = schema
        channel = current.writer.register_channel(self._topics[name], "protobuf", schema)
        current.channels[name] = channel
        return channel

    def _open_file(self) -> _OpenFile | None:
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            self._raise_alarm(exc)
            return None
        if not self._enough_space():
            return None
        now = datetime.now(UTC)
        stem = f"{_safe(self.cart_id)}_{now:%Y%m%dT%H%M%S}.{now.microsecond // 1000:03d}Z"
        stream: IO[bytes] | None = None
        try:
            for attempt in range(100):
                path = self.directory / (f"{stem}.mcap" if attempt == 0 else f"{stem}-{attempt}.mcap")
                try:
                    stream = open(path, "xb")  # noqa: SIM115 - closed in _close_file
                    recovery.lock(stream)  # held while it is written (module docstring)
                    break
                except FileExistsError:
                    continue
            else:
                raise FileExistsError(errno.EEXIST, "no free file name", str(self.directory / stem))
            writer = Writer(stream, chunk_size=self.config.chunk_size, compression=self._compression)
            writer.start(library=f"bilivla-deploy/{software_version()} {LIBRARY_IDENTIFIER}")
            info = {
                "cart_id": self.cart_id,
                "software": software_version(),
                "utc_minus_monotonic_ns": str(self.utc_minus_monotonic_ns),
                "started_utc": now.isoformat(),
                "file_index": str(len(self._files)),
                "previous_file": self._files[-1].name if self._files else "",
                **self._run_info,
            }
            writer.add_metadata(RUN_METADATA, info)
            stream.flush()  # the header is on disk even if the edge dies before the first chunk
            if self.config.fsync:  # … and, with the folder's entry, even if the power goes
                os.fsync(stream.fileno())
                recovery.fsync_directory(self.directory)
        except OSError as exc:
            if stream is not None:
                with contextlib.suppress(OSError):
                    stream.close()
            self._raise_alarm(exc)
            return None
        self._file = _OpenFile(path, stream, writer, time.monotonic())
        self._files.append(path)
        self._m_files.inc()
        log.info("recording to %s", path)
        return self._file

    def _flush(self, now: float) -> None:
        """Close the chunk in progress (the ≤ 1 s promise); rotate; check the free space."""
        current = self._file
        if current is None:
            return
        try:
            current.writer.flush()
            current.pending_bytes = 0
            self._sync(current)
        except OSError as exc:
            self._raise_alarm(exc)
            return
        self._report_bytes(current)
        if not self._enough_space():
            return
        if now - current.started_mono >= self.config.rotate_s:
            self._close_file()  # by age (by size: in _write)

    def _sync(self, current: _OpenFile) -> None:
        """Hand the chunks written so far to the disk (module docstring). Raises ``OSError``."""
        current.stream.flush()
        if self.config.fsync:
            started = time.perf_counter()
            os.fsync(current.stream.fileno())
            self._m_fsync.observe(time.perf_counter() - started)

    def _enough_space(self) -> bool:
        free = _free_bytes(self.directory)
        if free is not None and free < self.config.min_free_bytes:
            limit = self.config.min_free_bytes
            self._raise_alarm(None, f"disk full: {free / 1e6:.0f} MB free, below min_free_bytes ({limit / 1e6:.0f} MB)")
            return False
        return True

    def _raise_alarm(self, exc: OSError | None, text: str = "") -> None:
        """Stop writing: abandon (or finish, when there is room) the file and say so once."""
        if exc is not None:
            text = f"disk full ({exc})" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else f"write error ({exc})"
        first = not self._alarm and not self._retrying
        self._alarm = text
        self._retry_at = time.monotonic() + self._retry_s
        self._m_alarm.set(1)
        self._close_file(finish=exc is None)
        if first:
            log.error(
                "flight recorder stopped: %s in %s; the edge goes on unrecorded, records are dropped and "
                "counted (bilivla_edge_recorder_dropped_total) until there is room again",
                text,
                self.directory,
            )

    def _close_file(self, finish: bool = True) -> None:
        current, self._file = self._file, None
        if current is None:
            return
        finished = False
        try:
            if finish:
                stats = {
                    "messages": str(current.messages),
                    **{f"dropped_{k}": str(v) for k, v in self._dropped.items()},
                }
                with self._cond:
                    stats["dropped_queue_full"] = str(self._dropped_queue)
                current.writer.add_metadata(STATS_METADATA, stats)
                current.writer.finish()
                current.stream.flush()
                self._report_bytes(current)
                os.fsync(current.stream.fileno())
                finished = True
        except OSError as exc:
            log.warning("flight recorder: %s left unfinished (%s); it reads up to its last chunk", current.path, exc)
        finally:
            self._bytes_closed += _tell(current.stream)
            with contextlib.suppress(OSError):
                current.stream.close()  # releases its exclusive lock
            if not finished:
                self._abandoned.append((current.path, "", _hold_shared(current.path)))

    # ------------------------------------------------------------------ the recovery thread
    def _recover_files(self) -> None:
        """Rewrite unfinished files as finished ones, one at a time, until the recorder closes."""
        while True:
            self._recover_wake.wait()
            self._recover_wake.clear()
            while self._to_recover and not self._closing:
                path, why, holder = self._to_recover.popleft()
                if holder is not None:
                    holder.close()  # recover() takes the exclusive lock
                self._recover(path, why)
            if self._closing:
                return

    def _recover(self, path: Path, why: str) -> None:
        try:
            size = path.stat().st_size
        except OSError:
            return  # moved or deleted meanwhile
        free = _free_bytes(path.parent)
        if free is not None and free - size < self.config.min_free_bytes:
            self._m_recoveries.labels(outcome="no_room").inc()
            log.warning(
                "flight recorder: not recovering %s now (%.0f MB; %.0f MB free, min_free_bytes %.0f MB): it stays "
                "unfinished until the next start or `bilivla record recover`",
                path,
                size / 1e6,
                free / 1e6,
                self.config.min_free_bytes / 1e6,
            )
            return
        try:
            result = recovery.recover(path, reason=why)
        except recovery.RecordingInUseError:
            log.info("flight recorder: %s is held by another process; not recovering it", path)
            return
        except Exception as exc:  # never let this thread die: count and go on
            self._m_recoveries.labels(outcome="failed").inc()
            log.error("flight recorder: could not recover %s: %s", path, exc)
            return
        if result.already_finished:
            return
        self.recovered.append(result)
        self._m_recoveries.labels(outcome="recovered").inc()
        log.warning(
            "flight recorder: recovered %s (%s): %d messages in %d chunks, %d of %d bytes kept (read up to %s)",
            path.name,
            why,
            result.messages,
            result.chunks,
            result.kept_bytes,
            result.source_bytes,
            result.ended,
        )

    def _report_bytes(self, current: _OpenFile) -> None:
        size = _tell(current.stream)
        self._m_bytes.inc(max(0, size - current.reported_bytes))
        current.reported_bytes = max(size, current.reported_bytes)

    def _drop(self, reason: str) -> None:
        with self._cond:  # stats() copies it from another thread
            self._dropped[reason] += 1
        self._m_dropped.labels(reason=reason).inc()


def _log_level(level: int) -> Log.Level.ValueType:
    for threshold, value in ((logging.CRITICAL, Log.FATAL), (logging.ERROR, Log.ERROR), (logging.WARNING, Log.WARNING)):
        if level >= threshold:
            return value
    return Log.INFO


def _hold_shared(path: Path) -> IO[bytes] | None:
    """An open file holding ``path``'s shared lock (``recovery.Hold.WAITING``), or None if it cannot."""
    try:
        holder = path.open("rb")
    except OSError:
        return None
    if not recovery.lock(holder, shared=True):
        holder.close()
        return None
    return holder


def _tell(stream: IO[bytes]) -> int:
    try:
        return stream.tell()
    except (OSError, ValueError):
        return 0


def _free_bytes(directory: Path) -> int | None:
    try:
        return shutil.disk_usage(directory).free
    except OSError:
        return None  # not there yet: opening the file will say what is wrong


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", text) or "cart"


# ---------------------------------------------------------------------- reading


class RecordingReadError(ValueError):
    """The file is missing or is not an MCAP file."""


class Recorded(NamedTuple):
    """One message of a recording, decoded."""

    topic: str  # the full topic, e.g. /cart/cart-1/executed
    name: str  # the topic below /cart/<id>/, e.g. executed
    schema: str  # e.g. bilivla.v1.ExecutedDecision
    log_time_ns: int  # UTC ns (module docstring)
    sequence: int
    message: Any


_KNOWN: dict[str, Callable[[bytes], Any]] = {
    cls.DESCRIPTOR.full_name: cls.FromString
    for cls in (
        pb.Observation,
        pb.Decision,
        pb.ExecutedDecision,
        pb.EdgeState,
        pb.StageCommand,
        pb.Control,
        pb.JointState,
        CompressedImage,
        Log,
    )
}


# What an unfinished file's reader says (after a kill, a power cut or a full disk, nobody can tell which
# from the file; the recorder's own recoveries write the reason into the bilivla.recovery metadata).
NO_FOOTER = "ended without a footer (crash or power loss, or the disk filled up)"
BEING_WRITTEN = "still being written by a running edge (it holds the file)"
WAITING = (
    "not finished yet: the running edge stopped writing it (a full disk or a write error) and holds it "
    "to recover it itself once there is room"
)
RECOVER_HINT = "`bilivla record recover FILE` makes it open in indexed readers (Foxglove)"


class RecordingReader:
    """Reads a recording in file order, finished or not. After ``messages()`` is exhausted,
    ``complete`` says whether the file had its footer and ``ended_early`` why it did not; ``hold``
    who held it when it was opened (``recovery.Hold``), ``recovered`` the ``bilivla.recovery``
    metadata of a file rewritten by ``edge_agent.recovery`` (empty otherwise)."""

    def __init__(self, path: str | Path, decode_with_file_schemas: bool = False) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise RecordingReadError(f"{self.path} does not exist")
        self._dynamic = decode_with_file_schemas
        self.hold = recovery.hold(self.path)
        self.complete = False
        self.ended_early = ""
        self.library = ""
        self.metadata: dict[str, dict[str, str]] = {}
        self.bytes_read = 0

    @property
    def utc_minus_monotonic_ns(self) -> int:
        return int(self.metadata.get(RUN_METADATA, {}).get("utc_minus_monotonic_ns", "0"))

    @property
    def recovered(self) -> dict[str, str]:
        return self.metadata.get(recovery.RECOVERY_METADATA, {})

    def _unfinished(self, where: str) -> str:
        if self.hold is recovery.Hold.WRITING:
            return f"{BEING_WRITTEN}: read up to {where}"
        if self.hold is recovery.Hold.WAITING:
            return f"{WAITING}: read up to {where}"
        return f"{NO_FOOTER}: read up to {where}; {RECOVER_HINT}"

    def messages(self) -> Iterator[Recorded]:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        decoders: dict[int, Callable[[bytes], Any]] = {}
        factory = DecoderFactory()
        with self.path.open("rb") as f:
            if self.path.stat().st_size == 0:
                self.ended_early = "empty file: the edge stopped before its first write"
                return
            reader = StreamReader(f)
            try:
                for record in reader.records:
                    if isinstance(record, Header):
                        self.library = record.library
                    elif isinstance(record, Schema):
                        schemas[record.id] = record
                    elif isinstance(record, Channel):
                        channels[record.id] = record
                    elif isinstance(record, Metadata):
                        self.metadata[record.name] = dict(record.metadata)
                    elif isinstance(record, Footer):
                        self.complete = True
                    elif isinstance(record, McapMessage):
                        channel = channels[record.channel_id]
                        schema = schemas.get(channel.schema_id)
                        decode = decoders.get(channel.id)
                        if decode is None:
                            decode = self._decoder(factory, channel, schema)
                            decoders[channel.id] = decode
                        yield Recorded(
                            channel.topic,
                            topic_name(channel.topic),
                            schema.name if schema is not None else "",
                            record.log_time,
                            record.sequence,
                            decode(record.data),
                        )
            except InvalidMagic as exc:
                raise RecordingReadError(f"{self.path} is not an MCAP file") from exc
            except EndOfFile:
                self.ended_early = self._unfinished("its last complete chunk")
            except McapError as exc:
                self.ended_early = self._unfinished(f"byte {f.tell()} (then unreadable: {exc})")
            finally:
                self.bytes_read = f.tell()

    def _decoder(self, factory: DecoderFactory, channel: Channel, schema: Schema | None) -> Callable[[bytes], Any]:
        known = _KNOWN.get(schema.name) if schema is not None and not self._dynamic else None
        decode = known or factory.decoder_for(channel.message_encoding, schema)
        if decode is None:
            raise RecordingReadError(f"{self.path}: {channel.topic} has no protobuf schema")
        return decode


__all__ = [
    "TOPICS",
    "FlightRecorder",
    "Recorded",
    "RecorderStats",
    "RecordingReadError",
    "RecordingReader",
    "topic",
    "topic_name",
]
