"""The wire contract: every message round-trips, and the committed generated code is current."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from protos import pb

ROOT = Path(__file__).resolve().parents[1]


def _examples() -> list[object]:
    joints = pb.JointState(theta_x=0.1, theta_y=-0.2, theta_z=3.5)
    model = pb.ModelRef(name="reference-detector", version="1", digest="ab" * 32)
    decision = pb.Decision(
        cart_id="cart-1",
        epoch=3,
        seq=17,
        status=pb.DECISION_OK,
        target=pb.TARGET_PAPILLA,
        bbox=pb.BoundingBox(x=0.25, y=0.5, w=0.125, h=0.25),
        action=pb.ACTION_LEFT_UP,
        model=model,
        timings=pb.ServerTimings(
            server_id="gpu-1", queue_s=0.001, preprocess_s=0.002, inference_s=0.01, total_s=0.013, batch_size=2
        ),
        raw_output='{"target":"papilla"}',
    )
    return [
        pb.Observation(
            cart_id="cart-1",
            epoch=3,
            seq=17,
            capture_mono_ns=123456789,
            stage=pb.STAGE_LUMEN_TRAVERSAL,
            instruction="Advance along the lumen.",
            jpeg=b"\xff\xd8\xff\xe0jpeg",
            width=640,
            height=480,
            joints=joints,
            deadline_s=0.25,
        ),
        decision,
        pb.StageCommand(stage=pb.STAGE_CALCULUS_LOCALISATION, instruction="Centre the calculus.", operator_id="dr-a"),
        pb.Control(command=pb.CONTROL_ESTOP, operator_id="dr-a", reason="bleeding"),
        pb.EdgeState(
            cart_id="cart-1",
            mode=pb.MODE_FALLBACK,
            stage=pb.STAGE_ENTRY_NAVIGATION,
            joints=joints,
            joints_actual=joints,
            last_fallback=pb.FALLBACK_DEADLINE_MISS,
            fallback_steps=2,
            fault="",
            server_alive=True,
            model=model,
            epoch=3,
            seq=17,
            state_mono_ns=42,
            steps=9,
        ),
        pb.ExecutedDecision(
            cart_id="cart-1",
            epoch=3,
            seq=17,
            decision=decision,
            requested_action=pb.ACTION_FORWARD,
            executed_action=pb.ACTION_BACKWARD,
            reason=pb.FALLBACK_WALL_CONTACT_LOCAL,
            requested=joints,
            sent=joints,
            clamped=True,
            mode=pb.MODE_FALLBACK,
            decision_latency_s=0.02,
            stage=pb.STAGE_ENTRY_NAVIGATION,
            sent_mono_ns=99,
        ),
        pb.SimTruth(
            cart_id="cart-1",
            seq=17,
            wall_contact=True,
            entry_reached=False,
            calculus_discovered=True,
            calculus_centred=False,
            boxes=[pb.TargetBox(target=pb.TARGET_CALCULUS, bbox=pb.BoundingBox(x=0.4, y=0.4, w=0.2, h=0.2))],
            joints=joints,
            depth_mm=12.5,
        ),
        pb.ModelCommand(op=pb.MODEL_OP_LOAD, version="bilivla/1.1", force=True, requested_by="ops@gpu-box", warm_up=3),
        pb.ModelStatus(
            ok=True,
            server_id="gpu-1",
            active=model,
            previous=model,
            shadow=model,
            versions=[
                pb.ModelVersion(
                    ref=model,
                    backend="qwen-vl",
                    state=pb.VERSION_STATE_ACTIVE,
                    created="2026-12-13T00:00:00Z",
                    notes="SFT + GRPO",
                    has_evaluation=True,
                    miou=0.61,
                    pr=0.8,
                    sr=0.7,
                    load_s=4.5,
                    previous=True,
                )
            ],
            shadow_report=pb.ShadowReport(
                shadow=model,
                compared=10,
                agreed=9,
                mean_iou=0.8,
                shadow_failures=1,
                confusion=[pb.ActionPair(active=pb.ACTION_FORWARD, shadow=pb.ACTION_LEFT, count=1)],
                target_agreed=10,
            ),
            problems=["bilivla/broken: manifest.json: missing key 'files'"],
            message="activated bilivla/1.1",
        ),
    ]


@pytest.mark.parametrize("message", _examples(), ids=lambda m: type(m).__name__)
def test_round_trip(message) -> None:  # type: ignore[no-untyped-def]
    data = message.SerializeToString()
    again = type(message).FromString(data)
    assert again == message
    assert again.SerializeToString() == data
    # Every field set above survives, not just the defaults.
    assert again.ListFields() == message.ListFields()


def test_every_contract_message_has_an_example() -> None:
    names = {type(m).__name__ for m in _examples()}
    required = {"Observation", "Decision", "StageCommand", "Control", "EdgeState", "ExecutedDecision", "SimTruth"}
    required |= {"ModelCommand", "ModelStatus"}
    assert required <= names


@pytest.mark.timeout(60)
def test_generated_code_is_current(tmp_path: Path) -> None:
    pytest.importorskip("grpc_tools")
    shutil.copytree(ROOT / "protos", tmp_path / "protos", ignore=shutil.ignore_patterns("*_pb2.py*", "__pycache__"))
    subprocess.run(
        [
            sys.executable,
            "-m",
            "grpc_tools.protoc",
            "-I.",
            "--python_out=.",
            "--pyi_out=.",
            "protos/bilivla/v1/bilivla.proto",
        ],
        cwd=tmp_path,
        check=True,
    )
    for name in ("bilivla_pb2.py", "bilivla_pb2.pyi"):
        fresh = (tmp_path / "protos/bilivla/v1" / name).read_text()
        committed = (ROOT / "protos/bilivla/v1" / name).read_text()
        assert fresh == committed, f"protos/bilivla/v1/{name} is stale: run `make proto` and commit"
