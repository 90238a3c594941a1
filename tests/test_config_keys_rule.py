"""Config loading, the key space and the paper's decision rule."""

from __future__ import annotations

from pathlib import Path

import pytest

from edge_agent.config import EdgeConfig
from model_server.config import ServerConfig
from services import keys
from services.config import ConfigError, load
from services.decision_rule import RuleConfig, best_bend, decide, is_wall_contact_label
from services.domain import WHOLE_IMAGE, Action, Box, Stage, Target


def test_config_loads_toml_and_overrides(tmp_path: Path) -> None:
    path = tmp_path / "edge.toml"
    path.write_text('cart_id = "or-3"\nstep_hz = 2\n[camera]\nfps = 25\n[can]\ninterface = "socketcan"\n')
    config = load(path, EdgeConfig, {"decision_deadline_s": 0.3})
    assert config.cart_id == "or-3"
    assert config.step_hz == 2.0
    assert config.camera.fps == 25.0
    assert config.can.interface == "socketcan"
    assert config.decision_deadline_s == 0.3


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"camra.fps": 1}, "Did you mean 'camera'"),
        ({"step_hz": "fast"}, "step_hz must be float"),
        ({"step_hz": 2.0, "decision_deadline_s": 0.6}, "must be shorter than a step"),
        ({"zenoh.mode": "client"}, "needs at least one zenoh.connect"),
        ({"zenoh.mode": "satellite"}, "peer, client or router"),
        ({"jpeg_quality": 0}, "jpeg_quality"),
    ],
)
def test_config_errors_are_clear(overrides: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load(None, EdgeConfig, overrides)


def test_missing_config_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load(tmp_path / "nope.toml", ServerConfig)


def test_key_space() -> None:
    assert keys.infer("default", "gpu-1") == "bilivla/infer/default/gpu-1"
    assert keys.pool_server("default", "gpu-1") == "bilivla/alive/pool/default/server/gpu-1"
    assert keys.pool_carts("default") == "bilivla/alive/pool/default/cart/*"
    assert keys.every_pool("gpu-1") == "bilivla/infer/*/gpu-1"
    assert keys.every_pool_cart("cart-1") == "bilivla/alive/pool/*/cart/cart-1"
    assert keys.state("cart-1") == "bilivla/cart/cart-1/state"
    assert keys.control("cart-1") == "bilivla/cart/cart-1/control"
    assert keys.server_admin("gpu-1") == "bilivla/server/gpu-1/admin/**"
    assert keys.alive_server("gpu-1") == "bilivla/alive/server/gpu-1"
    assert keys.last_segment(keys.alive_cart("c.2")) == "c.2"
    for bad in ("a/b", "*", "cart 1", "", "$x"):
        with pytest.raises(ValueError, match="may only contain"):
            keys.state(bad)


def test_stage_parse_suggests() -> None:
    assert Stage.parse("Lumen Traversal") is Stage.LUMEN_TRAVERSAL
    with pytest.raises(ValueError, match="Did you mean 'calculus'"):
        Stage.parse("calculs")


def _box_at(cx: float, cy: float, size: float = 0.1) -> Box:
    return Box(cx - size / 2, cy - size / 2, size, size)


@pytest.mark.parametrize(
    ("centre", "expected"),
    [
        ((0.5, 0.5), Action.FORWARD),
        ((0.5 + 40 / 640, 0.5), Action.FORWARD),  # inside the 44 px focus region
        ((0.2, 0.5), Action.LEFT),
        ((0.8, 0.5), Action.RIGHT),
        ((0.5, 0.2), Action.UP),
        ((0.5, 0.8), Action.DOWN),
        ((0.2, 0.2), Action.LEFT_UP),
        ((0.8, 0.8), Action.RIGHT_DOWN),
        ((0.2, 0.8), Action.LEFT_DOWN),
        ((0.8, 0.2), Action.RIGHT_UP),
    ],
)
def test_rule_bends_toward_the_target(centre: tuple[float, float], expected: Action) -> None:
    decision = decide(Stage.ENTRY_NAVIGATION, _box_at(*centre), wall_contact=False)
    assert decision.action is expected
    assert decision.target is Target.PAPILLA


def test_rule_argmin_reduces_the_offset() -> None:
    for dx, dy in [(100, 3), (-60, 45), (5, -200), (150, 150)]:
        action = best_bend(dx, dy, 40.0)
        bx, by = action.bend_direction
        assert (dx - 40 * bx) ** 2 + (dy - 40 * by) ** 2 < dx**2 + dy**2


def test_rule_calculus_stop_needs_centred_and_close() -> None:
    small = _box_at(0.5, 0.5, 0.1)  # area 0.01 < 0.04
    close = _box_at(0.5, 0.5, 0.3)
    assert decide(Stage.CALCULUS_LOCALISATION, small, wall_contact=False).action is Action.FORWARD
    assert decide(Stage.CALCULUS_LOCALISATION, close, wall_contact=False).action is Action.STOP
    # A centred, close lumen is never a stop: only the calculus stage stops.
    assert decide(Stage.LUMEN_TRAVERSAL, close, wall_contact=False).action is Action.FORWARD


def test_rule_wall_contact_label() -> None:
    decision = decide(Stage.LUMEN_TRAVERSAL, _box_at(0.5, 0.5), wall_contact=True)
    assert decision == decide(Stage.ENTRY_NAVIGATION, None, wall_contact=True)
    assert (decision.target, decision.box, decision.action) == (Target.WALL, WHOLE_IMAGE, Action.BACKWARD)
    assert is_wall_contact_label(decision.box, decision.action)
    assert not is_wall_contact_label(WHOLE_IMAGE, Action.FORWARD)
    assert not is_wall_contact_label(_box_at(0.5, 0.5), Action.BACKWARD)


def test_rule_config_focus_radius() -> None:
    box = _box_at(0.5 + 60 / 640, 0.5)
    assert decide(Stage.ENTRY_NAVIGATION, box, wall_contact=False).action is Action.RIGHT
    wide = RuleConfig(focus_radius_px=80)
    assert decide(Stage.ENTRY_NAVIGATION, box, wall_contact=False, config=wide).action is Action.FORWARD


@pytest.mark.parametrize(("name", "cls"), [("cart.example.toml", EdgeConfig), ("server.example.toml", ServerConfig)])
def test_shipped_example_configs_load(name: str, cls: type) -> None:
    config = load(Path(__file__).resolve().parents[1] / "deploy" / name, cls)
    assert config.zenoh.mode == "client"


def test_backend_names_come_from_the_registry() -> None:
    """An unknown backend is refused on load with a hint, and each backend gets only the settings its
    registry entry takes."""
    with pytest.raises(ConfigError, match="Did you mean 'qwen-vl'"):
        load(None, ServerConfig, {"backend": "qwen-lv"})
    with pytest.raises(ConfigError, match="needs model"):
        load(None, ServerConfig, {"backend": "il-cnn"})
    served = load(None, ServerConfig, {"backend": "il-cnn", "model": "/m", "adapter": "/a", "dtype": "bf16"})
    assert served.backend_options() == {"model_dir": "/m", "device": None}
    assert load(None, ServerConfig).backend_options() == {}
