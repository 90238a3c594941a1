"""The flight recorder: MCAP with protobuf schemas, rotation, a full disk, kill -9, and `bilivla record`.

Unit tests feed the recorder synthetic steps in the edge's order (observation as sent, the step record,
the state) and read the files back with the stock ``mcap`` readers. The slow tests run the real edge
process on the simulated phantom, answered by a scripted model server on a real Zenoh router.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import shutil
import statistics
import subprocess
import sys
import time
import urllib.request
import uuid
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory
from prometheus_client import CollectorRegistry
from prometheus_client.parser import text_string_to_metric_families
from typer.testing import CliRunner

from apps.record import record_app
from edge_agent.camera import Frame
from edge_agent.config import RecorderConfig
from edge_agent.inference import InferenceResult, ValidDecision
from edge_agent.recorder import TOPICS, FlightRecorder, RecordingReader, topic
from edge_agent.records import StepRecord, StepSource
from edge_agent.supervisor import Command, CommandKind
from protos import pb
from services.codec import decode_jpeg, encode_jpeg
from services.domain import Action, Box, FallbackReason, Joints, Mode, Stage, Target
from services.processes import ProcessGroup, free_port
from services.wire import ACTION_TO_PB, STAGE_TO_PB, joints_to_pb

if TYPE_CHECKING:
    import zenoh

    from services.operator import CartLink

    SessionFactory = Callable[[], zenoh.Session]

ROOT = Path(__file__).resolve().parents[1]
CART = "cart-rec"
SCHEMAS = {
    "camera": "foxglove.CompressedImage",
    "observation": "bilivla.v1.Observation",
    "decision": "bilivla.v1.Decision",
    "executed": "bilivla.v1.ExecutedDecision",
    "state": "bilivla.v1.EdgeState",
    "stage": "bilivla.v1.StageCommand",
    "control": "bilivla.v1.Control",
    "can/setpoint": "bilivla.v1.JointState",
    "can/actual": "bilivla.v1.JointState",
    "log": "foxglove.Log",
}
_RNG = np.random.default_rng(0)
_BASE = np.clip(
    np.linspace(0, 255, 640)[None, :, None] * np.ones((480, 1, 3)) + _RNG.normal(0, 6, (480, 640, 3)), 0, 255
).astype(np.uint8)


def _config(directory: Path, **changes: Any) -> RecorderConfig:
    config = RecorderConfig(directory=str(directory), min_free_bytes=0, flush_period_s=0.1)
    config = dataclasses.replace(config, **changes)
    config.validate()
    return config


class _Collect:
    """Keeps what the edge would hand the recorder (to replay it at the loop's pace)."""

    def __init__(self) -> None:
        self.items: list[object] = []

    def on_message(self, message: object) -> None:
        self.items.append(message)

    def on_step(self, record: object) -> None:
        self.items.append(record)


class _Run:
    """Feeds a recorder what the edge hands it during autonomous steps, in the edge's order."""

    def __init__(self, recorder: FlightRecorder | _Collect) -> None:
        self.recorder = recorder
        self.seq = 0
        self.joints = Joints()
        self.epoch = 1

    def operator(self, stage: Stage) -> None:
        self.recorder.on_message(pb.StageCommand(stage=STAGE_TO_PB[stage], operator_id="test"))
        self.recorder.on_message(pb.Control(command=pb.CONTROL_ENABLE, operator_id="test"))

    def step(
        self,
        stage: Stage = Stage.ENTRY_NAVIGATION,
        action: Action | None = Action.LEFT,
        override: FallbackReason | None = None,
    ) -> None:
        """One model step: ``action`` None is a deadline miss; ``override`` replaces the action by backward."""
        seq, epoch = self.seq, self.epoch
        self.seq += 1
        captured = time.monotonic()
        image = np.roll(_BASE, seq * 7, axis=1)
        jpeg = encode_jpeg(image)
        observation = pb.Observation(
            cart_id=CART,
            epoch=epoch,
            seq=seq,
            capture_mono_ns=int(captured * 1e9),
            stage=STAGE_TO_PB[stage],
            instruction=stage.instruction,
            jpeg=jpeg,
            width=640,
            height=480,
            deadline_s=0.15,
        )
        observation.joints.CopyFrom(joints_to_pb(self.joints))
        started = captured + 0.001
        if action is None:
            result = InferenceResult(None, FallbackReason.DEADLINE_MISS, 0.15, detail="no reply", started_mono=started)
        else:
            message = pb.Decision(
                cart_id=CART,
                epoch=epoch,
                seq=seq,
                status=pb.DECISION_OK,
                target=pb.TARGET_PAPILLA,
                bbox=pb.BoundingBox(x=0.4, y=0.3, w=0.2, h=0.25),
                action=ACTION_TO_PB[action],
                model=pb.ModelRef(name="bilivla", version="1.2", digest="ab" * 32),
            )
            valid = ValidDecision(epoch, seq, Target.PAPILLA, Box(0.4, 0.3, 0.2, 0.25), action, message)
            result = InferenceResult(valid, None, 0.02, started_mono=started)
        reason = override if override is not None else (FallbackReason.DEADLINE_MISS if action is None else None)
        executed = Action.BACKWARD if reason is not None else action
        assert executed is not None
        target = self.joints + Joints(0.06 if executed is Action.RIGHT else -0.06 if executed is Action.LEFT else 0.0)
        if executed is Action.BACKWARD:
            target = self.joints + Joints(theta_z=-0.4)
        command = Command(
            kind=CommandKind.MOVE,
            action=executed,
            target=target,
            requested=target,
            clamped=False,
            reason=reason,
            mode=Mode.FALLBACK if reason else Mode.AUTONOMOUS,
        )
        self.joints = target
        if reason is not None:
            self.epoch += 1
        frame = Frame(image, captured, seq)
        self.recorder.on_message(observation)
        self.recorder.on_step(
            StepRecord(
                source=StepSource.STEP,
                epoch=self.epoch,
                seq=seq,
                stage=stage,
                command=command,
                sent_mono=started + 0.03,
                result=result,
                frame=frame,
                jpeg=jpeg,
            )
        )
        state = pb.EdgeState(
            cart_id=CART,
            mode=pb.MODE_FALLBACK if reason else pb.MODE_AUTONOMOUS,
            stage=STAGE_TO_PB[stage],
            epoch=self.epoch,
            seq=seq,
            steps=seq + 1,
            state_mono_ns=time.monotonic_ns(),
            fault="",
            joints_actual_known=True,
        )
        state.joints.CopyFrom(joints_to_pb(target))
        state.joints_actual.CopyFrom(joints_to_pb(target))
        self.recorder.on_message(state)


@contextlib.contextmanager
def _recorder(config: RecorderConfig, **kwargs: object) -> Iterator[FlightRecorder]:
    recorder = FlightRecorder(config, CART, **kwargs)  # type: ignore[arg-type]
    recorder.start()
    try:
        yield recorder
    finally:
        recorder.close()


def _files(directory: Path) -> list[Path]:
    return sorted(directory.glob("*.mcap"))


@pytest.mark.timeout(60)
def test_every_topic_with_its_schema_and_the_frame_as_foxglove_image(tmp_path: Path) -> None:
    with _recorder(_config(tmp_path), capture_log=True) as recorder:
        run = _Run(recorder)
        run.operator(Stage.ENTRY_NAVIGATION)
        for _ in range(4):
            run.step()
        run.step(action=None)  # a deadline miss: the why goes to /log
        logging.getLogger("edge_agent.agent").error("drives refused a command: test")
        offset = recorder.utc_minus_monotonic_ns
    (path,) = _files(tmp_path)
    assert path.name.startswith(f"{CART}_") and path.name.endswith("Z.mcap")
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        by_topic: dict[str, list[Any]] = {}
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append((schema, channel, message, decoded))
    assert set(by_topic) == {topic(CART, name) for name in TOPICS}
    for name in TOPICS:
        for schema, channel, _, decoded in by_topic[topic(CART, name)]:
            assert schema.name == SCHEMAS[name] and schema.encoding == "protobuf"
            assert channel.message_encoding == "protobuf"
            # Decoded from the schema in the file, not from our generated classes.
            assert type(decoded).DESCRIPTOR.full_name == SCHEMAS[name]
    frames = by_topic[topic(CART, "camera")]
    assert len(frames) == 5
    observations = [d for *_, d in by_topic[topic(CART, "observation")]]
    for (_, _, message, image), observation in zip(frames, observations, strict=True):
        assert image.format == "jpeg" and image.frame_id == "endoscope"
        assert decode_jpeg(image.data).shape == (480, 640, 3)
        # The observation carries no second copy of the JPEG; its capture time names its frame.
        assert observation.jpeg == b"" and observation.width == 640
        assert message.log_time == observation.capture_mono_ns + offset
        stamp = image.timestamp
        assert stamp.seconds * 10**9 + stamp.nanos == message.log_time
    executed = [d for *_, d in by_topic[topic(CART, "executed")]]
    assert [e.reason for e in executed] == [pb.FALLBACK_NONE] * 4 + [pb.FALLBACK_DEADLINE_MISS]
    logs = [d.message for *_, d in by_topic[topic(CART, "log")]]
    assert any("deadline_miss: no reply" in text for text in logs)
    assert any("drives refused a command: test" in text for text in logs)
    setpoints = [d for *_, d in by_topic[topic(CART, "can/setpoint")]]
    assert [round(s.theta_x, 2) for s in setpoints[:2]] == [-0.06, -0.12]
    # One clock: every message's log time is the edge's monotonic time of its event plus the file's offset.
    reader2 = RecordingReader(path)
    times = [m.log_time_ns - offset for m in reader2.messages() if m.name == "executed"]
    assert reader2.complete and reader2.metadata["bilivla"]["utc_minus_monotonic_ns"] == str(offset)
    assert all(abs(t - time.monotonic_ns()) < 60e9 for t in times)


@pytest.mark.timeout(60)
def test_files_rotate_by_size(tmp_path: Path) -> None:
    with _recorder(_config(tmp_path, rotate_bytes=120_000, flush_period_s=0.05)) as recorder:
        run = _Run(recorder)
        for _ in range(12):
            run.step()
            time.sleep(0.02)
        assert not recorder.stats().alarm
    files = _files(tmp_path)
    assert len(files) >= 3, [f.stat().st_size for f in files]
    executed, previous = 0, ""
    for path in files:
        reader = RecordingReader(path)
        names = Counter(m.name for m in reader.messages())
        assert reader.complete, path  # every rotated file is finished: index and footer
        assert reader.metadata["bilivla"]["previous_file"] == previous
        previous = path.name
        executed += names["executed"]
        # A file ends with the message that takes it past the limit (a frame: < 60 kB) and its index.
        assert path.stat().st_size < 120_000 + 60_000
    assert executed == 12


@pytest.mark.timeout(60)
def test_files_rotate_by_time(tmp_path: Path) -> None:
    with _recorder(_config(tmp_path, rotate_s=0.25, flush_period_s=0.05)) as recorder:
        run = _Run(recorder)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            run.step()
            time.sleep(0.04)
        steps = run.seq
    files = _files(tmp_path)
    assert len(files) >= 3
    spans = []
    total = 0
    for path in files:
        messages = list(RecordingReader(path).messages())
        total += sum(1 for m in messages if m.name == "executed")
        spans.append((max(m.log_time_ns for m in messages) - min(m.log_time_ns for m in messages)) / 1e9)
    assert total == steps
    assert max(spans) < 0.25 + 0.2, spans


@pytest.mark.timeout(60)
def test_a_full_queue_drops_the_oldest_and_never_blocks(tmp_path: Path) -> None:
    registry = CollectorRegistry()
    recorder = FlightRecorder(_config(tmp_path, queue_size=9), CART, registry)
    run = _Run(recorder)
    durations = []
    for _ in range(20):  # the writer is not started: nothing drains the queue
        t0 = time.perf_counter_ns()
        run.step()
        durations.append(time.perf_counter_ns() - t0)
    assert recorder.stats().dropped == {"queue_full": 60 - 9}
    recorder.start()
    recorder.close()
    assert registry.get_sample_value("bilivla_edge_recorder_dropped_total", {"reason": "queue_full"}) == 51
    (path,) = _files(tmp_path)
    seqs = [m.message.seq for m in RecordingReader(path).messages() if m.name == "executed"]
    assert seqs == [17, 18, 19]  # the newest three steps (3 records each) survived


@pytest.mark.timeout(60)
def test_recording_costs_the_control_thread_microseconds(tmp_path: Path) -> None:
    """What the loop pays per step (observation + step record + state), with the writer busy."""
    collect = _Collect()
    run = _Run(collect)
    for _ in range(200):
        run.step()
    prepared = collect.items
    wall, cpu = [], []
    with _recorder(_config(tmp_path)) as recorder:
        for i in range(0, len(prepared), 3):
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            recorder.on_message(prepared[i])  # type: ignore[arg-type]
            recorder.on_step(prepared[i + 1])  # type: ignore[arg-type]
            recorder.on_message(prepared[i + 2])  # type: ignore[arg-type]
            cpu.append((time.thread_time_ns() - c0) / 1000)
            wall.append((time.perf_counter_ns() - t0) / 1000)
            time.sleep(0.002)
    stats = recorder.stats()

    def quantiles(values: list[float]) -> tuple[float, float, float]:
        ordered = sorted(values)
        return statistics.median(ordered), ordered[int(0.99 * (len(ordered) - 1))], ordered[-1]

    (wall50, wall99, wall_max), (cpu50, cpu99, cpu_max) = quantiles(wall), quantiles(cpu)
    print(
        f"recording cost per step on the control thread, µs (p50, p99, max): "
        f"wall {wall50:.1f} {wall99:.1f} {wall_max:.1f}, cpu {cpu50:.1f} {cpu99:.1f} {cpu_max:.1f}"
    )
    assert stats.dropped == {} and not stats.alarm and stats.messages == 200 * 7
    # CPU time of the calling thread: what recording costs the loop. (Wall time adds waiting for the
    # GIL, which the writer thread holds for at most the 5 ms switch interval, and preemption.)
    assert cpu50 < 200 and cpu99 < 2000, cpu


@pytest.mark.timeout(60)
def test_below_min_free_bytes_is_an_alarm_not_an_exception(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    registry = CollectorRegistry()
    free = shutil.disk_usage(tmp_path).free
    with _recorder(_config(tmp_path, min_free_bytes=free + 10**12), registry=registry) as recorder:
        run = _Run(recorder)
        for _ in range(5):
            run.step()  # never raises, never blocks
        deadline = time.monotonic() + 10
        while recorder.stats().dropped.get("disk_full", 0) < 15 and time.monotonic() < deadline:
            time.sleep(0.01)
        stats = recorder.stats()
    assert stats.alarm.startswith("disk full") and stats.dropped == {"disk_full": 15}
    assert _files(tmp_path) == []
    assert registry.get_sample_value("bilivla_edge_recorder_alarm") == 1
    assert registry.get_sample_value("bilivla_edge_recorder_dropped_total", {"reason": "disk_full"}) == 15
    errors = [r for r in caplog.records if r.levelno == logging.ERROR and "flight recorder stopped" in r.message]
    assert len(errors) == 1, "one alarm line, not one per record"


@contextlib.contextmanager
def _tiny_filesystem(path: Path, size: str = "256k") -> Iterator[Path | None]:
    """A tmpfs of ``size`` at ``path`` (needs root), or None where it cannot be mounted."""
    path.mkdir()
    try:
        mounted = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, timeout=10
        )
    except (OSError, subprocess.TimeoutExpired):
        mounted = None
    if mounted is None or mounted.returncode != 0:
        yield None
        return
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=10)


