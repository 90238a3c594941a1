"""``bilivla record``: read the edge's flight recordings (``edge_agent.recorder``).

``inspect FILE…`` summarises each file: how long, how many model steps, the fallbacks by reason, the
model versions that decided and the edge software that recorded, and whether the file was finished,
is still being written by a running edge, ended without a footer (a crash, a power loss or a full disk:
it reads up to its last complete chunk) or was recovered from such a file.

``recover FILE…`` rewrites unfinished files as finished ones that indexed readers (Foxglove,
``mcap.reader.make_reader``) open: in place, or to ``--output`` (``edge_agent.recovery``). The edge
does the same itself for the leftovers it finds at start.

``export FILE… --out DIR`` turns real runs into training data in the evaluation dataset's layout
(``evaluation.dataset``): ``DIR/images/<split>/<episode>/<step>.jpg`` and ``DIR/<split>.jsonl``, one
record per model step that had a valid decision::

    image, stage, instruction, target, bbox [x, y, w, h], action, episode, step,   (the dataset's keys)
    joints [θx, θy, θz], source "recording", recording, seq, model, executed_action, reason

The label is what the model decided (its target, box and action), not what the supervisor executed;
``executed_action`` and ``reason`` say what happened, so a fallback or an override can be filtered out.
An episode is one stage run of one file: it ends when the stage changes or the file ends.

Also runs as ``python -m apps.record``.
"""

from __future__ import annotations

import difflib
import json
import shutil
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

import typer

SPLITS = ("train", "validation", "test")
_PENDING = 256  # observations and frames kept while waiting for their step (a step needs a few)

record_app = typer.Typer(
    name="record",
    help="Flight recordings of the edge (MCAP): inspect them, export them as training data.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

FilesArg = Annotated[list[Path], typer.Argument(help="MCAP files written by the edge's flight recorder.")]


def _reader(path: Path) -> Any:
    from edge_agent.recorder import RecordingReader, RecordingReadError

    try:
        return RecordingReader(path)
    except RecordingReadError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc


# ---------------------------------------------------------------------- inspect


def summarize(path: Path) -> dict[str, Any]:
    """The summary ``inspect`` prints, as a dict. Raises ``RecordingReadError``."""
    from edge_agent.recorder import RecordingReader
    from protos import pb
    from services.wire import PB_TO_ACTION, PB_TO_MODE, PB_TO_REASON, PB_TO_STAGE

    reader = RecordingReader(path)
    topics: Counter[str] = Counter()
    fallbacks: Counter[str] = Counter()
    actions: Counter[str] = Counter()
    models: dict[str, dict[str, Any]] = {}
    stages: list[str] = []
    modes: Counter[str] = Counter()
    faults: list[str] = []
    steps = decisions = 0
    first = last = None
    for m in reader.messages():
        topics[m.name] += 1
        first = m.log_time_ns if first is None else min(first, m.log_time_ns)
        last = m.log_time_ns if last is None else max(last, m.log_time_ns)
        message = m.message
        if m.name == "executed":
            if message.HasField("decision") or message.decision_latency_s > 0:
                steps += 1
            if message.reason in PB_TO_REASON:
                fallbacks[PB_TO_REASON[message.reason].value] += 1
            if message.executed_action in PB_TO_ACTION:
                actions[PB_TO_ACTION[message.executed_action].value] += 1
        elif m.name == "decision":
            decisions += 1
            ref = f"{message.model.name}/{message.model.version}"
            entry = models.setdefault(ref, {"digest": message.model.digest, "decisions": 0})
            entry["decisions"] += 1
        elif m.name == "state":
            stage = PB_TO_STAGE.get(message.stage)
            if stage is not None and (not stages or stages[-1] != stage.value):
                stages.append(stage.value)
            mode = PB_TO_MODE.get(message.mode)
            modes[mode.value if mode is not None else pb.Mode.Name(message.mode)] += 1
            if message.fault and message.fault not in faults:
                faults.append(message.fault)
    run = reader.metadata.get("bilivla", {})
    stats = reader.metadata.get("bilivla.recorder", {})
    return {
        "file": str(path),
        "complete": reader.complete,
        "ends_early": reader.ended_early,
        "held": reader.hold.value,
        "recovered": reader.recovered,
        "bytes": path.stat().st_size,
        "cart_id": run.get("cart_id", ""),
        "start_utc": _utc(first),
        "end_utc": _utc(last),
        "duration_s": round((last - first) / 1e9, 3) if first is not None and last is not None else 0.0,
        "steps": steps,
        "valid_decisions": decisions,
        "fallbacks": dict(fallbacks.most_common()),
        "executed_actions": dict(actions.most_common()),
        "stages": stages,
        "state_modes": dict(modes.most_common()),
        "faults": faults,
        "models": models,
        "software": run.get("software", ""),
        "library": reader.library,
        "run": {k: v for k, v in run.items() if k not in ("cart_id", "software")},
        "recorder": stats,  # messages written and dropped by reason (finished files only)
        "messages": dict(sorted(topics.items())),
    }


def _utc(ns: int | None) -> str:
    if ns is None:
        return ""
    return datetime.fromtimestamp(ns / 1e9, UTC).isoformat(timespec="milliseconds")


def _state(s: dict[str, Any]) -> str:
    if not s["complete"]:
        return f"NOT finished: {s['ends_early']}"
    recovered = s["recovered"]
    if recovered:
        return (
            f"recovered {recovered.get('recovered_utc', '?')}: {recovered.get('reason', '?')}; kept "
            f"{recovered.get('kept_bytes', '?')} of {recovered.get('source_bytes', '?')} bytes, "
            f"read up to {recovered.get('ended_at', '?')}"
        )
    return "finished"


def format_summary(s: dict[str, Any]) -> str:
    state = _state(s)
    lines = [
        f"{s['file']}  ({s['bytes'] / 1e6:.1f} MB, {state})",
        f"  cart {s['cart_id'] or '?'}, {s['start_utc'] or '-'} → {s['end_utc'] or '-'} ({s['duration_s']:.1f} s)",
        f"  steps {s['steps']} ({s['valid_decisions']} valid decisions); stages: {', '.join(s['stages']) or '-'}",
        "  fallbacks: " + (", ".join(f"{k} {v}" for k, v in s["fallbacks"].items()) or "none"),
        "  executed: " + (", ".join(f"{k} {v}" for k, v in s["executed_actions"].items()) or "none"),
        "  models: "
        + (", ".join(f"{ref} ({m['digest'][:12]}) {m['decisions']}" for ref, m in s["models"].items()) or "none"),
        f"  recorded by bilivla-deploy {s['software'] or '?'} ({s['library'] or '?'})",
    ]
    if s["faults"]:
        lines.append("  faults: " + "; ".join(s["faults"]))
    dropped = {k: v for k, v in s["recorder"].items() if k.startswith("dropped_") and v != "0"}
    if dropped:
        lines.append(
            "  recorder dropped: " + ", ".join(f"{k.removeprefix('dropped_')} {v}" for k, v in dropped.items())
        )
    lines.append("  messages: " + ", ".join(f"{k} {v}" for k, v in s["messages"].items()))
    return "\n".join(lines)


@record_app.command("inspect")
def inspect_command(
    files: FilesArg,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the summary as JSON (a list for several files).")
    ] = False,
) -> None:
    """Summarise recordings: duration, steps, fallbacks, model and software versions, finished or not."""
    summaries = []
    for path in files:
        _reader(path)  # a clear error for a missing file
        try:
            summaries.append(summarize(path))
        except ValueError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from exc
    if as_json:
        typer.echo(json.dumps(summaries if len(summaries) > 1 else summaries[0], indent=2))
    else:
        typer.echo("\n\n".join(format_summary(s) for s in summaries))


