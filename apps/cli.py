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
from dataclasses import dataclass, field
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


@dataclass
class RouterConfig:
    zenoh: cfg.ZenohConfig = field(
        default_factory=lambda: cfg.ZenohConfig(mode="router", listen=["tcp/127.0.0.1:7447"])
    )

    def validate(self) -> None:
        self.zenoh.validate()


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

    conf: RouterConfig = _load(config, RouterConfig, None, **_zenoh_overrides(None, None, listen))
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
    registry: Annotated[str | None, typer.Option(help="Model registry directory (remote model operations).")] = None,
    version: Annotated[str | None, typer.Option(help="Registry version to serve at start: name/version.")] = None,
    set_: SetOpt = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False,
) -> None:
    """Run a model server answering Observations on bilivla/infer/<pool>/<server-id>."""
    _setup_logging(verbose)
    from apps.env import admin_token
    from model_server.backends.base import BackendError
    from model_server.config import ServerConfig
    from model_server.registry import RegistryError
    from model_server.server import ModelServer
    from services.http_bind import HttpBindError
    from services.signing import SigningKeyError
    from services.zenoh_session import ZenohConnectError

    direct = {
        "backend": backend,
        "model": model,
        "adapter": adapter,
        "server_id": server_id,
        "pool": pool,
        "http_port": http_port,
        "registry": registry,
        "version": version,
    }
    conf: ServerConfig = _load(config, ServerConfig, set_, **direct, **_zenoh_overrides(mode, connect))
    conf.admin_token = admin_token(conf.admin_token)
    stop = _stop_event()
    try:
        ModelServer(conf).run(stop)
    except (BackendError, RegistryError, ZenohConnectError, HttpBindError, SigningKeyError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc


@app.command()
def edge(
    config: ConfigOpt = None,
    sim: Annotated[
        bool,
        typer.Option(
            "--sim",
            help="Start the simulated phantom (`bilivla sim`: camera into a frame ring, CANopen drives over "
            "socketcand) as a child process and run on it instead of the devices the cart config names.",
        ),
    ] = False,
    sim_seed: Annotated[int, typer.Option("--sim-seed", help="--sim: the phantom's seed (anatomy, lighting).")] = 0,
    sim_start: Annotated[
        str, typer.Option("--sim-start", help="--sim: the task whose random start pose the drives start at.")
    ] = "entry",
    sim_start_seed: Annotated[
        int | None, typer.Option("--sim-start-seed", help="--sim: seed of that start pose (default: --sim-seed).")
    ] = None,
    sim_difficulty: Annotated[
        str,
        typer.Option(
            "--sim-difficulty", help="--sim: phantom difficulty preset (easy, default, hard; sim.difficulty)."
        ),
    ] = "default",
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
    from apps.edge import EdgeStartError, SimOptions, run_edge
    from edge_agent.config import EdgeConfig

    simulated: SimOptions | None = None
    if sim:
        try:
            simulated = SimOptions(sim_seed, Stage.parse(sim_start), sim_start_seed, sim_difficulty)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--sim-start") from exc
    elif sim_start != "entry" or sim_start_seed is not None or sim_difficulty != "default":
        typer.echo("error: --sim-start, --sim-start-seed and --sim-difficulty need --sim", err=True)
        raise typer.Exit(2)
    direct = {"cart_id": cart_id, "step_hz": step_hz, "decision_deadline_s": deadline, "metrics_port": metrics_port}
    conf: EdgeConfig = _load(config, EdgeConfig, set_, **direct, **_zenoh_overrides(mode, connect))
    stop = _stop_event()
    try:
        run_edge(conf, stop, simulated)
    except EdgeStartError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc


@app.command("sim")
def sim_command(
    cart_id: Annotated[str, typer.Option("--cart-id", help="The cart whose steps the ground truth is for.")] = "cart-1",
    seed: Annotated[int, typer.Option("--seed", help="The phantom's seed (anatomy, lighting).")] = 0,
    start: Annotated[str, typer.Option("--start", help="The task whose random start pose the drives start at.")] = (
        "entry"
    ),
    start_seed: Annotated[
        int | None, typer.Option("--start-seed", help="Seed of that start pose (default: --seed).")
    ] = None,
    difficulty: Annotated[
        str, typer.Option("--difficulty", help="Phantom difficulty preset (easy, default, hard; sim.difficulty).")
    ] = "default",
    ring: Annotated[str, typer.Option("--ring", help="Shared-memory frame ring to render into.")] = "bilivla-sim",
    fps: Annotated[float, typer.Option("--fps", help="Camera rate, frames per second.")] = 30.0,
    width: Annotated[int, typer.Option("--width", help="Frame width, pixels.")] = 640,
    height: Annotated[int, typer.Option("--height", help="Frame height, pixels.")] = 480,
    can_channel: Annotated[str, typer.Option("--can-channel", help="The drives' CAN channel name.")] = "bilivla-cart",
    can_host: Annotated[str, typer.Option("--can-host", help="Address of the socketcand gateway.")] = "127.0.0.1",
    can_port: Annotated[int, typer.Option("--can-port", help="Port of the socketcand gateway.")] = 29536,
    connect: ConnectOpt = None,
    mode: Annotated[str | None, typer.Option(help="Zenoh mode: peer or client.")] = None,
    parent_pid: Annotated[
        int, typer.Option("--parent-pid", help="Stop when this process is gone (set by `bilivla edge --sim`).")
    ] = 0,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False,
) -> None:
    """Run the simulated endoscope: phantom frames into a frame ring, CiA 402 drives behind a socketcand
    gateway, ground truth on Zenoh (`bilivla edge --sim` starts it for you)."""
    _setup_logging(verbose)
    from apps.sim import SimSettings, run_sim
    from edge_agent.frame_ring import FrameRingError
    from services.zenoh_session import ZenohConnectError

    try:
        task = Stage.parse(start)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--start") from exc
    from sim.difficulty import preset

    try:
        preset(difficulty)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--difficulty") from exc
    zconf = cfg.ZenohConfig(mode=mode or ("client" if connect else "peer"), connect=list(connect or []))
    try:
        zconf.validate()
    except cfg.ConfigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    settings = SimSettings(
        cart_id=cart_id, seed=seed, start=task, start_seed=start_seed, difficulty=difficulty, ring=ring, fps=fps,
        width=width, height=height, can_channel=can_channel, gateway_host=can_host, gateway_port=can_port,
        zenoh=zconf, parent_pid=parent_pid,
    )  # fmt: skip
    try:
        run_sim(settings, _stop_event())
    except (FrameRingError, OSError, ZenohConnectError, RuntimeError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc


@app.command()
def capture(
    ring: Annotated[str, typer.Option("--ring", help="Shared-memory frame ring to write (camera.ring of the edge).")],
    device: Annotated[str, typer.Option("--device", help="OpenCV capture device: index or path.")] = "0",
    file: Annotated[Path | None, typer.Option("--file", help="A video file instead of a device (loops).")] = None,
    fps: Annotated[float, typer.Option("--fps", help="Frames per second.")] = 30.0,
    width: Annotated[int, typer.Option("--width", help="Frame width, pixels.")] = 640,
    height: Annotated[int, typer.Option("--height", help="Frame height, pixels.")] = 480,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False,
) -> None:
    """Grab the endoscope's capture device into the frame ring the edge reads (camera.source = "shm")."""
    _setup_logging(verbose)
    from apps.capture import CaptureError, run_capture
    from edge_agent.config import CameraConfig

    source = "file" if file is not None else "opencv"
    config = CameraConfig(source=source, device=device, path=str(file or ""), fps=fps, width=width, height=height)
    try:
        run_capture(config, ring, _stop_event())
    except CaptureError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc


@contextlib.contextmanager
def _cart_link(connect: list[str] | None, cart_id: str) -> Iterator[CartLink]:
    """A link to a live cart over a client session; exits with a clear error when there is none."""
    from apps.env import operator_zenoh
    from services.operator import CartLink
    from services.zenoh_session import ZenohConnectError, open_session

    endpoints = list(connect or ["tcp/127.0.0.1:7447"])
    try:
        session = open_session(operator_zenoh(endpoints))
    except (ZenohConnectError, cfg.ConfigError) as exc:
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
        link.send_control(cmd, reason)
        # The edge also publishes its state periodically: the first state after ours may predate its
        # handling (seen on a loaded host: "enable sent; mode idle" while it was being enabled). Wait for
        # the mode the command leads to; a refused command or a fallback shows as the mode seen at 2 s.
        state = link.wait_for(lambda s: PB_TO_MODE.get(s.mode) is cmd.leads_to, 2.0) or link.state
        mode = PB_TO_MODE[state.mode].value if state is not None and state.mode in PB_TO_MODE else "unknown"
        typer.echo(f"{cart_id}: {cmd.value} sent; mode {mode}")


try:  # the cart's commands; the server image ships without edge_agent/
    from apps.console import console as _console_command
    from apps.record import record_app
    from apps.status import status as _status_command
except ModuleNotFoundError as exc:
    if exc.name != "edge_agent":
        raise
else:
    app.command("console")(_console_command)
    app.command("status")(_status_command)
    app.add_typer(record_app, name="record")
try:  # the edge and server images ship without evaluation/ (and its matplotlib, datasets)
    from evaluation.data_cli import data_app
    from evaluation.report import eval_command
except ModuleNotFoundError as exc:
    if exc.name != "evaluation":
        raise
else:
    app.command("eval")(eval_command)
    app.add_typer(data_app, name="data")
try:  # training needs the evaluation package too; the images ship neither
    from training.cli import train_app_vla
    from training.il import train_app
except ModuleNotFoundError as exc:
    if exc.name not in ("training", "evaluation"):
        raise
else:
    train_app.registered_commands.extend(train_app_vla.registered_commands)  # bilivla train il | sft | grpo
    app.add_typer(train_app, name="train")


@app.command()
def demo(
    seed: Annotated[int, typer.Option(help="Simulator seed.")] = 7,
    difficulty: Annotated[
        str, typer.Option(help="Phantom difficulty preset (easy, default, hard): the reference succeeds on easy.")
    ] = "easy",
    step_hz: Annotated[float, typer.Option("--step-hz", help="Decision rate, Hz (the paper runs at 2 Hz).")] = 4.0,
    max_steps: Annotated[int, typer.Option("--max-steps", help="Step budget per stage (the paper: 50).")] = 50,
    out: Annotated[Path, typer.Option(help="Folder for the annotated GIF and the JSON summary.")] = Path(
        "artifacts/demo"
    ),
    router_port: Annotated[
        int, typer.Option("--router-port", help="Router port on 127.0.0.1 (0: a free one; refused if taken).")
    ] = 0,
    http_port: Annotated[int, typer.Option("--http-port", help="Model server's HTTP API port (0: off).")] = 0,
    cart_id: Annotated[str, typer.Option("--cart-id", help="The simulated cart's id.")] = "demo-cart",
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False,
) -> None:
    """The closed loop on the simulated phantom: router, server and edge as processes, three ERCP stages."""
    _setup_logging(verbose)
    from apps.demo import DemoOptions, format_report, run_demo
    from sim.difficulty import preset

    try:
        preset(difficulty)
        options = DemoOptions(
            seed=seed,
            step_hz=step_hz,
            max_steps=max_steps,
            out=out,
            quiet=as_json,
            difficulty=difficulty,
            router_port=router_port,
            http_port=http_port,
            cart_id=cart_id,
        )
        report = run_demo(options)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    if as_json:
        typer.echo(json.dumps(report, indent=2))
    else:
        typer.echo(format_report(report))
    if not report["ok"]:
        raise typer.Exit(1)


model_app = typer.Typer(
    help="Model versions: pack into a registry, and list / load / activate / rollback / unload / shadow them "
    "on a running server over Zenoh; init-tiny builds the tiny test checkpoint.",
    no_args_is_help=True,
)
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


@model_app.command("pack")
def model_pack(
    name: Annotated[str, typer.Option(help="Model name, e.g. bilivla.")],
    version: Annotated[str, typer.Option(help="Version, e.g. 1.2.")],
    # Not required: a reference version has no files (`--backend reference`).
    src: Annotated[
        Path | None, typer.Argument(help="Checkpoint or LoRA adapter directory (none for reference).")
    ] = None,
    registry: Annotated[Path, typer.Option(help="Registry root directory.")] = Path("models"),
    backend: Annotated[str, typer.Option(help="qwen-vl or reference.")] = "qwen-vl",
    base: Annotated[Path | None, typer.Option(help="Base checkpoint of an adapter (stays where it is).")] = None,
    notes: Annotated[str, typer.Option(help="Free text: data, training run, who.")] = "",
    miou: Annotated[float | None, typer.Option(help="Evaluation mIoU in [0, 1].")] = None,
    pr: Annotated[float | None, typer.Option(help="Evaluation PR in [0, 1].")] = None,
    sr: Annotated[float | None, typer.Option(help="Evaluation SR in [0, 1].")] = None,
) -> None:
    """Pack a checkpoint or adapter into the registry with a manifest of every file's sha256."""
    from model_server.registry import RegistryError, pack

    figures = {k: v for k, v in {"miou": miou, "pr": pr, "sr": sr}.items() if v is not None}
    try:
        manifest = pack(
            src, registry, name, version, backend=backend, base=base, notes=notes, evaluation=figures or None
        )
    except RegistryError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    typer.echo(
        f"packed {manifest.ref} into {registry / name / version}: {len(manifest.files)} files, "
        f"digest {manifest.digest[:12]}"
    )


def _format_status(status: Any) -> str:
    """ModelStatus as the tables an operator reads."""
    from protos import pb

    def ref(r: Any) -> str:
        return f"{r.name}/{r.version}" if r.name else "-"

    lines = [
        f"server {status.server_id}: active {ref(status.active)} ({status.active.digest[:12]}), "
        f"previous {ref(status.previous)}, shadow {ref(status.shadow)}"
    ]
    if status.active.name:
        lines.append(f'a cart pins it with accept_models = ["{ref(status.active)}@{status.active.digest}"]')
    if status.message:
        lines.append(status.message)
    header = f"{'VERSION':<28} {'STATE':<10} {'BACKEND':<10} {'CREATED':<21} {'LOAD s':>6}"
    header += f" {'mIoU':>5} {'PR':>5} {'SR':>5}  NOTES"
    lines += ["", header]
    for v in status.versions:
        state = pb.VersionState.Name(v.state).removeprefix("VERSION_STATE_").lower() + ("*" if v.previous else "")
        figures = f"{v.miou:>5.2f} {v.pr:>5.2f} {v.sr:>5.2f}" if v.has_evaluation else f"{'-':>5} {'-':>5} {'-':>5}"
        load = f"{v.load_s:>6.2f}" if v.load_s else f"{'-':>6}"
        lines.append(f"{ref(v.ref):<28} {state:<10} {v.backend:<10} {v.created[:19]:<21} {load} {figures}  {v.notes}")
    lines.append("(* the rollback target)")
    report = status.shadow_report
    if report.shadow.name:
        rate = lambda n: f"{100 * n / report.compared:.1f}%" if report.compared else "-"  # noqa: E731
        lines += [
            "",
            f"shadow {ref(report.shadow)}: {report.compared} compared, action agreement {rate(report.agreed)}, "
            f"target agreement {rate(report.target_agreed)}, mean IoU {report.mean_iou:.3f}, "
            f"{report.shadow_failures} shadow failures",
        ]
        for pair in sorted(report.confusion, key=lambda p: -p.count)[:10]:
            active = pb.Action.Name(pair.active).removeprefix("ACTION_").lower()
            shadow = pb.Action.Name(pair.shadow).removeprefix("ACTION_").lower()
            lines.append(f"  active {active:<12} shadow {shadow:<12} {pair.count}")
    lines += [f"problem: {p}" for p in status.problems]
    return "\n".join(lines)


ServerOpt = Annotated[str, typer.Option("--server", help="The model server's id.")]
ForceOpt = Annotated[bool, typer.Option("--force", help="Even while a cart is autonomous.")]
TimeoutOpt = Annotated[float, typer.Option("--timeout", help="Seconds to wait for the server (a load may be slow).")]


def _model_op(op: Any, server: str, connect: list[str] | None, timeout: float, **fields: Any) -> None:
    import getpass
    import socket

    from apps.env import operator_zenoh
    from model_server.admin import send_command
    from protos import pb
    from services.zenoh_session import ZenohConnectError, open_session

    command = pb.ModelCommand(op=op, requested_by=f"{getpass.getuser()}@{socket.gethostname()}", **fields)
    try:
        session = open_session(operator_zenoh(connect))
    except (ZenohConnectError, cfg.ConfigError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    try:
        status = send_command(session, server, command, timeout)
    except (TimeoutError, RuntimeError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    finally:
        session.close()
    if not status.ok:
        typer.echo(f"refused: {status.error}", err=True)
        raise typer.Exit(1)
    typer.echo(_format_status(status))


@model_app.command("list")
def model_list(server: ServerOpt = "server-1", connect: ConnectOpt = None, timeout: TimeoutOpt = 10.0) -> None:
    """Every version in the server's registry and its state there."""
    from protos import pb

    _model_op(pb.MODEL_OP_LIST, server, connect, timeout)


@model_app.command("status")
def model_status(server: ServerOpt = "server-1", connect: ConnectOpt = None, timeout: TimeoutOpt = 10.0) -> None:
    """Active, previous and shadow version, and how the shadow compares."""
    from protos import pb

    _model_op(pb.MODEL_OP_STATUS, server, connect, timeout)


@model_app.command("load")
def model_load(
    version: Annotated[str, typer.Argument(help="name/version in the registry.")],
    server: ServerOpt = "server-1",
    warm_up: Annotated[int, typer.Option("--warm-up", help="Warm-up decisions (0: the server's default).")] = 0,
    connect: ConnectOpt = None,
    timeout: TimeoutOpt = 600.0,
) -> None:
    """Verify, load beside the active version and warm up (does not activate)."""
    from protos import pb

    _model_op(pb.MODEL_OP_LOAD, server, connect, timeout, version=version, warm_up=warm_up)


@model_app.command("activate")
def model_activate(
    version: Annotated[str, typer.Argument(help="A loaded version.")],
    server: ServerOpt = "server-1",
    force: ForceOpt = False,
    connect: ConnectOpt = None,
    timeout: TimeoutOpt = 10.0,
) -> None:
    """Serve a loaded version from the next batch on (the current one becomes the rollback target)."""
    from protos import pb

    _model_op(pb.MODEL_OP_ACTIVATE, server, connect, timeout, version=version, force=force)


@model_app.command("rollback")
def model_rollback(
    server: ServerOpt = "server-1", force: ForceOpt = False, connect: ConnectOpt = None, timeout: TimeoutOpt = 10.0
) -> None:
    """Serve the previous version again."""
    from protos import pb

    _model_op(pb.MODEL_OP_ROLLBACK, server, connect, timeout, force=force)


@model_app.command("unload")
def model_unload(
    version: Annotated[str, typer.Argument(help="A loaded, inactive version.")],
    server: ServerOpt = "server-1",
    force: Annotated[bool, typer.Option("--force", help="Even the rollback target.")] = False,
    connect: ConnectOpt = None,
    timeout: TimeoutOpt = 60.0,
) -> None:
    """Free a loaded version's memory."""
    from protos import pb

    _model_op(pb.MODEL_OP_UNLOAD, server, connect, timeout, version=version, force=force)


@model_app.command("shadow")
def model_shadow(
    version: Annotated[str, typer.Argument(help="A loaded version ('-' with --stop).")] = "-",
    server: ServerOpt = "server-1",
    stop: Annotated[bool, typer.Option("--stop", help="Stop shadowing.")] = False,
    connect: ConnectOpt = None,
    timeout: TimeoutOpt = 10.0,
) -> None:
    """Run a loaded version on the live requests and compare; its decisions never reach a cart."""
    from protos import pb

    if not stop and version == "-":
        typer.echo("error: name the version to shadow, or --stop", err=True)
        raise typer.Exit(2)
    _model_op(pb.MODEL_OP_SHADOW, server, connect, timeout, version="" if stop else version, stop=stop)


certs_app = typer.Typer(help="Certificates of the deployment's Zenoh network (mTLS + access control).")
app.add_typer(certs_app, name="certs")


@certs_app.command("init")
def certs_init(
    directory: Annotated[Path, typer.Argument(help="Where to write the CA and the certificates.")] = Path(
        "deploy/certs"
    ),
    identity: Annotated[
        list[str] | None,
        typer.Option(
            "--identity",
            help="role:name[@host,…] (roles: edge, server, operator, admin, router); default: the example "
            "deployment's identities, which deploy/zenoh/*.json5 name.",
        ),
    ] = None,
    router_config: Annotated[
        list[Path] | None,
        typer.Option(
            "--router-config",
            help="A zenohd config whose access control to rewrite for every identity issued in DIRECTORY "
            "(default: DIRECTORY/../zenoh/{cart,gpu}-router.json5 where they exist).",
        ),
    ] = None,
) -> None:
    """Create a CA (once), a certificate per identity (common name role-id), each server's decision
    signing key, server-keys.toml for the carts, and the routers' access control for all of them."""
    from apps.certs import DEFAULT_IDENTITIES, CertError, init_certs, parse_identity, update_router_configs

    try:
        written = init_certs(directory, [parse_identity(i) for i in identity or DEFAULT_IDENTITIES])
    except CertError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    for path in written:
        typer.echo(f"wrote {path} and its key")
    typer.echo(f"CA: {directory / 'ca.pem'} (keep {directory / 'ca-key.pem'} offline)")
    typer.echo(f"server decision keys: {directory / 'server-keys.toml'} (a cart's trust.server_keys_file)")
    siblings = [directory.parent / "zenoh" / f"{name}-router.json5" for name in ("cart", "gpu")]
    configs = router_config if router_config is not None else [p for p in siblings if p.is_file()]
    for path in update_router_configs(directory, configs):
        typer.echo(f"access control of every identity in {directory} written to {path}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
