"""``bilivla status``: a cart's state as a live table in the terminal, over Zenoh (read-only).

Shows what the web console shows, from the same ``CartWatch``: edge link (EDGE LOST when the
liveliness token is gone or EdgeState stops), mode, stage, model, server liveness, decision latency
(sparkline, p50/p99), fallbacks by reason, and the motor angles against their limits. It declares
subscribers only, so watching a cart can never move it. ``--once`` prints one table and exits 0
when the edge is seen, 1 when it is lost (for scripts and checks).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Group
from rich.table import Table
from rich.text import Text

SPARK = "▁▂▃▄▅▆▇█"


def sparkline(values: list[float], top: float | None = None, width: int = 40) -> str:
    """Unicode sparkline of the last ``width`` values, scaled to ``top`` (default: their maximum)."""
    values = values[-width:]
    if not values:
        return ""
    top = top if top and top > 0 else max(values) or 1.0
    return "".join(SPARK[min(len(SPARK) - 1, max(0, int(v / top * (len(SPARK) - 1) + 0.5)))] for v in values)


def limit_bar(value: float, lo: float, hi: float, width: int = 16) -> str:
    """``[----|----]`` with ``|`` where ``value`` sits between the limits (``!`` at or past one)."""
    if hi <= lo:
        return "?"
    pos = (value - lo) / (hi - lo)
    cells = ["-"] * width
    cells[min(width - 1, max(0, round(pos * (width - 1))))] = "!" if pos <= 0 or pos >= 1 else "|"
    return "[" + "".join(cells) + "]"


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f} ms"


def render(snap: dict[str, Any]) -> Group:
    """The snapshot of ``CartWatch.snapshot()`` as rich renderables."""
    edge, state = snap["edge"], snap["state"]
    head = Table.grid(padding=(0, 2))
    head.add_column(style="bold")
    head.add_column()
    if edge["lost"]:
        link = Text(f"EDGE LOST: {edge['reason']}", style="bold white on red")
    else:
        link = Text(f"edge ok (EdgeState {edge['state_age_s']:.2f} s ago)", style="green")
    head.add_row("cart", f"{snap['cart_id']}")
    head.add_row("link", link)
    if state is None:
        head.add_row("mode", "-")
        return Group(head)
    mode = state["mode"].upper() + (" (last known)" if edge["lost"] else "")
    mode_style = {"AUTONOMOUS": "bold green", "PAUSED": "bold yellow", "FALLBACK": "bold dark_orange"}.get(
        state["mode"].upper(), "bold white on red" if state["mode"] in ("fault", "estop") else "bold"
    )
    head.add_row("mode", Text(mode, style=mode_style))
    head.add_row("stage", state["stage_label"] or "none")
    if state["fault"]:
        head.add_row("fault", Text(state["fault"], style="red"))
    model = state["model"]
    head.add_row(
        "model", f"{model['name']} {model['version']} ({model['digest'][:12]})" if model else "- (no decision yet)"
    )
    servers = ", ".join(snap["servers"]) or "none"
    head.add_row("server", ("edge sees one" if state["server_alive"] else "EDGE SEES NONE") + f"; on Zenoh: {servers}")
    lat = snap["latency"]
    deadline = f", deadline {lat['deadline_ms']:.0f} ms" if lat["deadline_ms"] else ""
    head.add_row(
        "latency",
        f"p50 {_ms(lat['p50_ms'])}  p99 {_ms(lat['p99_ms'])}  ({lat['n']} steps{deadline})  "
        + sparkline(lat["samples_ms"], lat["deadline_ms"]),
    )
    step = snap["step"]
    if step is not None:
        decision = step["decision"]
        asked = f"{decision['target']} {decision['action']}" if decision else "no valid decision"
        reason = f"  SUPERVISOR: {step['reason'].replace('_', ' ')}" if step["reason"] else ""
        head.add_row("last step", f"#{step['seq']} {asked} → executed {step['executed_action'] or 'hold'}{reason}")

    fallbacks = Table(title=f"fallbacks, last {snap['watching_s']:.0f} s", title_justify="left", min_width=30)
    fallbacks.add_column("reason")
    fallbacks.add_column("count", justify="right")
    for reason, count in sorted(snap["fallbacks"].items(), key=lambda kv: -kv[1]):
        fallbacks.add_row(reason.replace("_", " "), str(count))
    if not snap["fallbacks"]:
        fallbacks.add_row("none", "")

    drives = state.get("drives") or []
    if drives:
        head.add_row("drives", _drives_line(drives))
    joints = Table(title="motor angles (rad)", title_justify="left")
    for column in ("joint", "set-point", "actual", "limits", ""):
        joints.add_column(column, justify="right" if column in ("set-point", "actual") else "left")
    actual = state["actual"]  # None: not fresh, unknown
    for key, label in (("theta_x", "bend X"), ("theta_y", "bend Y"), ("theta_z", "insertion")):
        lo, hi = snap["limits"][key]
        joints.add_row(
            label,
            f"{state['setpoint'][key]:+.3f}",
            f"{actual[key]:+.3f}" if actual is not None else Text("unknown", style="bold red"),
            f"[{lo:+.2f}, {hi:+.2f}]",
            limit_bar(actual[key] if actual is not None else state["setpoint"][key], lo, hi),
        )
    return Group(head, fallbacks, joints)


def _drives_line(drives: list[dict[str, Any]]) -> Text:
    """One word per drive: its CiA 402 state, red unless OPERATION ENABLED, "unknown" when not fresh."""
    line = Text()
    for i, drive in enumerate(drives):
        state = drive["state"] or "unknown"
        if not drive["position_known"]:
            state += ", position unknown"
        line.append(("  " if i else "") + f"{drive['node_id']}: ")
        line.append(state, style="green" if state == "OPERATION ENABLED" else "bold red")
    return line


def status(
    cart_id: Annotated[str, typer.Option("--cart-id", help="The cart to watch.")] = "cart-1",
    connect: Annotated[
        list[str] | None, typer.Option("--connect", help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447.")
    ] = None,
    cart_config: Annotated[
        Path | None, typer.Option("--cart-config", help="The cart's TOML (joint limits and deadline shown).")
    ] = None,
    once: Annotated[bool, typer.Option("--once", help="Print one table and exit (1 if the edge is lost).")] = False,
    wait: Annotated[float, typer.Option("--wait", help="--once: seconds to wait for the first EdgeState.")] = 3.0,
    state_timeout: Annotated[
        float, typer.Option("--state-timeout", help="Seconds without EdgeState before EDGE LOST.")
    ] = 1.0,
    refresh_hz: Annotated[float, typer.Option("--refresh-hz", help="Table refreshes per second.")] = 4.0,
) -> None:
    """A live table of a cart over Zenoh: mode, stage, model, server, latency, fallbacks, motor angles."""
    from rich.console import Console
    from rich.live import Live

    from apps.cart_watch import CartWatch
    from apps.env import operator_zenoh
    from edge_agent.config import EdgeConfig, KinematicsConfig
    from services.config import ConfigError, load
    from services.zenoh_session import ZenohConnectError, open_session

    try:
        edge = load(cart_config, EdgeConfig) if cart_config is not None else None
    except ConfigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    try:
        session = open_session(operator_zenoh(connect))
    except (ZenohConnectError, ConfigError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    try:
        watch = CartWatch(
            session,
            cart_id,
            edge.kinematics if edge else KinematicsConfig(),
            state_timeout_s=state_timeout,
            decision_deadline_s=edge.decision_deadline_s if edge else None,
            camera=False,
        )
        try:
            terminal = Console()
            if once:
                end = time.monotonic() + wait
                while watch.link().lost and time.monotonic() < end:
                    time.sleep(0.05)
                snap = watch.snapshot()
                terminal.print(render(snap))
                if snap["edge"]["lost"]:
                    raise typer.Exit(1)
                return
            with Live(render(watch.snapshot()), console=terminal, refresh_per_second=refresh_hz) as live:
                try:
                    while True:
                        time.sleep(1.0 / refresh_hz)
                        live.update(render(watch.snapshot()))
                except KeyboardInterrupt:
                    pass
        finally:
            watch.close()
    finally:
        session.close()


if __name__ == "__main__":
    # `python -m apps.status` works before (and besides) the `bilivla status` registration.
    _app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    _app.command()(status)
    _app()
