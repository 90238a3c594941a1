"""``bilivla demo``: the whole system on one machine, driven like an operator would drive it.

A Zenoh router, the model server (reference backend) and the edge agent on the simulated phantom
(the ``easy`` difficulty by default, on which the reference backend succeeds: sim.difficulty) start as
separate processes on loopback, on a free router port unless one is given (so demos and evaluations
can run side by side). The demo then acts as the operator: it instructs entry
navigation, enables autonomy, and moves on to lumen traversal and calculus localisation as each stage
succeeds (judged on the simulator's ground truth, the paper's criteria) or runs out of steps. It
prints a summary per stage and writes an annotated GIF with the paper's Fig. 5 overlays.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from protos import pb
from services import keys
from services.config import ZenohConfig
from services.domain import ControlCommand, Stage
from services.operator import CartLink
from services.processes import ProcessGroup, port_or_free, wait_port
from services.signing import throwaway_keys
from services.stats import percentile
from services.wire import (
    PB_TO_ACTION,
    PB_TO_MODE,
    PB_TO_REASON,
    PB_TO_STAGE,
    STAGE_TO_PB,
    PreviewTag,
    box_from_pb,
    is_model_step,
)
from services.zenoh_session import open_session
from sim.success import stage_succeeded

log = logging.getLogger("bilivla.demo")

STAGES = (Stage.ENTRY_NAVIGATION, Stage.LUMEN_TRAVERSAL, Stage.CALCULUS_LOCALISATION)
CART = "demo-cart"
SERVER = "demo-server"


@dataclass
class DemoOptions:
    seed: int = 7
    step_hz: float = 4.0
    max_steps: int = 50
    out: Path = Path("artifacts/demo")
    quiet: bool = False
    gif: bool = True
    # Phantom difficulty preset (sim.difficulty); the reference backend succeeds on "easy".
    difficulty: str = "easy"
    # Router port on 127.0.0.1 (0: a free one) and the model server's HTTP port (0: off).
    router_port: int = 0
    http_port: int = 0
    cart_id: str = CART
    # Extra arguments for the edge process (tests use this to inject faults).
    edge_args: list[str] = field(default_factory=list)


# Each configuration SDO of the simulated drives gets 1 s, not a cart's 0.3 s: the drives run in the
# simulator's own process (`bilivla sim`), but on two cores shared with the router, the server, the
# simulator's renderer and (in CI) the test runner. The heartbeat is the cart's own default (100 ms,
# docs/deploy.md): the edge process runs every thread at a real-time priority (services/realtime.py).
# bench/edge_soak.py measures a cart's defaults.
SIM_CAN_ARGS = ["--set", "can.sdo_timeout_s=1.0"]
# Frames may be 0.5 s old instead of a cart's 0.2 s: the simulator's renderer (10-14 ms a frame on an idle
# core) is a process competing for those two cores too, and at load 9 a frame took 95 ms at p50 and the
# demo's entry stage latched "camera stale: newest frame is 219 ms old" after 4 steps at 5 Hz (as
# tests/sim_harness.py and test_sim_process.py allow 0.5 s).
SIM_CAMERA_ARGS = ["--set", "camera.max_frame_age_s=0.5"]


class _Watcher:
    """Collects ExecutedDecisions, ground truth and preview frames from the running cart."""

    def __init__(self, session: zenoh.Session, cart_id: str = CART) -> None:
        self.lock = threading.Condition()
        self.executed: list[pb.ExecutedDecision] = []
        self.truth: dict[int, pb.SimTruth] = {}
        self.latest_truth: pb.SimTruth | None = None
        self.frames: dict[int, bytes] = {}
        self._subs = [
            session.declare_subscriber(keys.executed(cart_id), self._on_executed),
            session.declare_subscriber(keys.sim_truth(cart_id), self._on_truth),
            session.declare_subscriber(keys.camera(cart_id), self._on_frame),
        ]

    def _on_executed(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.executed.append(pb.ExecutedDecision.FromString(sample.payload.to_bytes()))
            self.lock.notify_all()

    def _on_truth(self, sample: zenoh.Sample) -> None:
        truth = pb.SimTruth.FromString(sample.payload.to_bytes())
        with self.lock:
            self.truth[truth.seq] = truth
            self.latest_truth = truth
            self.lock.notify_all()

    def _on_frame(self, sample: zenoh.Sample) -> None:
        tag = PreviewTag.parse(sample.attachment.to_bytes() if sample.attachment is not None else None)
        if tag is None or tag.seq is None:
            return  # a live preview frame: no step was decided on it
        with self.lock:
            self.frames[tag.seq] = sample.payload.to_bytes()

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def _round(value: float | None) -> float | None:
    return None if value is None else round(value, 2)


def _stage_summary(stage: Stage, executed: list[pb.ExecutedDecision], success: bool, fault: str) -> dict[str, Any]:
    steps = [e for e in executed if is_model_step(e)]
    latencies = [e.decision_latency_s * 1000 for e in steps if e.HasField("decision")]
    fallbacks = Counter(PB_TO_REASON[e.reason].value for e in executed if e.reason in PB_TO_REASON)
    actions = Counter(PB_TO_ACTION[e.executed_action].value for e in executed if e.executed_action in PB_TO_ACTION)
    return {
        "stage": stage.value,
        "title": stage.label,
        "success": success,
        "steps": len(steps),
        "latency_ms_p50": _round(percentile(latencies, 50)),
        "latency_ms_p99": _round(percentile(latencies, 99)),
        "fallbacks": dict(fallbacks),
        "actions": dict(actions),
        "fault": fault,
    }


def run_demo(options: DemoOptions) -> dict[str, Any]:
    """Run the three stages; returns the summary (``ok`` is True when every stage succeeded)."""
    options.out.mkdir(parents=True, exist_ok=True)
    router_port = port_or_free(options.router_port, "router")
    endpoint = f"tcp/127.0.0.1:{router_port}"
    deadline = min(0.25, 0.6 / options.step_hz)
    report: dict[str, Any] = {
        "seed": options.seed,
        "difficulty": options.difficulty,
        "step_hz": options.step_hz,
        "deadline_s": deadline,
        "backend": "reference (classical baseline, not BiliVLA)",
        "router": endpoint,
        "stages": [],
    }
    # The product path with throwaway keys: the server signs every decision and the edge verifies them.
    server_keys = throwaway_keys(options.out / "keys", [SERVER])
    signing_key = options.out / "keys" / f"server-{SERVER}-decision-key.pem"
    with ProcessGroup(options.out / "logs") as procs:
        router = procs.start("router", ["router", "--listen", endpoint])
        wait_port(router_port, 15.0, router)
        serve = ["serve", "--connect", endpoint, "--server-id", SERVER, "--set", f"signing_key={signing_key}"]
        procs.start("server", [*serve, "--http-port", str(options.http_port)] if options.http_port else serve)
        procs.start(
            "edge",
            [
                "edge",
                "--sim",
                "--sim-seed",
                str(options.seed),
                "--sim-difficulty",
                options.difficulty,
                "--cart-id",
                options.cart_id,
                "--connect",
                endpoint,
                "--step-hz",
                str(options.step_hz),
                "--deadline",
                str(deadline),
                "--metrics-port",
                "0",
                "--set",
                f"recorder.directory={options.out / 'recordings'}",  # the flight recorder's MCAP files
                "--set",
                f"trust.server_keys_file={server_keys}",
                *SIM_CAN_ARGS,
                *SIM_CAMERA_ARGS,
                *options.edge_args,
            ],
        )
        session = open_session(ZenohConfig(mode="client", connect=[endpoint]))
        try:
            _operate(session, options, report)
        finally:
            session.close()
    report["ok"] = bool(report["stages"]) and all(s["success"] for s in report["stages"])
    (options.out / "summary.json").write_text(json.dumps(report, indent=2))
    return report


def _say(options: DemoOptions, text: str) -> None:
    if not options.quiet:
        print(text, flush=True)


def _operate(session: zenoh.Session, options: DemoOptions, report: dict[str, Any]) -> None:
    link = CartLink(session, options.cart_id, operator_id="demo")
    watcher = _Watcher(session, options.cart_id)
    servers: set[str] = set()
    alive = session.liveliness().declare_subscriber(
        keys.ALIVE_SERVERS,
        lambda s: servers.add(str(s.key_expr)) if s.kind == zenoh.SampleKind.PUT else None,
        history=True,
    )
    try:
        if not link.wait_alive(60.0):
            raise RuntimeError("the edge agent did not come up: see artifacts/demo/logs/edge.log")
        end = time.monotonic() + 60.0
        while not servers and time.monotonic() < end:
            time.sleep(0.05)
        if not servers:
            raise RuntimeError("the model server did not come up: see artifacts/demo/logs/server.log")
        _say(options, f"cart {options.cart_id} and server {', '.join(keys.last_segment(s) for s in servers)} are up")
        enabled = False
        for stage in STAGES:
            link.send_stage(stage)
            wanted = STAGE_TO_PB[stage]
            if link.wait_for(lambda s: s.stage == wanted, 10.0) is None:  # noqa: B023 - used at once
                raise RuntimeError(f"the edge did not confirm stage {stage.label}")
            with watcher.lock:
                first = len(watcher.executed)
                watcher.latest_truth = None
            if not enabled:
                link.send_control(ControlCommand.ENABLE, "demo start")
                enabled = True
            _say(options, f"stage: {stage.label} …")
            success, fault = _run_stage(link, watcher, stage, options)
            with watcher.lock:
                executed = [e for e in watcher.executed[first:] if PB_TO_STAGE.get(e.stage) is stage]
            summary = _stage_summary(stage, executed, success, fault)
            report["stages"].append(summary)
            _say(
                options,
                f"  {'success' if success else 'FAILED'} after {summary['steps']} steps"
                + (f" (fault: {fault})" if fault else ""),
            )
            if fault:
                # The operator acknowledges the fault and re-enables for the next stage.
                link.send_control(ControlCommand.RESET, "demo: acknowledged")
                link.wait_for(lambda s: PB_TO_MODE.get(s.mode) is not None and s.mode == pb.MODE_IDLE, 5.0)
                link.send_control(ControlCommand.ENABLE, "demo: next stage")
            if not success:
                break
        link.send_control(ControlCommand.PAUSE, "demo finished")
        link.wait_for(lambda s: s.mode == pb.MODE_PAUSED, 5.0)
        if options.gif:
            with watcher.lock:
                executed_all = list(watcher.executed)
                frames = dict(watcher.frames)
            path = options.out / "demo.gif"
            count = write_gif(path, executed_all, frames)
            report["gif"] = str(path)
            report["gif_frames"] = count
    finally:
        alive.undeclare()
        watcher.close()
        link.close()


def _run_stage(link: CartLink, watcher: _Watcher, stage: Stage, options: DemoOptions) -> tuple[bool, str]:
    """Wait for the stage's success, a fault, or the step budget; returns (success, fault text)."""
    step_timeout = 4.0 / options.step_hz + 2.0
    with watcher.lock:
        start = len(watcher.executed)
    last_progress = time.monotonic()
    seen = start
    while True:
        with watcher.lock:
            truth = watcher.latest_truth
            steps = sum(1 for e in watcher.executed[start:] if is_model_step(e))
            if len(watcher.executed) != seen:
                seen = len(watcher.executed)
                last_progress = time.monotonic()
            last = watcher.executed[-1].executed_action if len(watcher.executed) > start else pb.ACTION_UNSPECIFIED
            if truth is not None and stage_succeeded(stage, truth, last):
                return True, ""
            state = link.state
            if state is not None and state.mode == pb.MODE_FAULT:
                return False, state.fault or "fault"
            if steps >= options.max_steps:
                return False, ""
            if time.monotonic() - last_progress > step_timeout * 5:
                return False, "no steps executed: is the edge running?"
            watcher.lock.wait(0.1)


