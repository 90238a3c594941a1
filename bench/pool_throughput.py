"""Aggregate decisions/s of a pool with one model server and with two (``make bench``).

Real processes on loopback: a ``bilivla router``, one or two ``bilivla serve`` processes (reference backend,
each with its own /metrics), and ``--carts`` closed-loop carts in this process: each an edge
``InferenceClient`` (its own Zenoh session, the pool assignment of ``edge_agent.pool``, signature checks)
that sends a 640×480 JPEG Observation and the next one as soon as the reply is judged. Nothing simulated
runs anywhere: no phantom, no drives. The settings alternate for ``--rounds`` rounds (the second server
is started for each two-server run and stopped after it), so both see the same machine; the 1-minute load
average before and after is written to the JSON, which the numbers are only meaningful with.

Reported per setting: decisions/s (OK decisions of all carts over the window), the requests each server
counted on its own /metrics (``bilivla_server_requests_total``) and the p50/p99 decision latency, and
the two-server/one-server ratio of decisions/s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
from prometheus_client.parser import text_string_to_metric_families  # noqa: E402

from bench.stats import summary_ms  # noqa: E402
from edge_agent.inference import InferenceClient  # noqa: E402
from protos import pb  # noqa: E402
from services.codec import encode_jpeg  # noqa: E402
from services.processes import ProcessGroup, free_port  # noqa: E402
from services.zenoh_session import client_config, open_session  # noqa: E402
from tests.trust import signing_args, trust_for  # noqa: E402

SERVERS = ("gpu-1", "gpu-2")
DEADLINE_S = 1.0  # generous: the bench counts capacity, not misses


def frame() -> bytes:
    """A smooth, noisy 640×480 frame, as a JPEG of about the size the phantom's are."""
    import cv2

    rng = np.random.default_rng(0)
    small = (rng.random((60, 80, 3)) * 255).astype(np.uint8)
    return encode_jpeg(cv2.resize(cv2.GaussianBlur(small, (7, 7), 2), (640, 480)))


class Cart:
    """A closed-loop cart: request, judge, request again, until stopped."""

    def __init__(self, router_port: int, index: int, jpeg: bytes) -> None:
        self.cart_id = f"bench-cart-{index}"
        self.session = open_session(client_config(router_port))
        self.client = InferenceClient(self.session, "default", self.cart_id, DEADLINE_S, trust_for(_keys()))
        self.jpeg = jpeg
        self.seq = 0
        self.log: list[tuple[float, float, str]] = []  # (end, latency, server) of every OK decision
        self.failures = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=self.cart_id, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.seq += 1
            observation = pb.Observation(
                cart_id=self.cart_id, epoch=1, seq=self.seq, stage=pb.STAGE_ENTRY_NAVIGATION, jpeg=self.jpeg
            )
            observation.width, observation.height = 640, 480
            result = self.client.request(observation)
            if result.decision is not None:
                self.log.append((time.monotonic(), result.latency_s, result.decision.server_id))
            else:
                self.failures += 1
                time.sleep(0.01)  # no server yet, or moving: no busy loop

    def close(self) -> None:
        self.stop()
        self.client.close()
        self.session.close()


def _keys() -> list[tuple[str, Any]]:
    from tests.trust import SERVER_KEY

    return [(server, SERVER_KEY) for server in SERVERS]


def requests_counted(port: int) -> float:
    """``bilivla_server_requests_total`` summed over outcomes, from the /metrics of the server on ``port``."""
    text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=5).text
    return sum(
        s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
        if s.name == "bilivla_server_requests_total"
    )


def _wait(predicate: Any, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise SystemExit(f"timed out waiting for {what}")
        time.sleep(0.05)


def _listening(port: int) -> bool:
    import socket

    with socket.socket() as probe:
        return probe.connect_ex(("127.0.0.1", port)) == 0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--carts", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=8.0, help="measured window per setting and round")
    parser.add_argument("--warmup", type=float, default=2.0, help="closed-loop seconds before each window")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("artifacts/bench/pool_throughput.json"))
    args = parser.parse_args()

    load_before = os.getloadavg()[0]
    jpeg = frame()
    router_port = free_port()
    endpoint = f"tcp/127.0.0.1:{router_port}"
    http = {server: free_port() for server in SERVERS}
    runs: dict[int, list[dict[str, Any]]] = {1: [], 2: []}
    with tempfile.TemporaryDirectory() as logs, ProcessGroup(Path(logs)) as procs:

        def start(server: str) -> None:
            serve = ["serve", "--connect", endpoint, "--server-id", server, "--http-port", str(http[server])]
            procs.start(server, [*serve, *signing_args()])

        procs.start("router", ["router", "--listen", endpoint])
        _wait(lambda: _listening(router_port), 60, "the router")
        start(SERVERS[0])
        carts = [Cart(router_port, i, jpeg) for i in range(args.carts)]
        try:
            _wait(lambda: all(c.client.liveness.alive == {SERVERS[0]} for c in carts), 60, "the first server")
            for cart in carts:
                cart.start()
            for _ in range(args.rounds):
                for count in (1, 2):
                    live = set(SERVERS[:count])
                    if count == 2:
                        start(SERVERS[1])
                    _wait(lambda live=live: all(c.client.liveness.alive == live for c in carts), 60, f"{count} servers")
                    time.sleep(args.warmup)
                    before = {s: requests_counted(http[s]) for s in live}
                    t0 = time.monotonic()
                    time.sleep(args.seconds)
                    t1 = time.monotonic()
                    counted = {s: requests_counted(http[s]) - before[s] for s in live}
                    window = [e for c in carts for e in c.log if t0 <= e[0] < t1]
                    runs[count].append(
                        {
                            "decisions_per_s": round(len(window) / (t1 - t0), 1),
                            "requests_counted_by_server": counted,
                            "decisions_by_server": {s: sum(1 for e in window if e[2] == s) for s in live},
                            "latency": summary_ms([e[1] for e in window]),
                            "load_1min": os.getloadavg()[0],
                        }
                    )
                    if count == 2:
                        procs.stop(SERVERS[1])
        finally:
            for cart in carts:
                cart.close()
    results: dict[str, Any] = {
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "carts": args.carts,
        "seconds": args.seconds,
        "rounds": args.rounds,
        "load_1min_before": load_before,
        "load_1min_after": os.getloadavg()[0],
        "settings": {},
    }
    print(f"{'servers':<9}{'decisions/s':>13}{'p50 ms':>9}{'p99 ms':>9}  requests counted by each server's /metrics")
    for count, measured in runs.items():
        rate = statistics.median(r["decisions_per_s"] for r in measured)
        results["settings"][str(count)] = {"decisions_per_s_median": rate, "runs": measured}
        for r in measured:
            lat = r["latency"]
            by_server = ", ".join(f"{s} {v:.0f}" for s, v in sorted(r["requests_counted_by_server"].items()))
            print(f"{count:<9}{r['decisions_per_s']:>13.1f}{lat['p50_ms']:>9.2f}{lat['p99_ms']:>9.2f}  {by_server}")
    one = results["settings"]["1"]["decisions_per_s_median"]
    two = results["settings"]["2"]["decisions_per_s_median"]
    results["two_over_one"] = round(two / one, 3) if one else None
    print(
        f"{args.carts} carts: {one:.1f} decisions/s with one server, {two:.1f} with two (×{two / one:.2f}); "
        f"load {load_before:.1f} before, {results['load_1min_after']:.1f} after, on {os.cpu_count()} CPUs"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
