"""Recovery of unfinished flight recordings (``edge_agent.recovery``, ``bilivla record recover``).

Files are cut the ways a crash leaves them (after a chunk, inside a chunk, inside the summary, a power
loss's zero-filled tail, a torn chunk in the middle) and must open afterwards with the stock indexed
reader (``mcap.reader.make_reader``, as Foxglove reads), holding exactly the messages of the chunks that
were whole. The oracle is the stock mcap library read of the original file, not our reader. The edge
process tests (a real kill -9, a real ENOSPC on a tmpfs) are in ``tests/test_recorder.py``.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_protobuf.decoder import DecoderFactory
from prometheus_client import CollectorRegistry
from typer.testing import CliRunner

from apps.record import record_app
from edge_agent.recorder import NO_FOOTER, WAITING, RecordingReader
from edge_agent.recovery import (
    Hold,
    RecordingInUseError,
    RecordingRecoveryError,
    hold,
    is_finished,
    recover,
    unfinished_files,
)
from services.domain import Stage
from tests.test_recorder import _config, _files, _recorder, _Run, _tiny_filesystem

Messages = list[tuple[str, int, int, bytes]]  # (topic, log time, sequence, data) in file order


def _messages(path: Path) -> Messages:
    """Every message of a finished file through the stock indexed reader, decoded with its own schemas."""
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        out = []
        for _schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert decoded is not None
            out.append((channel.topic, message.log_time, message.sequence, bytes(message.data)))
        return out


def _chunks(path: Path) -> list[tuple[int, int, int]]:
    """(start byte, end byte, messages) of each chunk of a file, from the stock stream reader."""
    out = []
    with path.open("rb") as f:
        start = 8
        for record in StreamReader(f, emit_chunks=True).records:
            end = f.tell()
            if isinstance(record, Chunk):
                out.append((start, end, sum(1 for r in breakup_chunk(record) if type(r).__name__ == "Message")))
            start = end
    return out


@pytest.fixture(scope="module")
def original(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished recording of 40 steps with a chunk closed every few steps."""
    directory = tmp_path_factory.mktemp("original")
    with _recorder(_config(directory, flush_period_s=0.05)) as recorder:
        run = _Run(recorder)
        run.operator(Stage.ENTRY_NAVIGATION)
        for _ in range(40):
            run.step()
            time.sleep(0.01)
    (path,) = _files(directory)
    assert len(_chunks(path)) >= 6
    return path


