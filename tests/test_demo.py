"""`bilivla demo` itself: the three stages over the real processes, and Ctrl-C leaves nothing running."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.waiting import group_pids, process_alive

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

ROOT = Path(__file__).resolve().parents[1]
BILIVLA = [sys.executable, "-m", "apps.cli"]


def test_demo_runs_the_three_stages(tmp_path: Path) -> None:
    out = subprocess.run(
        [*BILIVLA, "demo", "--json", "--seed", "7", "--step-hz", "5", "--max-steps", "50", "--out", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    report = json.loads(out.stdout)
    assert report["ok"] is True
    assert [s["stage"] for s in report["stages"]] == ["entry", "lumen", "calculus"]
    for stage in report["stages"]:
        assert stage["success"], stage
        assert 1 <= stage["steps"] <= 50
        assert stage["latency_ms_p99"] is not None and stage["latency_ms_p99"] < report["deadline_s"] * 1000
        assert not stage["fault"]
    # The last stage ends on the model's "stop" with the calculus centred.
    assert report["stages"][-1]["actions"].get("stop", 0) >= 1
    assert report["gif_frames"] >= sum(s["steps"] for s in report["stages"]) - 3
    assert Path(report["gif"]).stat().st_size > 10_000
    assert json.loads((tmp_path / "summary.json").read_text()) == report
    # Every process the demo started has exited.
    pids = group_pids(tmp_path / "logs")
    assert len(pids) == 3 and not [p for p in pids if process_alive(p)]


def test_ctrl_c_leaves_nothing_running(tmp_path: Path) -> None:
    demo = subprocess.Popen(
        [*BILIVLA, "demo", "--step-hz", "2", "--out", str(tmp_path)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert demo.stdout is not None
    pids_file = tmp_path / "logs" / "pids"
    seen = []
    end = time.monotonic() + 60
    for line in demo.stdout:
        seen.append(line)
        if "stage: entry navigation" in line or time.monotonic() > end:
            break
    assert any("stage: entry navigation" in line for line in seen), "".join(seen)
    pids = [int(line.split()[1]) for line in pids_file.read_text().splitlines()]
    assert len(pids) == 3 and all(process_alive(p) for p in pids)
    # The edge's own child, the simulator (bilivla sim), is left to the edge to stop.
    (sim_pid,) = [
        int(p) for p in re.findall(r"simulator started \(pid (\d+)\)", (tmp_path / "logs" / "edge.log").read_text())
    ]
    pids.append(sim_pid)
    assert process_alive(sim_pid)
    demo.send_signal(signal.SIGINT)
    demo.wait(timeout=30)
    end = time.monotonic() + 15
    while [p for p in pids if process_alive(p)] and time.monotonic() < end:
        time.sleep(0.1)
    assert not [p for p in pids if process_alive(p)], "a process of the demo survived Ctrl-C"
