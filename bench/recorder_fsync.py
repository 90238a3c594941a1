"""What fsync after every chunk costs the edge's control thread (``make bench``), and the power-loss bound.

The flight recorder fsyncs each chunk in its writer thread; the control thread only enqueues. This runs
a control-thread-like loop at ``--step-hz`` that hands a real recorder what the edge hands it per step
(the observation as sent, the step record with its 640×480 JPEG, the EdgeState), with ``fsync`` on and
off in alternating blocks on the same disk (side by side, one run), and reports per configuration:

* the cost of the hand-off on the calling thread (wall and thread CPU time, µs);
* how late the loop woke for its next step (ms): what GIL hand-overs and I/O of the writer cost it;
* the fsync durations the recorder itself measured (``bilivla_edge_recorder_fsync_seconds``) and,
  from them, the power-loss bound: ``flush_period_s`` + the p99 fsync.

The steps are prepared before timing (encoded JPEGs, built messages); nothing else runs in the process.
Prints a table and writes JSON (``--out``).
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from prometheus_client import CollectorRegistry  # noqa: E402

from edge_agent.camera import Frame  # noqa: E402
from edge_agent.config import RecorderConfig  # noqa: E402
from edge_agent.inference import InferenceResult  # noqa: E402
from edge_agent.recorder import FlightRecorder  # noqa: E402
from edge_agent.records import StepRecord, StepSource  # noqa: E402
from edge_agent.supervisor import Command, CommandKind  # noqa: E402
from protos import pb  # noqa: E402
from services.codec import encode_jpeg  # noqa: E402
from services.domain import Action, FallbackReason, Joints, Mode, Stage  # noqa: E402
from services.stats import percentile  # noqa: E402

Step = tuple[pb.Observation, StepRecord, pb.EdgeState]


def prepared_steps(n: int) -> list[Step]:
    """``n`` distinct steps as the edge hands them over (a deadline miss each: no decision to build)."""
    rng = np.random.default_rng(0)
    base = (np.linspace(0, 255, 640)[None, :, None] + rng.normal(0, 8, (480, 640, 3))).clip(0, 255).astype(np.uint8)
    out = []
    for seq in range(n):
        image = np.roll(base, seq * 5, axis=1)
        jpeg = encode_jpeg(image)
        now = time.monotonic()
        observation = pb.Observation(cart_id="bench", seq=seq, capture_mono_ns=int(now * 1e9), jpeg=jpeg)
        target = Joints(theta_z=-0.01 * seq)
        command = Command(
            kind=CommandKind.MOVE,
            action=Action.BACKWARD,
            target=target,
            requested=target,
            clamped=False,
            reason=FallbackReason.DEADLINE_MISS,
            mode=Mode.FALLBACK,
        )
        result = InferenceResult(None, FallbackReason.DEADLINE_MISS, 0.25, detail="bench", started_mono=now)
        step = StepRecord(
            source=StepSource.STEP,
            epoch=1,
            seq=seq,
            stage=Stage.ENTRY_NAVIGATION,
            command=command,
            sent_mono=now,
            result=result,
            frame=Frame(image, now, seq),
            jpeg=jpeg,
        )
        state = pb.EdgeState(
            cart_id="bench", mode=pb.MODE_FALLBACK, seq=seq, steps=seq + 1, state_mono_ns=int(now * 1e9)
        )
        out.append((observation, step, state))
    return out


def run_block(
    directory: Path,
    steps: list[tuple[pb.Observation, StepRecord, pb.EdgeState]],
    fsync: bool,
    seconds: float,
    hz: float,
) -> dict[str, list[float]]:
    """One recorder, one block of the loop; the samples of this block."""
    registry = CollectorRegistry()
    config = RecorderConfig(directory=str(directory), min_free_bytes=0, fsync=fsync)
    config.validate()
    recorder = FlightRecorder(config, "bench", registry)
    recorder.start()
    period = 1.0 / hz
    wall_us: list[float] = []
    cpu_us: list[float] = []
    late_ms: list[float] = []
    try:
        next_at = time.monotonic() + period
        end = time.monotonic() + seconds
        i = 0
        while time.monotonic() < end:
            time.sleep(max(0.0, next_at - time.monotonic()))
            late_ms.append((time.monotonic() - next_at) * 1000)
            observation, step, state = steps[i % len(steps)]
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            recorder.on_message(observation)
            recorder.on_step(step)
            recorder.on_message(state)
            cpu_us.append((time.thread_time_ns() - c0) / 1000)
            wall_us.append((time.perf_counter_ns() - t0) / 1000)
            next_at += period
            i += 1
    finally:
        recorder.close()
    stats = recorder.stats()
    assert not stats.alarm and not stats.dropped, (stats.alarm, stats.dropped)
    return {"wall_us": wall_us, "cpu_us": cpu_us, "late_ms": late_ms, "fsync_s": _fsync_samples(registry)}


def _fsync_samples(registry: CollectorRegistry) -> list[float]:
    """The fsync histogram as one value per observation (its bucket's upper edge: an upper bound)."""
    samples: list[float] = []
    previous = 0.0
    for metric in registry.collect():
        if metric.name != "bilivla_edge_recorder_fsync_seconds":
            continue
        for sample in metric.samples:
            if sample.name.endswith("_bucket"):
                edge = float(sample.labels["le"])
                samples += [edge] * int(sample.value - previous)
                previous = sample.value
    return samples


def _at(values: list[float], q: float) -> float:
    value = percentile(values, q)
    assert value is not None
    return value


def quantiles(values: list[float], digits: int = 1) -> dict[str, float]:
    if not values:
        return {"n": 0}
    return {
        "n": len(values),
        "p50": round(_at(values, 50), digits),
        "p99": round(_at(values, 99), digits),
        "max": round(max(values), digits),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "artifacts/bench/recorder_fsync.json")
    parser.add_argument("--step-hz", type=float, default=10.0, help="steps handed over per second (paper: 2)")
    parser.add_argument("--block-s", type=float, default=4.0)
    parser.add_argument("--blocks", type=int, default=3, help="blocks per configuration, interleaved")
    parser.add_argument("--directory", type=Path, default=ROOT / "artifacts/bench", help="the disk under test")
    args = parser.parse_args()
    steps = prepared_steps(64)
    samples: dict[str, dict[str, list[float]]] = {
        name: {"wall_us": [], "cpu_us": [], "late_ms": [], "fsync_s": []} for name in ("fsync", "no_fsync")
    }
    args.directory.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix="recorder-fsync-", dir=args.directory))
    try:
        for _ in range(args.blocks):
            for name, fsync in (("fsync", True), ("no_fsync", False)):
                block = run_block(scratch / name, steps, fsync, args.block_s, args.step_hz)
                for key, values in block.items():
                    samples[name][key] += values
                shutil.rmtree(scratch / name)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    flush_period_s = RecorderConfig().flush_period_s
    result: dict[str, Any] = {
        "machine": {"platform": platform.platform(), "python": platform.python_version()},
        "threads": threading.active_count(),
        "step_hz": args.step_hz,
        "blocks": args.blocks,
        "block_s": args.block_s,
        "directory": str(args.directory),
        "flush_period_s": flush_period_s,
    }
    for name, block in samples.items():
        result[name] = {
            "handoff_wall_us": quantiles(block["wall_us"]),
            "handoff_cpu_us": quantiles(block["cpu_us"]),
            "loop_late_ms": quantiles(block["late_ms"], 3),
            "fsync_upper_bound_ms": quantiles([v * 1000 for v in block["fsync_s"]], 1),
        }
    fsync_p99_s = _at(samples["fsync"]["fsync_s"], 99) if samples["fsync"]["fsync_s"] else 0.0
    result["power_loss_bound_s"] = round(flush_period_s + fsync_p99_s, 3)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"flight recorder, {args.step_hz:g} steps/s, {args.blocks}×{args.block_s:g} s per configuration:")
    print(f"{'':10} {'hand-off wall µs p50/p99/max':>30} {'cpu µs p50/p99':>16} {'loop late ms p50/p99/max':>26}")
    for name in ("fsync", "no_fsync"):
        r = result[name]
        w, c, late = r["handoff_wall_us"], r["handoff_cpu_us"], r["loop_late_ms"]
        print(
            f"{name:10} {w['p50']:>10} {w['p99']:>9} {w['max']:>9} {c['p50']:>8} {c['p99']:>7} "
            f"{late['p50']:>9} {late['p99']:>8} {late['max']:>8}"
        )
    f = result["fsync"]["fsync_upper_bound_ms"]
    print(f"fsync per chunk (bucket upper edges), ms: n {f['n']}, p50 ≤ {f.get('p50')}, p99 ≤ {f.get('p99')}")
    print(f"power-loss bound: flush_period_s {flush_period_s} + p99 fsync = {result['power_loss_bound_s']} s")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