# ---------------------------------------------------------------------- recover


@record_app.command("recover")
def recover_command(
    files: FilesArg,
    output: Annotated[
        Path | None,
        typer.Option(
            "--output", "-o", help="Write the recovered file here (one FILE only) and leave the original as it is."
        ),
    ] = None,
) -> None:
    """Make unfinished recordings (crash, power loss, full disk) open in indexed readers such as Foxglove."""
    from edge_agent.recovery import RecordingRecoveryError, recover

    if output is not None and len(files) != 1:
        raise typer.BadParameter("--output takes one FILE", param_hint="--output")
    failed = 0
    for path in files:
        try:
            result = recover(path, output)
        except RecordingRecoveryError as exc:
            typer.echo(f"error: {exc}", err=True)
            failed += 1
            continue
        if result.already_finished:
            typer.echo(f"{path}: finished already (it has its footer): left as it is")
            continue
        skipped = f", {result.skipped_chunks} damaged chunks skipped" if result.skipped_chunks else ""
        typer.echo(
            f"{path}: recovered {result.messages} messages in {result.chunks} chunks{skipped} to {result.output} "
            f"(kept {result.kept_bytes} of {result.source_bytes} bytes, read up to {result.ended})"
        )
    if failed:
        raise typer.Exit(2)


# ---------------------------------------------------------------------- export


@dataclass
class ExportCounts:
    frames: int = 0
    episodes: int = 0
    skipped: Counter[str] = field(default_factory=Counter)
    unfinished: list[str] = field(default_factory=list)  # recordings read up to their last complete chunk


