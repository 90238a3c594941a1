"""Phantom frame rate (``make bench``): frames per second of ``Phantom.observe`` at 640×480 on one core.

One core means one thread: the frames are rendered in a child process started with the BLAS / OpenMP
thread variables set to 1 and ``cv2.setNumThreads(1)``, so NumPy and OpenCV cannot spread a frame
over several cores. Per stage, at the stage's start pose, it times ``frames`` calls (after one that
builds the per-stage caches) by the wall clock and by the process's CPU time, and reports

* ``fps_median``: frames per second at the median frame time, and ``fps_p90`` at the 90th-percentile
  frame time (nine frames in ten render at least this fast);
* ``cpu_fps_median``: the same from CPU time, which other jobs on a shared machine do not inflate.

Target: ``fps_median`` ≥ 30 at every stage, so the phantom can stand in for the 30 fps endoscope.
Prints a table and writes JSON (``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
TARGET_FPS = 30.0
# Thread-count variables of the BLAS and OpenMP runtimes NumPy and OpenCV may use; read at import.
ONE_THREAD = {
    name: "1" for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")
}


def measure(seed: int = 4, frames: int = 30) -> dict[str, Any]:
    """The benchmark's result (the JSON written by ``main``), measured in a one-thread child process.

    Raises ``RuntimeError`` with the child's output when it fails."""
    command = [sys.executable, str(Path(__file__).resolve()), "--child", "--seed", str(seed), "--frames", str(frames)]
    done = subprocess.run(command, env={**os.environ, **ONE_THREAD}, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"sim_observe child failed ({done.returncode}):\n{done.stdout}{done.stderr}")
    result: dict[str, Any] = json.loads(done.stdout)
    return result


def _measure_here(seed: int, frames: int) -> dict[str, Any]:
    """Times ``Phantom.observe`` in this process, which must have been started with ``ONE_THREAD``."""
    sys.path.insert(0, str(ROOT))
    import cv2
    import numpy as np

    from services.domain import Stage
    from sim.phantom import Phantom

    cv2.setNumThreads(1)
    phantom = Phantom(seed)
    stages: dict[str, dict[str, float]] = {}
    for stage in Stage:
        joints = phantom.start_joints(stage, np.random.default_rng(1000 + seed))
        phantom.observe(joints)  # first call builds the per-stage caches
        wall, cpu = [], []
        for _ in range(frames):
            started, started_cpu = time.perf_counter(), time.process_time()
            phantom.observe(joints)
            cpu.append((time.process_time() - started_cpu) * 1000)
            wall.append((time.perf_counter() - started) * 1000)
        median_ms, p90_ms, cpu_ms = statistics.median(wall), _p90(wall), statistics.median(cpu)
        stages[stage.value] = {
            "fps_median": round(1000 / median_ms, 1),
            "fps_p90": round(1000 / p90_ms, 1),
            "cpu_fps_median": round(1000 / max(cpu_ms, 1e-3), 1),
            "median_ms": round(median_ms, 2),
            "p90_ms": round(p90_ms, 2),
            "cpu_median_ms": round(cpu_ms, 2),
        }
    worst = min(s["fps_median"] for s in stages.values())
    return {
        "bench": "sim_observe",
        "platform": {"python": platform.python_version(), "machine": platform.machine(), "cpus": _cpus()},
        "threads": {"opencv": cv2.getNumThreads(), **{name: os.environ.get(name) for name in ONE_THREAD}},
        "resolution": f"{phantom.config.render.out_width}x{phantom.config.render.out_height}",
        "frames_per_stage": frames,
        "stages": stages,
        "target_fps": TARGET_FPS,
        "target_met": worst >= TARGET_FPS,
    }


def _p90(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[int(0.9 * (len(ordered) - 1))]


def _cpus() -> int:
    return len(os.sched_getaffinity(0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "artifacts/bench/sim_observe.json")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--seed", type=int, default=4)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)  # measure here, JSON to stdout
    args = parser.parse_args()
    if args.child:
        print(json.dumps(_measure_here(args.seed, args.frames)))
        return
    result = measure(args.seed, args.frames)
    print(f"Phantom.observe at {result['resolution']}, one thread, {result['frames_per_stage']} frames per stage")
    print(f"{'stage':<10} {'FPS median':>10} {'FPS p90':>8} {'ms median':>10} {'ms p90':>7} {'CPU FPS':>8}")
    for name, row in result["stages"].items():
        print(
            f"{name:<10} {row['fps_median']:>10.1f} {row['fps_p90']:>8.1f} {row['median_ms']:>10.1f}"
            f" {row['p90_ms']:>7.1f} {row['cpu_fps_median']:>8.1f}"
        )
    verdict = "target met" if result["target_met"] else "MISSED"
    print(f"target ≥ {TARGET_FPS:.0f} FPS (median, every stage): {verdict}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
