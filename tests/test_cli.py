"""The operator's command line against a running edge (simulated cart) over a real Zenoh router."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.sim_harness import SimEdge

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]

ROOT = Path(__file__).resolve().parents[1]


def bilivla(*args: str) -> subprocess.CompletedProcess[str]:
    out = subprocess.run(
        [sys.executable, "-m", "apps.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    # Usage errors come in a box wrapped to the terminal's width: compare the words only.
    out.stderr = " ".join(out.stderr.replace("│", " ").replace("╭", " ").replace("╰", " ").split())
    return out


def test_stage_and_control_reach_the_edge(router_port: int) -> None:
    endpoint = f"tcp/127.0.0.1:{router_port}"
    edge = SimEdge(router_port)
    try:
        out = bilivla("stage", "lumen", "--cart-id", edge.cart_id, "--connect", endpoint)
        assert out.returncode == 0, out.stderr
        assert "stage lumen traversal" in out.stdout
        assert edge.agent.supervisor.state.stage is not None
        assert edge.agent.supervisor.state.stage.value == "lumen"
        out = bilivla("control", "estop", "--cart-id", edge.cart_id, "--connect", endpoint, "--reason", "test")
        assert out.returncode == 0, out.stderr
        edge.wait(lambda: edge.mode == "estop", 5, "estop")
        out = bilivla("control", "reset", "--cart-id", edge.cart_id, "--connect", endpoint)
        assert out.returncode == 0
        edge.wait(lambda: edge.mode == "idle", 5, "idle")
    finally:
        edge.close()


def test_cli_errors_are_clear(router_port: int) -> None:
    endpoint = f"tcp/127.0.0.1:{router_port}"
    out = bilivla("stage", "calculs", "--connect", endpoint)
    assert out.returncode == 2 and "Did you mean 'calculus'" in out.stderr
    out = bilivla("control", "launch", "--connect", endpoint)
    assert out.returncode == 2 and "enable, pause, resume, estop or reset" in out.stderr
    out = bilivla("control", "pause", "--cart-id", "nobody", "--connect", endpoint)
    assert out.returncode == 1 and "not alive" in out.stderr
    out = bilivla("control", "pause", "--connect", "tcp/127.0.0.1:9")
    assert out.returncode == 1 and "Is the router running" in out.stderr
    out = bilivla("edge", "--set", "camra.fps=3")
    assert out.returncode == 2 and "Did you mean 'camera'" in out.stderr


@pytest.mark.parametrize(
    ("toml", "words"),
    [
        (
            'cart_id = "cart-7"\n',
            ["camera.source is not set", 'source = "shm"', "bilivla capture --device", "bilivla edge --sim"],
        ),
        (
            'cart_id = "cart-7"\n[camera]\nsource = "opencv"\n',
            ["can.interface is not set", 'interface = "socketcan"', "bilivla edge --sim"],
        ),
        ('[camera]\nsource = "sim"\n[can]\ninterface = "virtual"\n', ["only `bilivla edge --sim` starts it"]),
    ],
)
def test_a_cart_config_without_its_devices_is_refused(tmp_path: Path, toml: str, words: list[str]) -> None:
    """A real cart never runs the simulator by accident: without --sim the camera and the CAN bus must be
    named, and the simulated phantom is refused (before any Zenoh session or device is opened)."""
    cart = tmp_path / "cart.toml"
    cart.write_text(toml)
    out = bilivla("edge", "--config", str(cart), "--metrics-port", "0", "--set", "recorder.enabled=false")
    assert out.returncode == 1, out.stdout + out.stderr
    for word in words:
        assert word in out.stderr


def test_sim_start_needs_sim() -> None:
    out = bilivla("edge", "--sim-start", "lumen")
    assert out.returncode == 2 and "--sim-start, --sim-start-seed and --sim-difficulty need --sim" in out.stderr
    out = bilivla("edge", "--sim", "--sim-start", "lumin")
    assert out.returncode == 2 and "Did you mean 'lumen'" in out.stderr


def test_an_unknown_difficulty_is_refused_by_the_simulator_before_it_starts() -> None:
    """The edge imports nothing of sim/, so `bilivla sim` (given --difficulty by SimOptions.argv) judges it."""
    from apps.edge import SimOptions

    assert SimOptions(difficulty="hard").argv()[-2:] == ["--difficulty", "hard"]
    out = bilivla("sim", "--difficulty", "hrad", "--can-port", "0", "--ring", f"test-{os.getpid()}")
    assert out.returncode == 2 and "unknown phantom difficulty 'hrad'" in out.stderr, out.stderr
