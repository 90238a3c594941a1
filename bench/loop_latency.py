"""Loop latency benchmark (``make bench``): the edge-added overhead and the safety reaction times.

Measured side by side in one run, on loopback, for 640×480 frames:

1. edge-added overhead per step — JPEG encode + request/reply transport + decision validation + CAN
   send — over our Zenoh querier (both sessions clients of one router; the deployment's layout, a
   router on each side; peer to peer) and over websockets + msgpack (openpi's policy-server
   transport), with a server that answers at once (so the server's compute is not in the number);
   ``bench/request_paths.py`` compares the request path's options with the server in its own process;
2. wall contact → backward set-point accepted by the simulated drive (target ≤ 33 ms, one frame);
3. deadline miss → fallback set-point accepted by the simulated drive, after the deadline (≤ 5 ms);
   rows 2 and 3 with the edge agent in a process of its own, on a cart's interfaces (CAN over socketcand,
   the camera from a frame ring, Zenoh through a router), and the drives, the camera, the router and the
   scripted server in this one (``bench.reaction_rig``);
4. when the wait on a silent server ends: the edge's own clock against Zenoh's timer, side by side, in a
   process run as the edge process runs (``as_the_edge_runs``; client side only).

The overhead runs ``--runs`` times (5 by default); the Zenoh/websocket ratios at p50 and p99 are reported
as their median over the runs with the spread, and the table shows the median run. Prints a table and
writes JSON (``--out``), with the 1-minute load average before and after.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import platform
import statistics
import sys
import time
import uuid
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# The edge processes this bench spawns run this module's top level again: nothing of sim/ or tests/ is
# imported here (bench_overhead imports its own).

from bench.reaction_rig import EdgeProcess, EdgeWorld, StepRow  # noqa: E402
from bench.stats import summary_ms, write_json  # noqa: E402
from edge_agent.config import CanConfig, EdgeConfig  # noqa: E402
from edge_agent.motors import CanopenMotorBus  # noqa: E402
from protos import pb  # noqa: E402
from services.codec import encode_jpeg  # noqa: E402
from services.domain import Joints  # noqa: E402


def endoscope_like_frame(seed: int = 0) -> np.ndarray:
    """A phantom frame when the simulator is importable, else a smooth synthetic one."""
    try:
        from services.domain import Stage
        from sim.phantom import Phantom

        phantom = Phantom(seed)
        return phantom.render(phantom.start_joints(Stage.ENTRY_NAVIGATION, np.random.default_rng(seed)))
    except ImportError:
        import cv2

        rng = np.random.default_rng(seed)
        small = (rng.random((60, 80, 3)) * 255).astype(np.uint8)
        return cv2.resize(cv2.GaussianBlur(small, (7, 7), 2), (640, 480))


def bench_overhead(count: int, block: int = 25) -> dict[str, Any]:
    """Each transport runs blocks of ``block`` consecutive steps, the blocks alternating, so both see
    the same machine state while each runs like a cart's steady loop (not interleaved request by
    request, which would wake the other transport's threads in between)."""
    from bench.transport import WebsocketPair, ZenohPair
    from sim.drives import SimulatedCart

    frame = endoscope_like_frame()
    channel = f"bench-{uuid.uuid4().hex}"
    can_config = CanConfig(interface="virtual", channel=channel)
    # The simulated drives' motion thread at 200 Hz rather than 1 kHz: it shares this process's GIL
    # with the code being measured, and a real cart's drives take no CPU of the edge at all.
    cart = SimulatedCart(can_config, step_period_s=0.005)
    cart.start()
    motors = CanopenMotorBus(can_config)
    motors.connect()
    motors.enable()
    zpair, dpair, ppair, wpair = ZenohPair(), ZenohPair(routers=2), ZenohPair(routers=0), WebsocketPair()
    names = (
        "encode",
        "zenoh_transport",
        "zenoh_two_routers_transport",
        "zenoh_peer_transport",
        "ws_transport",
        "can_send",
        "zenoh_total",
        "zenoh_two_routers_total",
        "zenoh_peer_total",
        "ws_total",
    )
    parts: dict[str, list[float]] = {k: [] for k in names}
    warmup_failures: Counter[str] = Counter()
    seq = 0

    def zenoh_step(pair: ZenohPair, transport: str, total: str, keep: bool) -> None:
        nonlocal seq
        seq += 1
        t0 = time.perf_counter()
        jpeg = encode_jpeg(frame, 85)
        t1 = time.perf_counter()
        obs = pb.Observation(
            cart_id="cart-1", epoch=1, seq=seq, stage=pb.STAGE_ENTRY_NAVIGATION, jpeg=jpeg, width=640, height=480
        )
        result = pair.client.request(obs)  # transport + validation
        t2 = time.perf_counter()
        if result.decision is None and not keep:
            # A cold path's first request may miss at load (the two-router pair's first one did at load 9):
            # counted and reported, never measured; a failure once measuring is an error.
            warmup_failures[result.failure.value if result.failure else "none"] += 1
            return
        assert result.decision is not None, result.failure
        motors.send_setpoint(Joints(0.01 * (seq % 2), 0.0, 0.0))
        t3 = time.perf_counter()
        if keep:
            parts["encode"].append(t1 - t0)
            parts[transport].append(t2 - t1)
            parts["can_send"].append(t3 - t2)
            parts[total].append(t3 - t0)

    def ws_step(keep: bool) -> None:
        nonlocal seq
        seq += 1
        t0 = time.perf_counter()
        jpeg = encode_jpeg(frame, 85)
        t1 = time.perf_counter()
        reply = wpair.request(jpeg, seq)
        bbox = reply["bbox"]
        assert reply["seq"] == seq and reply["action"] == "forward" and isinstance(bbox, list) and len(bbox) == 4
        t2 = time.perf_counter()
        motors.send_setpoint(Joints(0.01 * (seq % 2), 0.0, 0.0))
        t3 = time.perf_counter()
        if keep:
            parts["ws_transport"].append(t2 - t1)
            parts["ws_total"].append(t3 - t0)

    try:
        rounds = max(1, count // block) + 2
        for r in range(rounds):
            keep = r >= 2  # two rounds of warm-up
            for _ in range(block):
                zenoh_step(zpair, "zenoh_transport", "zenoh_total", keep)
            for _ in range(block):
                zenoh_step(dpair, "zenoh_two_routers_transport", "zenoh_two_routers_total", keep)
            for _ in range(block):
                zenoh_step(ppair, "zenoh_peer_transport", "zenoh_peer_total", keep)
            for _ in range(block):
                ws_step(keep)
    finally:
        zpair.close()
        dpair.close()
        ppair.close()
        wpair.close()
        motors.close()
        cart.stop()
    return {k: summary_ms(v) for k, v in parts.items()} | {
        "jpeg_bytes": len(encode_jpeg(frame, 85)),
        "warmup_failures": dict(warmup_failures),
    }


def contact_frame(seed: int = 0) -> np.ndarray:
    """A wall-contact frame: from the phantom when it can make one, else a red-out."""
    import cv2

    rng = np.random.default_rng(seed)
    red = np.zeros((480, 640, 3), np.uint8)
    red[..., 2] = 170 + (rng.random((480, 640)) * 30).astype(np.uint8)
    red[..., 1] = 40
    red[..., 0] = 30
    return cv2.GaussianBlur(red, (31, 31), 12)


CONTACT_HELD_S = 0.3  # how long each wall-contact trial shows the contact frame


def bench_wall_contact(trials: int) -> dict[str, Any]:
    """Wall contact in the frames → the backward set-point accepted by the drive, from the contact frame's
    capture; the edge in a process of its own (``bench.reaction_rig``)."""
    from tests.sim_harness import decision

    # The model says "stop" (no motion) and is slow: only the local detector can react in time.
    stop = lambda obs, n: [(0.05, decision(obs, action=pb.ACTION_STOP))]  # noqa: E731
    world = EdgeWorld(stop, endoscope_like_frame(), contact_frame())
    onsets: list[float] = []
    try:
        edge = EdgeProcess(world.edge_settings(deadline_s=0.2, step_hz=2.0))
        edge.wait_ready()
        for _ in range(trials):
            time.sleep(0.15)
            onsets.append(time.monotonic())
            world.camera.contact = True
            time.sleep(CONTACT_HELD_S)
            world.camera.contact = False
            time.sleep(0.1)
        recorded = edge.finish()
        steps: list[StepRow] = recorded["steps"]
        reactions: list[float] = []
        for onset in onsets:
            record = next(
                (
                    s
                    for s in steps
                    if s.source == "wall_contact"
                    and s.command == "move"
                    and s.frame_captured_mono is not None
                    and onset <= s.frame_captured_mono < onset + CONTACT_HELD_S
                ),
                None,
            )
            accepted = None if record is None else world.accepted_after(record.sent_mono)
            if record is not None and record.frame_captured_mono is not None and accepted is not None:
                reactions.append(accepted - record.frame_captured_mono)
    finally:
        world.close()
    extra = {"target_ms": 33.0, "trials": trials, "sched_fifo": recorded["sched_fifo"]}
    extra["simulated_modules_in_edge"] = recorded["simulated_modules"]
    return summary_ms(reactions) | extra


def as_the_edge_runs(bench: Any, *args: Any) -> dict[str, Any]:
    """``bench(*args)`` in a process of its own, run as the edge process runs (``apps.edge.run_edge``):
    every thread under SCHED_FIFO at ``EdgeConfig.process_realtime_priority`` from the start (the bench
    freezes its start-up objects out of the collector once it runs). In this process, at normal priority
    and beside the other benches' objects, a gen-2 collection of 47-153 ms held the interpreter lock over
    the deadline."""
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        result: dict[str, Any] = pool.apply(_realtime, (bench, *args))
    return result


def _realtime(bench: Any, *args: Any) -> dict[str, Any]:
    from services.realtime import make_current_thread_realtime

    realtime = make_current_thread_realtime(EdgeConfig.process_realtime_priority, "the bench's edge")
    result: dict[str, Any] = bench(*args)
    return result | {"sched_fifo": realtime}


def bench_deadline_miss(trials: int, deadline_s: float = 0.1) -> dict[str, Any]:
    """Deadline miss → the fallback set-point accepted by the drive, after the deadline; the edge in a
    process of its own (``bench.reaction_rig``), its server taking every query and never answering."""
    world = EdgeWorld(lambda obs, n: [(deadline_s + 0.2, None)], endoscope_like_frame(), contact_frame())
    try:
        edge = EdgeProcess(world.edge_settings(deadline_s=deadline_s, step_hz=5.0))
        edge.wait_ready()
        time.sleep(trials / 5.0 + 0.5)
        recorded = edge.finish()
        after: list[float] = []
        returned: list[float] = []  # the edge's own decision that the deadline passed, on its clock
        for r in recorded["steps"]:
            if r.failure is None or r.started_mono is None or r.latency_s is None:
                continue
            due = r.started_mono + deadline_s
            returned.append(r.started_mono + r.latency_s - due)
            accepted = world.accepted_after(r.sent_mono)
            if accepted is not None:
                after.append(accepted - due)
    finally:
        world.close()
    extra = {"target_ms": 5.0, "deadline_ms": deadline_s * 1000, "sched_fifo": recorded["sched_fifo"]}
    extra["simulated_modules_in_edge"] = recorded["simulated_modules"]
    return summary_ms(after) | extra | {"request_ended": summary_ms(returned)}


def bench_deadline_wait(count: int, deadline_s: float = 0.05) -> dict[str, Any]:
    """When a request to a silent server ends, after its deadline, side by side in blocks of 10: the
    edge's own clock (``InferenceClient``: replies handed to a queue it waits on with its own timeout)
    against Zenoh's timer (the previous client: a querier whose timeout is the deadline, its FIFO channel
    read until Zenoh ends the query). Client-side only: no agent, no drives."""
    import zenoh

    from edge_agent.inference import InferenceClient
    from services import keys
    from services.processes import free_port
    from services.realtime import freeze_startup_objects
    from services.zenoh_session import client_config, open_session, router_config
    from tests.sim_harness import PoolServer
    from tests.trust import trust_for

    port = free_port()
    router = open_session(router_config(port))
    server_session, edge = open_session(client_config(port)), open_session(client_config(port))
    held: list[zenoh.Query] = []  # the silent server keeps every query open until the end
    member = PoolServer(server_session, "silent", held.append, pool="bench")
    client = InferenceClient(edge, "bench", "cart-1", deadline_s, trust_for([]))
    end = time.monotonic() + 5
    while not client.liveness.alive and time.monotonic() < end:
        time.sleep(0.01)
    querier = edge.declare_querier(
        keys.infer("bench", "silent"),
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=deadline_s,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )
    ours: list[float] = []
    zenohs: list[float] = []
    freeze_startup_objects()
    try:
        for block in range(2 * count // 10):
            for _ in range(10):
                start = time.monotonic()
                if block % 2 == 0:
                    client.request(pb.Observation(cart_id="cart-1", epoch=1, seq=1, jpeg=b"x"))
                    ours.append(time.monotonic() - start - deadline_s)
                else:
                    replies = querier.get(payload=b"x")
                    for _reply in replies:  # until Zenoh's timer ends the query
                        pass
                    zenohs.append(time.monotonic() - start - deadline_s)
            for query in held:
                query.drop()
            held.clear()
    finally:
        querier.undeclare()
        client.close()
        member.close()
        for session in (edge, server_session, router):
            session.close()
    return {"edge_clock": summary_ms(ours), "zenoh_timer": summary_ms(zenohs), "deadline_ms": deadline_s * 1000}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=500, help="requests per transport")
    parser.add_argument("--trials", type=int, default=30, help="wall-contact trials")
    parser.add_argument("--miss-trials", type=int, default=200, help="deadline-miss trials (5 per second)")
    parser.add_argument("--runs", type=int, default=5, help="overhead runs; the ratios are their median")
    parser.add_argument("--out", type=Path, default=Path("artifacts/bench/loop_latency.json"))
    args = parser.parse_args()
    results: dict[str, Any] = {"machine": platform.platform(), "python": platform.python_version()}
    results["load_1min_before"] = os.getloadavg()[0]
    runs = [bench_overhead(args.count) for _ in range(args.runs)]
    results["overhead_runs"] = runs
    # The table shows the run whose Zenoh/websocket p50 ratio (via a router) is the median one.
    ranked = sorted(runs, key=lambda r: r["zenoh_transport"]["p50_ms"] / r["ws_transport"]["p50_ms"])
    results["overhead"] = ranked[len(ranked) // 2]
    results["wall_contact_to_backward"] = bench_wall_contact(args.trials)
    results["deadline_miss_to_fallback"] = bench_deadline_miss(args.miss_trials)
    results["deadline_wait"] = as_the_edge_runs(bench_deadline_wait, args.miss_trials)
    o = results["overhead"]
    print(f"{'measure':<44}{'p50 ms':>10}{'p99 ms':>10}{'target':>14}")
    rows = [
        ("JPEG encode 640×480", o["encode"], ""),
        ("transport: Zenoh querier via a router", o["zenoh_transport"], ""),
        ("transport: Zenoh querier via two routers", o["zenoh_two_routers_transport"], "(deployed)"),
        ("transport: Zenoh querier peer to peer", o["zenoh_peer_transport"], ""),
        ("transport: websockets + msgpack", o["ws_transport"], ""),
        ("CAN send (4 RPDOs)", o["can_send"], ""),
        ("edge-added overhead, Zenoh via a router", o["zenoh_total"], "p99 ≤ 2"),
        ("edge-added overhead, Zenoh via two routers", o["zenoh_two_routers_total"], "p99 ≤ 2"),
        ("edge-added overhead, Zenoh peer to peer", o["zenoh_peer_total"], "p99 ≤ 2"),
        ("edge-added overhead, websockets + msgpack", o["ws_total"], "(baseline)"),
        ("wall contact → backward accepted by drive", results["wall_contact_to_backward"], "≤ 33"),
        ("miss: the wait ends, Zenoh's timer (after dl)", results["deadline_wait"]["zenoh_timer"], "(before)"),
        ("miss: the wait ends, edge's clock (after dl)", results["deadline_wait"]["edge_clock"], ""),
        ("deadline miss → the request ends (after dl)", results["deadline_miss_to_fallback"]["request_ended"], ""),
        ("deadline miss → fallback accepted (after dl)", results["deadline_miss_to_fallback"], "≤ 5"),
    ]
    for name, stats, target in rows:
        print(f"{name:<44}{stats['p50_ms']:>10.3f}{stats['p99_ms']:>10.3f}{target:>14}")
    ratios: dict[str, Any] = {}
    for name in ("zenoh_transport", "zenoh_two_routers_transport", "zenoh_peer_transport"):
        for q in ("p50_ms", "p99_ms"):
            each = [r[name][q] / r["ws_transport"][q] for r in runs]
            summary = {
                "median": round(statistics.median(each), 3),
                "min": round(min(each), 3),
                "max": round(max(each), 3),
            }
            ratios[f"{name}_over_ws_{q[:3]}"] = summary | {"runs": [round(x, 3) for x in each]}
            print(
                f"{name} / websockets, {q[:3]} ratio over {len(runs)} runs: median {summary['median']:.2f} "
                f"(spread {summary['min']:.2f}–{summary['max']:.2f}; ≤ 1: ours is no worse)"
            )
    results["ratios"] = ratios
    results["load_1min_after"] = os.getloadavg()[0]
    print(f"load (1 min) {results['load_1min_before']:.1f} before, {results['load_1min_after']:.1f} after")
    write_json(args.out, results)


if __name__ == "__main__":
    main()
