"""``bilivla``: one command line for every process and every operator action.

This module is the composition root: it reads the environment and the config files, builds the
parts (edge agent, simulator, model server) and wires them together. Nothing below it reads
the environment or decides which implementation to use.
"""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from services import config as cfg
from services.domain import ControlCommand, Stage

if TYPE_CHECKING:
    from services.operator import CartLink

app = typer.Typer(
    name="bilivla",
    help="BiliVLA Deploy: the edge agent, model server, Zenoh router and operator tools for autonomous "
    "biliary endoscopy. Start with `bilivla demo` for the closed loop on the simulated phantom.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="TOML config file.", exists=False)]
ConnectOpt = Annotated[
    list[str] | None, typer.Option("--connect", help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447.")
]
SetOpt = Annotated[list[str] | None, typer.Option("--set", help="Override a config key: --set camera.fps=15.")]


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    logging.getLogger("zenoh").setLevel(logging.WARNING)
    logging.getLogger("can").setLevel(logging.WARNING)
    logging.getLogger("canopen").setLevel(logging.WARNING)


def _overrides(items: list[str] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        if not sep:
            raise typer.BadParameter(f"--set expects key=value, got {item!r}")
        try:
            import tomllib

            out[key.strip()] = tomllib.loads(f"v = {raw}")["v"]
        except Exception:
            out[key.strip()] = raw
    return out


def _load(path: Path | None, cls: type, sets: list[str] | None, **direct: Any) -> Any:
    overrides = _overrides(sets)
    overrides.update({k: v for k, v in direct.items() if v is not None})
    try:
        return cfg.load(path, cls, overrides)
    except cfg.ConfigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc


def _stop_event() -> threading.Event:
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def _zenoh_overrides(mode: str | None, connect: list[str] | None, listen: list[str] | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if mode:
        out["zenoh.mode"] = mode
    if connect:
        out["zenoh.connect"] = list(connect)
        out.setdefault("zenoh.mode", "client")
    if listen:
        out["zenoh.listen"] = list(listen)
    return out


@app.command()
def router(
    config: ConfigOpt = None,
    listen: Annotated[list[str] | None, typer.Option(help="Endpoint to listen on.")] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False,
) -> None:
    """Run a Zenoh router from our config (listens on tcp/127.0.0.1:7447 by default)."""
    _setup_logging(verbose)
    from services.zenoh_session import ZenohConnectError, open_session

    conf: cfg.RouterConfig = _load(config, cfg.RouterConfig, None, **_zenoh_overrides(None, None, listen))
    stop = _stop_event()
    try:
        session = open_session(conf.zenoh)
    except ZenohConnectError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    logging.getLogger("bilivla.router").info("router listening on %s", ", ".join(conf.zenoh.listen))
    try:
        stop.wait()
    finally:
        session.close()


@app.command()
def serve(
    config: ConfigOpt = None,
    backend: Annotated[str | None, typer.Option(help="Backend by name: reference or qwen-vl.")] = None,
    model: Annotated[str | None, typer.Option(help="qwen-vl: checkpoint directory (safetensors).")] = None,
    adapter: Annotated[str | None, typer.Option(help="qwen-vl: LoRA adapter directory.")] = None,
    server_id: Annotated[str | None, typer.Option("--server-id", help="This server's id.")] = None,
    pool: Annotated[str | None, typer.Option(help="Inference pool to serve.")] = None,
    connect: ConnectOpt = None,
    mode: Annotated[str | None, typer.Option(help="Zenoh mode: peer, client or router.")] = None,
    http_port: Annotated[int | None, typer.Option("--http-port", help="Port of /metrics (0: off).")] = None,
    set_: SetOpt = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False,
) -> None:
    """Run a model server answering Observations on bilivla/infer/<pool>."""
    _setup_logging(verbose)
    from model_server.backends.base import BackendError
    from model_server.server import ModelServer
    from services.zenoh_session import ZenohConnectError

    direct = {
        "backend": backend,
        "model": model,
        "adapter": adapter,
        "server_id": server_id,
        "pool": pool,
        "http_port": http_port,
    }
    conf: cfg.ServerConfig = _load(config, cfg.ServerConfig, set_, **direct, **_zenoh_overrides(mode, connect))
    stop = _stop_event()
    try:
        ModelServer(conf).run(stop)
    except (BackendError, ZenohConnectError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc


@app.command()
def edge(
    config: ConfigOpt = None,
    sim: Annotated[
        bool, typer.Option("--sim", help="Drive the simulated phantom (camera and CANopen drives).")
    ] = False,
    seed: Annotated[int, typer.Option(help="Simulator seed (anatomy, lighting, start pose).")] = 0,
    cart_id: Annotated[str | None, typer.Option("--cart-id", help="This cart's id.")] = None,
    connect: ConnectOpt = None,
    mode: Annotated[str | None, typer.Option(help="Zenoh mode: peer, client or router.")] = None,
    step_hz: Annotated[float | None, typer.Option("--step-hz", help="Model decision rate, Hz.")] = None,
    deadline: Annotated[float | None, typer.Option("--deadline", help="Decision deadline, seconds.")] = None,
    metrics_port: Annotated[int | None, typer.Option("--metrics-port", help="Port of /metrics (0: off).")] = None,
    set_: SetOpt = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False,
) -> None:
    """Run the edge agent: camera → model server → safety supervisor → CANopen drives."""
    _setup_logging(verbose)
    from services.launch import EdgeStartError, run_edge

    direct = {"cart_id": cart_id, "step_hz": step_hz, "decision_deadline_s": deadline, "metrics_port": metrics_port}
    if sim:
        direct["camera.source"] = "sim"
    conf: cfg.EdgeConfig = _load(config, cfg.EdgeConfig, set_, **direct, **_zenoh_overrides(mode, connect))
    stop = _stop_event()
    try:
        run_edge(conf, stop, sim_seed=seed if sim or conf.camera.source == "sim" else None)
    except EdgeStartError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc


@contextlib.contextmanager
def _cart_link(connect: list[str] | None, cart_id: str) -> Iterator[CartLink]:
    """A link to a live cart over a client session; exits with a clear error when there is none."""
    from services.operator import CartLink
    from services.zenoh_session import ZenohConnectError, open_session

    endpoints = list(connect or ["tcp/127.0.0.1:7447"])
    try:
        session = open_session(cfg.ZenohConfig(mode="client", connect=endpoints))
    except ZenohConnectError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    try:
        link = CartLink(session, cart_id, operator_id="cli")
        try:
            if not link.wait_alive(2.0):
                typer.echo(f"error: cart {cart_id!r} is not alive on this Zenoh network", err=True)
                raise typer.Exit(1)
            yield link
        finally:
            link.close()
    finally:
        session.close()


@app.command()
def stage(
    name: Annotated[str, typer.Argument(help="entry, lumen or calculus.")],
    cart_id: Annotated[str, typer.Option("--cart-id", help="The cart to instruct.")] = "cart-1",
    instruction: Annotated[str, typer.Option(help="Instruction text (default: the stage's standard one).")] = "",
    connect: ConnectOpt = None,
) -> None:
    """Send a stage instruction to a cart (entry navigation, lumen traversal, calculus localisation)."""
    from services.wire import STAGE_TO_PB

    try:
        target = Stage.parse(name)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    with _cart_link(connect, cart_id) as link:
        link.send_stage(target, instruction)
        state = link.wait_for(lambda s: s.stage == STAGE_TO_PB[target], 2.0)
        typer.echo(f"{cart_id}: stage {target.label}" + ("" if state else " sent (no confirmation yet)"))


@app.command()
def control(
    command: Annotated[str, typer.Argument(help="enable, pause, resume, estop or reset.")],
    cart_id: Annotated[str, typer.Option("--cart-id", help="The cart to command.")] = "cart-1",
    reason: Annotated[str, typer.Option(help="Why (recorded with the command).")] = "",
    connect: ConnectOpt = None,
) -> None:
    """Enable, pause, resume, emergency-stop or reset a cart."""
    from services.wire import PB_TO_MODE

    try:
        cmd = ControlCommand(command.strip().lower())
    except ValueError as exc:
        raise typer.BadParameter(f"unknown command {command!r}: enable, pause, resume, estop or reset") from exc
    with _cart_link(connect, cart_id) as link:
        before = link.state
        link.send_control(cmd, reason)
        # The edge publishes its state after every command it handles: wait for the one after ours.
        state = link.wait_for(lambda s: s is not before, 2.0)
        mode = PB_TO_MODE[state.mode].value if state is not None and state.mode in PB_TO_MODE else "unknown"
        typer.echo(f"{cart_id}: {cmd.value} sent; mode {mode}")


@app.command()
def demo(
    seed: Annotated[int, typer.Option(help="Simulator seed.")] = 7,
    step_hz: Annotated[float, typer.Option("--step-hz", help="Decision rate, Hz (the paper runs at 2 Hz).")] = 4.0,
    max_steps: Annotated[int, typer.Option("--max-steps", help="Step budget per stage (the paper: 50).")] = 50,
    out: Annotated[Path, typer.Option(help="Folder for the annotated GIF and the JSON summary.")] = Path(
        "artifacts/demo"
    ),
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False,
) -> None:
    """The closed loop on the simulated phantom: router, server and edge as processes, three ERCP stages."""
    _setup_logging(verbose)
    from services.demo import DemoOptions, format_report, run_demo

    report = run_demo(DemoOptions(seed=seed, step_hz=step_hz, max_steps=max_steps, out=out, quiet=as_json))
    if as_json:
        typer.echo(json.dumps(report, indent=2))
    else:
        typer.echo(format_report(report))
    if not report["ok"]:
        raise typer.Exit(1)


model_app = typer.Typer(help="Model checkpoints: build the tiny test checkpoint.", no_args_is_help=True)
app.add_typer(model_app, name="model")


@model_app.command("init-tiny")
def model_init_tiny(
    out: Annotated[Path, typer.Argument(help="Directory for the tiny Qwen3-VL checkpoint.")],
    adapter: Annotated[Path | None, typer.Option(help="Also write a matching LoRA adapter here.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the random weights.")] = 0,
) -> None:
    """Build, offline, a tiny random Qwen3-VL (a few MB) whose tokenizer and image settings match
    Qwen3-VL-8B's, for tests and laptops: `bilivla serve --backend qwen-vl --model OUT`."""
    from model_server.backends.tiny_qwen import init_tiny

    init_tiny(out, adapter, seed=seed)
    typer.echo(f"tiny Qwen3-VL written to {out}" + (f", LoRA adapter to {adapter}" if adapter else ""))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