def _cut(original: Path, how: str, out: Path) -> tuple[Path, int]:
    """A copy of ``original`` damaged ``how``, and how many of its messages are in whole chunks."""
    data = bytearray(original.read_bytes())
    chunks = _chunks(original)
    total = sum(n for *_, n in chunks)
    if how == "after a chunk":  # kill -9 between two chunks: the file ends with a whole chunk and its index
        end, kept = chunks[-3][1], sum(n for *_, n in chunks[:-2])
        data = data[:end]
    elif how == "inside a chunk":  # ENOSPC or a kill while the chunk was written
        start, end, _ = chunks[-2]
        data, kept = data[: (start + end) // 2], sum(n for *_, n in chunks[:-2])
    elif how == "inside the summary":  # cut while the footer was written
        data, kept = data[:-20], total
    elif how == "power loss":  # size extended, data blocks never written: zeros after the last synced chunk
        end = chunks[-3][1]
        data, kept = data[:end] + bytes(64 * 1024), sum(n for *_, n in chunks[:-2])
    elif how == "torn chunk":  # one chunk in the middle damaged (its CRC fails), the rest whole
        start, end, lost = chunks[2]
        data[(start + end) // 2] ^= 0xFF
        data, kept = data[: chunks[-1][1]], total - lost
    else:
        raise AssertionError(how)
    path = out / f"{how.replace(' ', '-')}.mcap"
    path.write_bytes(bytes(data))
    return path, kept


CUTS = ["after a chunk", "inside a chunk", "inside the summary", "power loss", "torn chunk"]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("how", CUTS)
def test_a_cut_recording_opens_with_the_indexed_reader_after_recover(original: Path, how: str, tmp_path: Path) -> None:
    path, kept = _cut(original, how, tmp_path)
    assert not is_finished(path)
    with path.open("rb") as f, pytest.raises(Exception):  # noqa: B017 - whatever the stock reader raises
        make_reader(f).get_summary()  # the symptom: indexed readers refuse it
    result = recover(path)
    assert not result.already_finished and result.output == path and result.messages == kept
    assert result.skipped_chunks == (1 if how == "torn chunk" else 0)
    assert is_finished(path) and not list(tmp_path.glob(".*"))  # no temporary copy left
    recovered = _messages(path)
    assert len(recovered) == kept
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == kept and summary.chunk_indexes
    # Exactly the original's messages, byte for byte and in order, less those of the lost chunks.
    originals = _messages(original)
    if how == "torn chunk":
        assert set(recovered) < set(originals) and recovered == [m for m in originals if m in set(recovered)]
    else:
        assert recovered == originals[:kept]
    # What was kept and why, in the file; the run's own metadata survives.
    reader = RecordingReader(path)
    list(reader.messages())
    assert reader.complete and reader.metadata["bilivla"]["cart_id"] == "cart-rec"
    info = reader.recovered
    assert info["messages"] == str(kept) and int(info["kept_bytes"]) <= int(info["source_bytes"])
    assert "crash or power loss" in info["reason"]
    # A second recover leaves the finished file alone.
    before = path.read_bytes()
    assert recover(path).already_finished and path.read_bytes() == before


@pytest.mark.timeout(60)
def test_record_recover_and_inspect_on_the_command_line(original: Path, tmp_path: Path) -> None:
    path, kept = _cut(original, "inside a chunk", tmp_path)
    inspected = CliRunner().invoke(record_app, ["inspect", "--json", str(path)])
    summary = json.loads(inspected.output)
    assert summary["complete"] is False and summary["held"] == "none"
    assert summary["ends_early"].startswith(NO_FOOTER) and "bilivla record recover" in summary["ends_early"]
    assert "stopped" not in summary["ends_early"]
    # --output leaves the original as it is.
    copy = tmp_path / "copy.mcap"
    before = path.read_bytes()
    out = CliRunner().invoke(record_app, ["recover", str(path), "--output", str(copy)])
    assert out.exit_code == 0, out.output
    assert f"recovered {kept} messages" in out.output and path.read_bytes() == before
    assert len(_messages(copy)) == kept
    again = CliRunner().invoke(record_app, ["recover", str(path), "--output", str(copy)])
    assert again.exit_code == 2 and "exists" in again.output and len(_messages(copy)) == kept
    # In place, then inspect says where it came from.
    assert CliRunner().invoke(record_app, ["recover", str(path)]).exit_code == 0
    text = CliRunner().invoke(record_app, ["inspect", str(path)]).output
    assert "recovered" in text and "ended without a footer (crash or power loss" in text
    finished = CliRunner().invoke(record_app, ["recover", str(path)])
    assert finished.exit_code == 0 and "finished already" in finished.output
    # Bad input: a clear error, nothing written.
    (tmp_path / "notes.mcap").write_text("not a recording")
    empty = tmp_path / "empty.mcap"
    empty.touch()
    bad = CliRunner().invoke(record_app, ["recover", str(tmp_path / "notes.mcap"), str(empty), str(tmp_path / "no")])
    assert bad.exit_code == 2
    assert "not an MCAP recording" in bad.output and "is empty" in bad.output and "cannot open" in bad.output
    assert (tmp_path / "notes.mcap").read_text() == "not a recording" and not list(tmp_path.glob(".*"))


@pytest.mark.timeout(60)
def test_a_file_being_written_is_never_rewritten(tmp_path: Path) -> None:
    with _recorder(_config(tmp_path, flush_period_s=0.05)) as recorder:
        run = _Run(recorder)
        for _ in range(3):
            run.step()
        deadline = time.monotonic() + 10
        while recorder.stats().messages < 21 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)  # a chunk closed
        (path,) = _files(tmp_path)
        assert hold(path) is Hold.WRITING and unfinished_files(tmp_path) == []
        size = path.stat().st_size
        for output in (None, tmp_path / "copy.mcap"):
            with pytest.raises(RecordingInUseError, match="held by a running edge"):
                recover(path, output)
        assert path.stat().st_size >= size and not (tmp_path / "copy.mcap").exists()
        summary = json.loads(CliRunner().invoke(record_app, ["inspect", "--json", str(path)]).output)
        assert summary["held"] == "writing" and "still being written by a running edge" in summary["ends_early"]
    assert hold(path) is Hold.NONE and is_finished(path)  # closed: finished, and nobody holds it


@pytest.mark.timeout(60)
def test_the_recorder_recovers_leftovers_at_start_in_its_own_thread(
    original: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    leftover, kept = _cut(original, "inside a chunk", tmp_path)
    registry = CollectorRegistry()
    caplog.set_level(logging.WARNING, "edge_agent.recorder")
    with _recorder(_config(tmp_path), registry=registry) as recorder:
        run = _Run(recorder)
        deadline = time.monotonic() + 20
        while not recorder.recovered and time.monotonic() < deadline:
            run.step()  # the loop goes on recording while the leftover is rewritten
            time.sleep(0.02)
        assert [r.source for r in recorder.recovered] == [leftover]
    assert registry.get_sample_value("bilivla_edge_recorder_recoveries_total", {"outcome": "recovered"}) == 1
    assert len(_messages(leftover)) == kept
    info = RecordingReader(leftover)
    list(info.messages())
    assert "left unfinished by an earlier run" in info.recovered["reason"]
    (line,) = [r for r in caplog.records if "recovered" in r.getMessage()]
    assert line.threadName == "recording-recovery"  # neither the control thread nor the writer
    # This run's own file is finished and separate.
    (own,) = [p for p in _files(tmp_path) if p != leftover]
    assert is_finished(own) and RecordingReader(own).recovered == {}


@pytest.mark.timeout(60)
@pytest.mark.parametrize("fsync", [True, False])
def test_every_closed_chunk_is_fsynced(tmp_path: Path, fsync: bool) -> None:
    registry = CollectorRegistry()
    with _recorder(_config(tmp_path, flush_period_s=0.05, chunk_size=100_000, fsync=fsync), registry=registry) as r:
        run = _Run(r)
        for _ in range(12):
            run.step()
            time.sleep(0.02)
    (path,) = _files(tmp_path)
    chunks = len(_chunks(path))
    synced = registry.get_sample_value("bilivla_edge_recorder_fsync_seconds_count")
    if fsync:
        assert synced is not None and synced >= chunks > 1  # by time and by chunk_size
    else:
        assert synced == 0


def _fill(directory: Path, leave_bytes: int) -> Path:
    """A file that leaves about ``leave_bytes`` free on ``directory``'s file system."""
    filler = directory / "filler.bin"
    stat = os.statvfs(directory)
    free = stat.f_bavail * stat.f_frsize
    with filler.open("wb") as f:
        block = bytes(1 << 20)
        remaining = max(0, free - leave_bytes)
        while remaining > 0:
            remaining -= f.write(block[: min(len(block), remaining)])
    return filler


@pytest.mark.timeout(90)
def test_after_a_full_disk_the_recorder_recovers_what_it_abandoned(tmp_path: Path) -> None:
    """A real ENOSPC on a tmpfs: the file is held (not called a crash) while the edge runs, cannot be
    recovered in place while the disk is full, and is recovered by the recorder once there is room."""
    with _tiny_filesystem(tmp_path / "disk", size="80m") as disk:
        if disk is None:
            pytest.skip("mounting a tmpfs needs root; recovery itself is tested without it")
        recordings = disk / "rec"
        recordings.mkdir()
        filler = _fill(disk, leave_bytes=400_000)
        registry = CollectorRegistry()
        with _recorder(_config(recordings, flush_period_s=0.05), registry=registry) as recorder:
            run = _Run(recorder)
            end = time.monotonic() + 20
            while not recorder.stats().alarm and time.monotonic() < end:
                run.step()
                time.sleep(0.01)
            assert "No space left" in recorder.stats().alarm
            (abandoned,) = _files(recordings)
            before = abandoned.read_bytes()
            # While the edge runs on: held, and said so (neither "the edge was stopped" nor a crash).
            assert hold(abandoned) is Hold.WAITING
            summary: dict[str, Any] = json.loads(
                CliRunner().invoke(record_app, ["inspect", "--json", str(abandoned)]).output
            )
            assert summary["held"] == "waiting" and summary["ends_early"].startswith(WAITING)
            assert "stopped writing it" in summary["ends_early"] and "crash" not in summary["ends_early"]
            with pytest.raises(RecordingInUseError):
                recover(abandoned)  # in place: the edge will do it
            # A copy elsewhere is allowed, but not on the full disk: a clear error, the original intact.
            with pytest.raises(RecordingRecoveryError, match="no space left for the copy"):
                recover(abandoned, disk / "copy.mcap")
            assert abandoned.read_bytes() == before and not (disk / "copy.mcap").exists()
            copy = recover(abandoned, tmp_path / "copy.mcap")
            assert copy.messages > 0 and len(_messages(tmp_path / "copy.mcap")) == copy.messages
            # Room again: recording resumes in a new file and the abandoned one is recovered in place.
            filler.unlink()
            end = time.monotonic() + 30
            while not recorder.recovered and time.monotonic() < end:
                run.step()
                time.sleep(0.05)
            assert [r.source for r in recorder.recovered] == [abandoned], recorder.stats()
            assert not recorder.stats().alarm
        assert registry.get_sample_value("bilivla_edge_recorder_recoveries_total", {"outcome": "recovered"}) == 1
        assert len(_messages(abandoned)) == copy.messages
        reader = RecordingReader(abandoned)
        list(reader.messages())
        assert "disk full" in reader.recovered["reason"] and "while the edge ran on" in reader.recovered["reason"]
        assert all(is_finished(p) for p in _files(recordings))