@pytest.mark.timeout(60)
def test_enospc_stops_writing_and_keeps_what_was_written(tmp_path: Path) -> None:
    with _tiny_filesystem(tmp_path / "small") as small:
        if small is None:
            pytest.skip("mounting a tmpfs needs root; the min_free_bytes path is tested without it")
        with _recorder(_config(small, flush_period_s=0.05)) as recorder:
            run = _Run(recorder)
            end = time.monotonic() + 10
            while not recorder.stats().alarm and time.monotonic() < end:
                run.step()
                time.sleep(0.01)
            for _ in range(20):  # the disk stays full: still no exception, no new file
                run.step()
                time.sleep(0.01)
        stats = recorder.stats()  # after close: everything queued was handled
        assert stats.alarm.startswith("disk full") and "No space left" in stats.alarm
        assert stats.dropped.get("disk_full", 0) > 0
        (path,) = _files(small)
        reader = RecordingReader(path)
        executed = [m for m in reader.messages() if m.name == "executed"]
        assert not reader.complete and reader.ended_early
        assert executed, "what was written before the disk filled up is readable"


# ---------------------------------------------------------------------- the CLI


def _two_stage_recording(directory: Path) -> Path:
    with _recorder(_config(directory)) as recorder:
        run = _Run(recorder)
        run.operator(Stage.ENTRY_NAVIGATION)
        for _ in range(3):
            run.step()
        run.step(action=None)
        run.step(action=Action.FORWARD, override=FallbackReason.WALL_CONTACT_LOCAL)
        run.operator(Stage.LUMEN_TRAVERSAL)
        for _ in range(2):
            run.step(stage=Stage.LUMEN_TRAVERSAL, action=Action.RIGHT)
    (path,) = _files(directory)
    return path


