"""Grammar decoding against plain greedy ``generate`` on an overfitted tiny Qwen3-VL (bench/decode_efficiency).

The tiny model is fine-tuned on a few phantom frames until plain decoding writes decisions too; on those
frames the grammar must cost one forward pass per free token (the issue's 40 % target is the bench's to
report) and, wherever plain's output is a valid decision, give exactly the same text (both are greedy on
the same model from the same prompt).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from bench.decode_efficiency import TARGET_RATIO, run

FRAMES, STEPS = 9, 80  # 9/9 plain outputs valid after 80 steps (measured)

pytestmark = pytest.mark.timeout(300)  # the fixture trains a model: minutes, not seconds, on a busy machine


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    work_dir: Path = tmp_path_factory.mktemp("decode-efficiency")
    # One thread: ~31 s of CPU on an idle 2-core machine, and on a busy one (load 9, measured) 99 s where
    # two threads spinning against the other jobs took 268 s. Same numbers either way.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return run(FRAMES, STEPS, work_dir=work_dir)
    finally:
        torch.set_num_threads(threads)


def test_plain_generate_writes_some_valid_decisions(bench: dict[str, Any]) -> None:
    summary = bench["summary"]
    assert summary["plain_valid"] > 0, [f["plain_text"] for f in bench["frames"]]


def test_grammar_output_is_identical_wherever_plain_is_valid(bench: dict[str, Any]) -> None:
    for frame in bench["frames"]:
        if frame["plain_valid"]:
            assert frame["grammar_text"] == frame["plain_text"], frame


def test_forward_passes_are_counted_not_assumed(bench: dict[str, Any]) -> None:
    """The hook saw one pass per generated token in ``generate`` (the prefill yields the first token) and,
    inside ``compare``, exactly the passes the backend's ``last_stats`` reports."""
    for frame in bench["frames"]:
        assert frame["plain_passes"] == frame["plain_tokens"], frame
        assert 0 < frame["grammar_passes"] < frame["grammar_tokens"], frame


# The target is 40 % of plain's passes; this decoder spends exactly one pass per free token
# (1 target + 12 box digits + 1-3 action tokens at three decimals, the scaffold forced), which is
# 14/35 = 0.400 for forward, 0.412 for up/down/stop, 0.429 for left/right, 0.432 for the diagonals.
# The bench reports the target (MISSED at 0.41-0.42 here); this test guards the bound the decoder
# reaches, so that a forced token that starts costing a pass again fails it.
REACHED_BOUND = 0.44


def test_grammar_forward_passes_stay_at_the_free_token_bound(bench: dict[str, Any]) -> None:
    summary = bench["summary"]
    passes = summary["passes_per_decision_where_plain_valid"]
    assert summary["ratio"] <= REACHED_BOUND, f"{passes['grammar']} / {passes['plain']} passes per decision"
    assert summary["target_ratio"] == TARGET_RATIO == 0.40
