"""The simulator computes in one thread per pool: NumPy's and OpenCV's BLAS pools and OpenCV's worker
pool spin beside the edge on a cart's two cores (apps.sim.one_thread_per_pool)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# In a fresh interpreter (the pools of this test process are not the simulator's): the pools the
# process loads, as the simulator loads them (NumPy, OpenCV, the phantom), before and after.
PROBE = """
import json, cv2, threadpoolctl
import sim.phantom
from apps.sim import one_thread_per_pool
before = one_thread_per_pool()
after = {p["prefix"]: p["num_threads"] for p in threadpoolctl.threadpool_info()}
print(json.dumps({"before": before, "after": after, "opencv": cv2.getNumThreads()}))
"""


@pytest.mark.timeout(60)
def test_the_simulator_limits_every_pool_to_one_thread() -> None:
    # The thread variables a caller may have set would hide what the function does: cleared.
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    done = subprocess.run(
        [sys.executable, "-c", PROBE], cwd=ROOT, env=env, capture_output=True, text=True, timeout=50, check=False
    )
    assert done.returncode == 0, done.stderr
    pools = json.loads(done.stdout)
    assert any(prefix.startswith("libscipy_openblas") or prefix == "libopenblas" for prefix in pools["after"]), pools
    assert set(pools["after"].values()) == {1}, pools
    assert pools["opencv"] == 1
    if (os.cpu_count() or 1) > 1:  # on one core there is nothing to limit: the test would prove nothing
        assert max(pools["before"].values()) > 1, pools