@pytest.mark.timeout(60)
def test_record_inspect_summarises_a_recording(tmp_path: Path) -> None:
    path = _two_stage_recording(tmp_path / "rec")
    result = CliRunner().invoke(record_app, ["inspect", "--json", str(path)])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert summary["complete"] is True and summary["cart_id"] == CART
    assert summary["steps"] == 7 and summary["valid_decisions"] == 6
    assert summary["fallbacks"] == {"deadline_miss": 1, "wall_contact_local": 1}
    assert summary["models"] == {"bilivla/1.2": {"digest": "ab" * 32, "decisions": 6}}
    assert summary["stages"] == ["entry", "lumen"]
    assert summary["software"] and "mcap-python" in summary["library"]
    assert 0 < summary["duration_s"] < 30
    assert summary["recorder"]["dropped_queue_full"] == "0"
    text = CliRunner().invoke(record_app, ["inspect", str(path)])
    assert text.exit_code == 0 and "steps 7" in text.output and "deadline_miss 1" in text.output
    missing = CliRunner().invoke(record_app, ["inspect", str(tmp_path / "none.mcap")])
    assert missing.exit_code == 2 and "does not exist" in missing.output
    (tmp_path / "notes.mcap").write_text("not a recording")
    other = CliRunner().invoke(record_app, ["inspect", str(tmp_path / "notes.mcap")])
    assert other.exit_code == 2 and "is not an MCAP file" in other.output


