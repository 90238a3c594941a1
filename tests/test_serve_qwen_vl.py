"""`bilivla model init-tiny` then `bilivla serve --backend qwen-vl`: the VLA served over Zenoh and HTTP."""

from __future__ import annotations

import base64
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from edge_agent.inference import InferenceClient
from model_server.decision_schema import ParsedDecision, parse_decision
from protos import pb
from services.codec import encode_jpeg
from services.processes import ProcessGroup, free_port, wait_port
from tests.trust import SERVER_KEY, signing_args, trust_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

ROOT = Path(__file__).resolve().parents[1]


def test_tiny_checkpoint_served_over_zenoh_and_http(tmp_path: Path, zsession, router_port: int) -> None:  # type: ignore[no-untyped-def]
    model, adapter = tmp_path / "tiny", tmp_path / "tiny-lora"
    out = subprocess.run(
        [sys.executable, "-m", "apps.cli", "model", "init-tiny", str(model), "--adapter", str(adapter)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={"HF_HUB_OFFLINE": "1", "PATH": "/usr/bin:/bin"},
    )
    assert out.returncode == 0, out.stderr
    assert (model / "model.safetensors").is_file() and (adapter / "adapter_config.json").is_file()
    http_port = free_port()
    with ProcessGroup(tmp_path / "logs") as procs:
        server = procs.start(
            "server",
            [
                "serve",
                "--backend",
                "qwen-vl",
                "--model",
                str(model),
                "--adapter",
                str(adapter),
                "--server-id",
                "gpu-tiny",
                "--connect",
                f"tcp/127.0.0.1:{router_port}",
                "--http-port",
                str(http_port),
                *signing_args(),
            ],
        )
        wait_port(http_port, 120, server)
        client = InferenceClient(zsession(), "default", "cart-1", 2.0, trust_for([("gpu-tiny", SERVER_KEY)]))
        end = time.monotonic() + 30
        while not client.liveness.alive and time.monotonic() < end:
            time.sleep(0.05)
        jpeg = encode_jpeg((np.random.default_rng(0).random((480, 640, 3)) * 255).astype(np.uint8))
        for seq, stage in enumerate(
            (pb.STAGE_ENTRY_NAVIGATION, pb.STAGE_LUMEN_TRAVERSAL, pb.STAGE_CALCULUS_LOCALISATION)
        ):
            result = client.request(
                pb.Observation(cart_id="cart-1", epoch=1, seq=seq, stage=stage, jpeg=jpeg, width=640, height=480)
            )
            # The grammar makes every answer of even a random model a valid decision.
            assert result.decision is not None, (result.failure, result.detail)
            assert result.decision.message.model.name == "tiny"
            assert isinstance(parse_decision(result.decision.message.raw_output), ParsedDecision)
            timings = result.decision.message.timings
            # 300 image tokens; the grammar makes every free part one pass and appends the scaffold.
            assert timings.prompt_tokens > 300 and timings.generated_tokens > timings.forward_passes > 1
            assert timings.prefill_s > 0 and timings.decode_s > 0
            assert timings.inference_s >= timings.prefill_s + timings.decode_s
        client.close()
        assert httpx.get(f"http://127.0.0.1:{http_port}/ready", timeout=5).json()["status"] == "ready"
        body = {
            "model": "tiny",
            "stage": "entry",
            "messages": [
                {
                    "role": "user",
                    "content": [
                        {
                            "type": "image_url",
                            "image_url": {"url": "data:image/jpeg;base64," + base64.b64encode(jpeg).decode()},
                        },
                        {"type": "text", "text": "Align with the papilla."},
                    ],
                }
            ],
        }
        response = httpx.post(f"http://127.0.0.1:{http_port}/v1/chat/completions", json=body, timeout=30)
        assert response.status_code == 200, response.text
        completion = response.json()
        assert isinstance(parse_decision(completion["choices"][0]["message"]["content"]), ParsedDecision)
        assert completion["usage"]["prompt_tokens"] > 300 and completion["usage"]["completion_tokens"] > 0
        assert completion["bilivla"]["timings"]["forward_passes"] > 1
        metrics = httpx.get(f"http://127.0.0.1:{http_port}/metrics", timeout=5).text
        for name in (
            "bilivla_server_time_to_first_token_seconds_count 4.0",
            "bilivla_server_request_queue_time_seconds_count 4.0",
            "bilivla_server_forward_passes_per_decision_count 4.0",
            "bilivla_server_format_failures_total 0.0",
        ):
            assert name in metrics, name
