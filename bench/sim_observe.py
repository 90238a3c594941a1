"""Phantom render cost (``make bench``): median and p90 milliseconds per ``Phantom.observe`` at each
stage's start pose, 640×480. Target ≤ 15 ms per frame on a 2-core CPU, so the simulated camera keeps
up with 30 fps with room for the rest of the loop. Prints a table and writes JSON (``--out``)."""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.domain import Stage  # noqa: E402
from sim.phantom import Phantom  # noqa: E402

TARGET_MS = 15.0


def measure(seed: int = 4, frames: int = 30) -> dict[str, Any]:
    phantom = Phantom(seed)
    stages: dict[str, dict[str, float]] = {}
    for stage in Stage:
        joints = phantom.start_joints(stage, np.random.default_rng(1000 + seed))
        phantom.observe(joints)  # first call builds the per-stage caches
        samples = []
        for _ in range(frames):
            started = time.perf_counter()
            phantom.observe(joints)
            samples.append((time.perf_counter() - started) * 1000)
        samples.sort()
        stages[stage.value] = {
            "median_ms": statistics.median(samples),
            "p90_ms": samples[int(0.9 * (len(samples) - 1))],
        }
    worst = max(s["median_ms"] for s in stages.values())
    return {
        "bench": "sim_observe",
        "platform": {"python": platform.python_version(), "machine": platform.machine(), "cpus": _cpus()},
        "frames_per_stage": frames,
        "stages": stages,
        "target_ms": TARGET_MS,
        "target_met": worst <= TARGET_MS,
    }


def _cpus() -> int:
    import os

    return len(os.sched_getaffinity(0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "artifacts/bench/sim_observe.json")
    parser.add_argument("--frames", type=int, default=30)
    args = parser.parse_args()
    result = measure(frames=args.frames)
    print(f"{'stage':<10} {'median ms':>10} {'p90 ms':>8}")
    for name, row in result["stages"].items():
        print(f"{name:<10} {row['median_ms']:>10.1f} {row['p90_ms']:>8.1f}")
    print(f"target ≤ {TARGET_MS:.0f} ms median: {'target met' if result['target_met'] else 'MISSED'}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