@pytest.mark.timeout(60)
def test_record_export_writes_the_evaluation_dataset_layout(tmp_path: Path) -> None:
    from evaluation.dataset import load_records, read_image

    path = _two_stage_recording(tmp_path / "rec")
    out = tmp_path / "dataset"
    result = CliRunner().invoke(record_app, ["export", str(path), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "exported 6 frames in 2 episodes" in result.output
    records = load_records(out, "train")
    assert [list(r)[:8] for r in records] == [
        ["image", "stage", "instruction", "target", "bbox", "action", "episode", "step"]
    ] * 6
    assert [(r["stage"], r["step"]) for r in records] == [("entry", i) for i in range(4)] + [("lumen", 0), ("lumen", 1)]
    assert len({r["episode"] for r in records}) == 2
    assert all(read_image(out, r).shape == (480, 640, 3) for r in records)
    # The label is the model's decision; what the supervisor did instead is beside it.
    overridden: dict[str, Any] = dict(records[3])
    assert overridden["action"] == "forward" and overridden["executed_action"] == "backward"
    assert overridden["reason"] == "wall_contact_local"
    assert records[0]["target"] == "papilla" and records[0]["bbox"] == [0.4, 0.3, 0.2, 0.25]
    assert records[0]["instruction"] == Stage.ENTRY_NAVIGATION.instruction
    again = CliRunner().invoke(record_app, ["export", str(path), "--out", str(out)])
    assert again.exit_code == 2 and "--overwrite" in again.output
    other = CliRunner().invoke(record_app, ["export", str(path), "--out", str(out), "--split", "test"])
    assert other.exit_code == 0 and len(load_records(out, "test")) == 6
    typo = CliRunner().invoke(record_app, ["export", str(path), "--out", str(out), "--split", "tset"])
    assert typo.exit_code == 2 and "Did you mean 'test'" in typo.output


# ---------------------------------------------------------------------- the real edge process


def _edge_args(endpoint: str, cart: str, directory: Path, *extra: str) -> list[str]:
    from apps.demo import SIM_CAN_ARGS
    from tests.trust import SCRIPTED, server_keys_file

    return [
        "edge",
        "--sim",
        "--sim-seed",
        "3",
        "--cart-id",
        cart,
        "--connect",
        endpoint,
        "--step-hz",
        "4",
        "--deadline",
        "0.15",
        *SIM_CAN_ARGS,
        "--set",
        f"recorder.directory={directory}",
        "--set",
        f"trust.server_keys_file={server_keys_file([SCRIPTED])}",  # the scripted server signs as it
        *extra,
    ]


@contextlib.contextmanager
def _autonomous_edge(
    router_port: int, zsession: SessionFactory, tmp_path: Path, directory: Path, *extra: str
) -> Iterator[tuple[ProcessGroup, CartLink]]:
    """An edge process on the simulated phantom, autonomous, answered by a scripted server (left/right)."""
    from services.domain import ControlCommand
    from services.operator import CartLink
    from tests.sim_harness import ScriptedServer, decision  # imports the simulator

    cart = f"cart-{uuid.uuid4().hex[:6]}"
    server = ScriptedServer(
        zsession(),
        lambda obs, n: [(0.0, decision(obs, pb.ACTION_LEFT if n % 2 else pb.ACTION_RIGHT))],
    )
    link = CartLink(zsession(), cart, operator_id="test")
    try:
        with ProcessGroup(tmp_path / "logs") as procs:
            procs.start("edge", _edge_args(f"tcp/127.0.0.1:{router_port}", cart, directory, *extra))
            assert link.wait_alive(60), (tmp_path / "logs" / "edge.log").read_text()
            link.send_stage(Stage.ENTRY_NAVIGATION)
            assert link.wait_for(lambda s: s.stage == pb.STAGE_ENTRY_NAVIGATION, 10) is not None
            link.send_control(ControlCommand.ENABLE)
            assert link.wait_for(lambda s: s.mode == pb.MODE_AUTONOMOUS, 10) is not None
            yield procs, link
    finally:
        link.close()
        server.close()


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_kill_9_loses_at_most_a_second(router_port: int, zsession: SessionFactory, tmp_path: Path) -> None:
    directory = tmp_path / "rec"
    with _autonomous_edge(router_port, zsession, tmp_path, directory, "--metrics-port", "0") as (procs, link):
        assert link.wait_for(lambda s: s.steps >= 12, 30) is not None, "the edge did not step"
        last_seen = link.state
        killed_ns = time.monotonic_ns()
        procs.kill("edge")  # SIGKILL: no close, no footer
    assert last_seen is not None
    (path,) = _files(directory)
    # The stock reader reads it linearly up to the end of the last complete chunk …
    with path.open("rb") as f:
        stock = NonSeekingReader(f, decoder_factories=[DecoderFactory()])
        read = 0
        with pytest.raises(EndOfFile):
            for _ in stock.iter_decoded_messages(log_time_order=False):
                read += 1
    # … and so does ours, which says the file was never finished.
    reader = RecordingReader(path)
    messages = list(reader.messages())
    assert len(messages) == read > 0
    assert not reader.complete and reader.ended_early.startswith("ended without a footer (crash or power loss")
    names = Counter(m.name for m in messages)
    for name in ("camera", "observation", "decision", "executed", "state", "stage", "control", "can/setpoint"):
        assert names[name] > 0, names
    last_ns = max(m.log_time_ns for m in messages) - reader.utc_minus_monotonic_ns  # the edge's monotonic clock
    lost_s = (killed_ns - last_ns) / 1e9
    print(f"kill -9: the last recorded message is {lost_s * 1000:.0f} ms older than the kill")
    assert 0 <= lost_s < 1.0
    recorded_steps = max(m.message.steps for m in messages if m.name == "state")
    assert recorded_steps >= last_seen.steps - 4  # 4 Hz: at most a second of steps
    # The CLI reads the unfinished file too.
    summary = _inspect(path)
    assert summary["complete"] is False and summary["steps"] >= 10
    assert summary["held"] == "none" and "ended without a footer (crash or power loss" in summary["ends_early"]
    # The indexed reader refuses the file as the kill left it; `bilivla record recover` makes it open.
    with path.open("rb") as f, pytest.raises(Exception):  # noqa: B017 - whatever the stock reader raises
        make_reader(f).get_summary()
    copy = path.with_name("recovered.mcap.out")
    out = subprocess.run(
        [sys.executable, "-m", "apps.record", "recover", str(path), "--output", str(copy)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0 and f"recovered {read} messages" in out.stdout, out
    with copy.open("rb") as f:
        indexed = make_reader(f, decoder_factories=[DecoderFactory()])
        summary_stats = indexed.get_summary()
        assert summary_stats is not None and summary_stats.statistics is not None
        assert summary_stats.statistics.message_count == read
        decoded = [m.log_time for *_, m, _ in indexed.iter_decoded_messages(log_time_order=False)]
    assert decoded == [m.log_time_ns for m in messages]


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_the_next_edge_recovers_what_a_kill_9_left(router_port: int, zsession: SessionFactory, tmp_path: Path) -> None:
    directory = tmp_path / "rec"
    with _autonomous_edge(router_port, zsession, tmp_path, directory, "--metrics-port", "0") as (procs, link):
        assert link.wait_for(lambda s: s.steps >= 6, 30) is not None, "the edge did not step"
        procs.kill("edge")
    (left,) = _files(directory)
    read = len(list(RecordingReader(left).messages()))
    metrics_port = free_port()
    args = ("--metrics-port", str(metrics_port))
    with _autonomous_edge(router_port, zsession, tmp_path / "second", directory, *args) as (procs, link):
        end = time.monotonic() + 30
        while _metric(metrics_port, "bilivla_edge_recorder_recoveries_total") < 1 and time.monotonic() < end:
            time.sleep(0.2)
        assert _metric(metrics_port, "bilivla_edge_recorder_recoveries_total") == 1
        state = link.state
        assert state is not None and state.mode == pb.MODE_AUTONOMOUS  # the loop ran on meanwhile
        assert procs.stop("edge") == 0
    with left.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None and summary.statistics.message_count == read
    log_text = (tmp_path / "second" / "logs" / "edge.log").read_text()
    assert f"recovered {left.name}" in log_text and "Traceback" not in log_text
    assert all(RecordingReader(p).hold.value == "none" for p in _files(directory))


def _inspect(path: Path) -> dict[str, Any]:
    """`bilivla record inspect --json FILE` in its own process, as an engineer runs it."""
    out = subprocess.run(
        [sys.executable, "-m", "apps.record", "inspect", "--json", str(path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    summary: dict[str, Any] = json.loads(out.stdout)
    return summary


def _metric(port: int, name: str) -> float:
    """The sum of a metric's samples on an edge's /metrics (NaN while it does not answer yet)."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as reply:
            text = reply.read().decode()
    except OSError:  # /metrics starts just after the agent
        return float("nan")
    return sum(s.value for family in text_string_to_metric_families(text) for s in family.samples if s.name == name)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_full_disk_never_stops_the_loop(router_port: int, zsession: SessionFactory, tmp_path: Path) -> None:
    metrics_port = free_port()
    with _tiny_filesystem(tmp_path / "small") as small:
        if small is not None:  # a real ENOSPC a second or two into the run
            directory, extra = small, ["--set", "recorder.min_free_bytes=0"]
        else:  # no root: free space below the threshold from the start
            directory = tmp_path / "rec"
            extra = ["--set", f"recorder.min_free_bytes={shutil.disk_usage(tmp_path).free + 10**12}"]
        args = ["--metrics-port", str(metrics_port), *extra]
        with _autonomous_edge(router_port, zsession, tmp_path, directory, *args) as (procs, link):

            def metric(name: str) -> float:
                return _metric(metrics_port, name)

            end = time.monotonic() + 30
            while metric("bilivla_edge_recorder_alarm") != 1 and time.monotonic() < end:
                time.sleep(0.2)
            assert metric("bilivla_edge_recorder_alarm") == 1
            state = link.state
            assert state is not None
            steps = state.steps
            time.sleep(2.0)
            state = link.state
            assert state is not None and state.mode == pb.MODE_AUTONOMOUS and not state.fault
            assert state.steps >= steps + 5, "the loop kept stepping with the disk full"
            assert metric("bilivla_edge_recorder_dropped_total") > 0
            # While the edge runs on, `record inspect` must not say it was stopped (nor that it crashed).
            for path in _files(directory):
                said = _inspect(path)
                if not said["complete"]:
                    assert said["held"] in ("waiting", "writing"), said
                    assert "stopped without" not in said["ends_early"] and "crash" not in said["ends_early"], said
            assert procs.stop("edge") == 0, "the edge stopped cleanly"
        log_text = (tmp_path / "logs" / "edge.log").read_text()
        assert log_text.count("flight recorder stopped: disk full") == 1
        assert "Traceback" not in log_text


def test_recorder_config_is_checked_on_load() -> None:
    from edge_agent.config import EdgeConfig
    from services.config import ConfigError, load

    config = load(None, EdgeConfig, {"recorder.directory": "/data/rec", "recorder.rotate_s": 60})
    assert config.recorder.directory == "/data/rec" and config.recorder.rotate_s == 60.0
    assert config.recorder.enabled and config.recorder.flush_period_s <= 1.0
    with pytest.raises(ConfigError, match="at most 1 s"):
        load(None, EdgeConfig, {"recorder.flush_period_s": 2.0})
    with pytest.raises(ConfigError, match="zstd, lz4 or none"):
        load(None, EdgeConfig, {"recorder.compression": "gzip"})
    with pytest.raises(ConfigError, match=r"Did you mean .*flush_period_s"):
        load(None, EdgeConfig, {"recorder.flush_perod_s": 0.5})