def write_gif(path: Path, executed: list[pb.ExecutedDecision], frames: dict[int, bytes], width: int = 320) -> int:
    """Annotated GIF of the model steps (Fig. 5 overlays); returns the number of frames written."""
    import cv2
    import imageio.v3 as iio

    from apps.overlay import draw_decision
    from services.codec import decode_jpeg

    images = []
    for e in executed:
        jpeg = frames.get(e.seq)
        if jpeg is None or not is_model_step(e):
            continue
        image = decode_jpeg(jpeg)
        decision = e.decision if e.HasField("decision") else None
        box = box_from_pb(decision.bbox) if decision is not None else None
        category = pb.Target.Name(decision.target).removeprefix("TARGET_").lower() if decision is not None else ""
        action = PB_TO_ACTION.get(e.executed_action)
        stage = PB_TO_STAGE.get(e.stage)
        caption = f"{stage.label if stage else ''} #{e.seq}"
        annotated = draw_decision(image, box, category, action, PB_TO_REASON.get(e.reason), caption)
        small = cv2.resize(annotated, (width, width * 3 // 4), interpolation=cv2.INTER_AREA)
        images.append(cv2.cvtColor(small, cv2.COLOR_BGR2RGB))
    if images:
        iio.imwrite(path, images, duration=250, loop=0)
    return len(images)


def format_report(report: dict[str, Any]) -> str:
    lines = [
        f"BiliVLA demo on the simulated phantom (seed {report['seed']}, {report.get('difficulty', 'easy')} "
        f"difficulty, {report['step_hz']} Hz, "
        f"deadline {report['deadline_s'] * 1000:.0f} ms, backend {report['backend']})",
        "",
    ]
    header = f"{'stage':<24}{'result':<9}{'steps':>6}{'p50 ms':>9}{'p99 ms':>9}  fallbacks"
    lines += [header, "-" * len(header)]
    for s in report["stages"]:
        fallbacks = ", ".join(f"{k} {v}" for k, v in sorted(s["fallbacks"].items())) or "none"
        p50 = "-" if s["latency_ms_p50"] is None else f"{s['latency_ms_p50']:.1f}"
        p99 = "-" if s["latency_ms_p99"] is None else f"{s['latency_ms_p99']:.1f}"
        lines.append(
            f"{s['title']:<24}{'success' if s['success'] else 'failed':<9}{s['steps']:>6}{p50:>9}{p99:>9}  {fallbacks}"
        )
    lines.append("")
    if "gif" in report:
        lines.append(f"annotated run: {report['gif']} ({report['gif_frames']} frames)")
    lines.append("all stages succeeded" if report.get("ok") else "NOT all stages succeeded")
    return "\n".join(lines)