def export_dataset(files: list[Path], out: Path, split: str = "train", overwrite: bool = False) -> ExportCounts:
    """Write the dataset (module docstring). Raises ``FileExistsError`` when the split is already there
    and ``overwrite`` is false, ``RecordingReadError`` for a file that is not a recording."""
    jsonl = out / f"{split}.jsonl"
    images = out / "images" / split
    if jsonl.exists() or images.exists():
        if not overwrite:
            raise FileExistsError(f"{jsonl} or {images} exists: choose another --out or --split, or --overwrite")
        jsonl.unlink(missing_ok=True)
        shutil.rmtree(images, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    counts = ExportCounts()
    with jsonl.open("w", encoding="utf-8") as sink:
        for path in files:
            for record, jpeg in _file_records(path, split, counts):
                target = out / record["image"]
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes(jpeg)
                sink.write(json.dumps(record, ensure_ascii=False) + "\n")
                counts.frames += 1
    return counts


def _file_records(path: Path, split: str, counts: ExportCounts) -> Any:
    """(record, jpeg) for each exportable model step of one recording, in file order."""
    from edge_agent.recorder import RecordingReader
    from services.wire import PB_TO_ACTION, PB_TO_REASON, PB_TO_STAGE, PB_TO_TARGET

    reader = RecordingReader(path)
    observations: OrderedDict[tuple[int, int], Any] = OrderedDict()
    frames: OrderedDict[int, bytes] = OrderedDict()
    runs: Counter[str] = Counter()
    episode, episode_stage, step = "", "", 0
    for m in reader.messages():
        if m.name == "camera":
            _keep(frames, m.log_time_ns, bytes(m.message.data))
        elif m.name == "observation":
            _keep(observations, (m.message.epoch, m.message.seq), m.message)
        elif m.name == "executed" and m.message.HasField("decision"):
            executed = m.message
            decision = executed.decision
            # The decision echoes its request's (epoch, seq); executed.epoch is the epoch after the step.
            observation = observations.get((decision.epoch, decision.seq))
            if observation is None:
                counts.skipped["no observation"] += 1
                continue
            jpeg = frames.get(observation.capture_mono_ns + reader.utc_minus_monotonic_ns)
            stage = PB_TO_STAGE.get(observation.stage)
            target, action = PB_TO_TARGET.get(decision.target), PB_TO_ACTION.get(decision.action)
            if jpeg is None:
                counts.skipped["no frame"] += 1
                continue
            if stage is None or target is None or action is None:
                counts.skipped["no stage, target or action"] += 1
                continue
            if stage.value != episode_stage:
                runs[stage.value] += 1
                episode, episode_stage, step = f"{path.stem}-{stage.value}-{runs[stage.value]:02d}", stage.value, 0
                counts.episodes += 1
            box = decision.bbox
            executed_action = PB_TO_ACTION.get(executed.executed_action)
            reason = PB_TO_REASON.get(executed.reason)
            joints = observation.joints
            record = {
                "image": f"images/{split}/{episode}/{step:05d}.jpg",
                "stage": stage.value,
                "instruction": observation.instruction or stage.instruction,
                "target": target.value,
                "bbox": [round(v, 6) for v in (box.x, box.y, box.w, box.h)],
                "action": action.value,
                "episode": episode,
                "step": step,
                "joints": [joints.theta_x, joints.theta_y, joints.theta_z],
                "source": "recording",
                "recording": path.name,
                "seq": executed.seq,
                "model": f"{decision.model.name}/{decision.model.version}",
                "executed_action": executed_action.value if executed_action is not None else None,
                "reason": reason.value if reason is not None else None,
            }
            step += 1
            yield record, jpeg
    if reader.ended_early:
        counts.unfinished.append(path.name)


def _keep(pending: OrderedDict[Any, Any], key: Any, value: Any) -> None:
    pending[key] = value
    while len(pending) > _PENDING:
        pending.popitem(last=False)


@record_app.command("export")
def export_command(
    files: FilesArg,
    out: Annotated[Path, typer.Option("--out", help="Dataset folder (the evaluation dataset's layout).")],
    split: Annotated[str, typer.Option(help="Split to write: train, validation or test.")] = "train",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace this split if it is there.")] = False,
) -> None:
    """Export recordings as training data: the model's valid decisions as labels, one episode per stage run."""
    if split not in SPLITS:
        close = difflib.get_close_matches(split, SPLITS, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise typer.BadParameter(f"unknown split {split!r}: train, validation or test.{hint}", param_hint="--split")
    for path in files:
        _reader(path)
    try:
        counts = export_dataset(files, out, split, overwrite)
    except (FileExistsError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    typer.echo(
        f"exported {counts.frames} frames in {counts.episodes} episodes from {len(files)} recordings "
        f"to {out / (split + '.jsonl')}"
    )
    for why, n in counts.skipped.items():
        typer.echo(f"  skipped: {why}: {n}")
    for name in counts.unfinished:
        typer.echo(f"  {name} was not finished (a crash, a power loss or a full disk): read up to its last chunk")


if __name__ == "__main__":
    record_app()
