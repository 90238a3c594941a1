"""The evaluation's baseline backends (model_server.backends.baselines): oracle, always-forward, majority.

The oracle is fed the simulator's ground truth over a real Zenoh session (two peers on loopback,
``apps.sim.SimFrameTruth`` answering from the simulator's TruthLog, as in ``bilivla sim``); without a
simulator it refuses every request.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from apps.sim import SimFrameTruth, TruthLog
from model_server.backends.base import BASELINES, BackendError, BackendRequest, create_backend
from services.config import ZenohConfig
from services.domain import Action, Box, Joints, Stage, Target
from services.processes import free_port
from services.zenoh_session import open_session
from sim.phantom import Phantom

FRAME = np.zeros((480, 640, 3), np.uint8)


def test_the_baselines_are_registered_backends() -> None:
    assert BASELINES == ("oracle", "always-forward", "majority")
    forward = create_backend("always-forward")
    (result,) = forward.infer_batch([BackendRequest(FRAME, Stage.LUMEN_TRAVERSAL, "")])
    assert result.ok and result.action is Action.FORWARD and result.target is Target.LUMEN
    assert result.box == Box(0.25, 0.25, 0.5, 0.5)


def test_majority_takes_each_tasks_most_frequent_label(tmp_path: Path) -> None:
    rows = [("entry", "forward")] * 3 + [("entry", "left")] + [("lumen", "up")] * 2 + [("calculus", "stop")]
    (tmp_path / "train.jsonl").write_text("".join(json.dumps({"stage": s, "action": a}) + "\n" for s, a in rows))
    majority = create_backend("majority", model_dir=str(tmp_path))
    results = majority.infer_batch([BackendRequest(FRAME, stage, "") for stage in Stage])
    assert [r.action for r in results] == [Action.FORWARD, Action.UP, Action.STOP]
    with pytest.raises(BackendError, match="no train split"):
        create_backend("majority", model_dir=str(tmp_path / "nowhere"))
    (tmp_path / "train.jsonl").write_text(json.dumps({"stage": "entry", "action": "up"}) + "\n")
    with pytest.raises(BackendError, match="no frames of lumen, calculus"):
        create_backend("majority", model_dir=str(tmp_path))


@pytest.mark.timeout(60)
def test_the_oracle_decides_by_the_rule_on_that_frames_ground_truth() -> None:
    phantom = Phantom(2)
    truths, log = {}, TruthLog()
    for i, stage in enumerate(Stage):
        truths[1000 + i] = phantom.observe(phantom.start_joints(stage, np.random.default_rng(i))).truth
        log.add(1000 + i, truths[1000 + i], Joints(), captured_ns=5_000_000_000 + i * 33_000_000)
    port = free_port()
    sim = open_session(ZenohConfig(mode="peer", listen=[f"tcp/127.0.0.1:{port}"]))
    served = SimFrameTruth(sim, "cart-7", log)
    oracle = create_backend("oracle", zenoh=ZenohConfig(mode="peer", connect=[f"tcp/127.0.0.1:{port}"]))
    oracle.load()
    try:
        time.sleep(0.5)  # the peers find each other
        for i, stage in enumerate(Stage):
            (result,) = oracle.infer_batch([BackendRequest(FRAME, stage, "", cart_id="cart-7", frame_id=1000 + i)])
            expected = truths[1000 + i].label(stage)
            assert result.ok, result.error
            assert (result.target, result.action) == (expected.target, expected.action)
            assert result.box is not None
            box, want = result.box, expected.box
            assert (box.x, box.y, box.w, box.h) == pytest.approx((want.x, want.y, want.w, want.h), abs=1e-5)
        # Without a frame id, by the ring's capture stamp (carried through a float of seconds).
        stamp = int((5_000_000_000 + 2 * 33_000_000) / 1e9 * 1e9) - 1
        (by_time,) = oracle.infer_batch([BackendRequest(FRAME, Stage.CALCULUS_LOCALISATION, "", cart_id="cart-7",
                                                        capture_mono_ns=stamp)])  # fmt: skip
        assert by_time.ok and by_time.action is truths[1002].label(Stage.CALCULUS_LOCALISATION).action
        # Another cart, or a frame it does not (or no longer) keep: refused, never guessed.
        entry = Stage.ENTRY_NAVIGATION
        (other,) = oracle.infer_batch([BackendRequest(FRAME, entry, "", cart_id="cart-8", frame_id=1000)])
        (old,) = oracle.infer_batch([BackendRequest(FRAME, entry, "", cart_id="cart-7", frame_id=1)])
        (between,) = oracle.infer_batch([BackendRequest(FRAME, entry, "", cart_id="cart-7",
                                                        capture_mono_ns=5_000_000_000 + 16_000_000)])  # fmt: skip
        assert not other.ok and not old.ok and not between.ok and "no ground truth" in other.error
        assert served.refused >= 2, "the simulator refused (and counted) the unkept frame and the stamp between"
    finally:
        oracle.unload()
        served.close()
        sim.close()


@pytest.mark.timeout(30)
def test_without_a_simulator_the_oracle_refuses_every_request() -> None:
    oracle = create_backend("oracle", zenoh=ZenohConfig(mode="peer"))
    oracle.load()
    try:
        started = time.monotonic()
        lumen = Stage.LUMEN_TRAVERSAL
        (result,) = oracle.infer_batch([BackendRequest(FRAME, lumen, "", cart_id="real-cart", frame_id=5)])
        assert not result.ok and "not a simulated cart" in result.error
        assert time.monotonic() - started < 1.0
        (nameless,) = oracle.infer_batch([BackendRequest(FRAME, Stage.LUMEN_TRAVERSAL, "")])
        assert not nameless.ok and "names no cart" in nameless.error
    finally:
        oracle.unload()
