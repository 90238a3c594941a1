"""What authenticated decisions cost per decision (``make bench``), on each side, measured side by side.

Server side, per reply: the sha256 of the Observation as received plus sealing the Decision
(serialize, Ed25519 sign, wrap in a ``SignedDecision``) — against serializing it unsigned, as before.
Edge side, per reply: ``check_reply`` (parse the envelope, verify the signature with the pinned key,
parse and validate the Decision, compare the frame's digest) — against parsing and validating an
unsigned Decision; and, apart, the sha256 of the Observation as sent, which the client computes while
the request is on its way (it overlaps the round trip instead of adding to it). The Observation is a
640×480 endoscope-like JPEG at quality 85, the Decision a full one (box, model, timings). The variants
of each side alternate in blocks in one run on one thread, so all see the same machine; nothing else
runs in this process.

Each call is timed on the wall clock and on the thread's CPU clock: the CPU time is what the work
costs, the wall time adds whatever else the machine runs. Target: the edge's reply check, signed, at
most 0.5 ms of CPU at p99, a quarter of the request path's edge-added overhead budget
(bench/loop_latency.py: p99 ≤ 2 ms for JPEG + transport + validation + CAN), which bench/loop_latency.py
measures end to end with signing in place.

Prints a table and writes JSON (``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.loop_latency import endoscope_like_frame  # noqa: E402
from bench.stats import summary_ms  # noqa: E402
from edge_agent.inference import DecisionTrust, Request, check_reply, validate_decision  # noqa: E402
from protos import pb  # noqa: E402
from services.codec import encode_jpeg  # noqa: E402
from services.signing import DecisionSigner, DecisionVerifier, new_private_key, observation_digest  # noqa: E402

EDGE_TARGET_P99_MS = 0.5


def _decision(observation: pb.Observation, digest: bytes) -> pb.Decision:
    return pb.Decision(
        cart_id=observation.cart_id,
        epoch=observation.epoch,
        seq=observation.seq,
        status=pb.DECISION_OK,
        target=pb.TARGET_LUMEN,
        bbox=pb.BoundingBox(x=0.412, y=0.377, w=0.121, h=0.164),
        action=pb.ACTION_RIGHT_UP,
        model=pb.ModelRef(name="bilivla", version="1.3", digest="ab" * 32),
        timings=pb.ServerTimings(server_id="gpu-1", queue_s=0.001, inference_s=0.08, total_s=0.082, batch_size=2),
        raw_output='{"target":"lumen","bbox":[0.412,0.377,0.121,0.164],"action":"right-up"}',
        observation_sha256=digest,
    )


def _alternate(
    variants: Mapping[str, Callable[[], object]], count: int, block: int = 50
) -> tuple[dict[str, list[float]], dict[str, list[float]]]:
    """Wall-clock and thread CPU time per call of each variant."""
    wall: dict[str, list[float]] = {name: [] for name in variants}
    cpu: dict[str, list[float]] = {name: [] for name in variants}
    rounds = max(1, count // block) + 2
    for r in range(rounds):
        for name, fn in variants.items():
            for _ in range(block):
                c0, t0 = time.thread_time(), time.perf_counter()
                fn()
                t1, c1 = time.perf_counter(), time.thread_time()
                if r >= 2:  # two rounds of warm-up
                    wall[name].append(t1 - t0)
                    cpu[name].append(c1 - c0)
    return wall, cpu


def bench(count: int) -> dict[str, Any]:
    jpeg = encode_jpeg(endoscope_like_frame(), 85)
    observation = pb.Observation(
        cart_id="cart-1", epoch=3, seq=17, stage=pb.STAGE_LUMEN_TRAVERSAL, jpeg=jpeg, width=640, height=480
    )
    observation.deadline_s = 0.25
    payload = observation.SerializeToString()
    key = new_private_key()
    signer = DecisionSigner("gpu-1", key)
    decision = _decision(observation, observation_digest(payload))
    trust = DecisionTrust(DecisionVerifier({"gpu-1": key.public_key()}))
    signed = signer.seal(decision)
    unsigned = decision.SerializeToString()

    def server_signed() -> None:
        decision.observation_sha256 = observation_digest(payload)
        signer.seal(decision)

    def server_unsigned() -> None:
        decision.SerializeToString()

    request = Request("cart-1", 3, 17, observation_digest(payload))

    def edge_signed() -> None:
        checked = check_reply(signed, request, trust)
        assert checked.decision is not None, checked.detail

    def edge_hash() -> None:
        observation_digest(payload)

    def edge_unsigned() -> None:
        message = pb.Decision.FromString(unsigned)
        valid, reason, _ = validate_decision(message, {})
        assert valid is not None and reason is None

    result: dict[str, Any] = {
        "jpeg_bytes": len(jpeg),
        "observation_bytes": len(payload),
        "reply_bytes": {"signed": len(signed), "unsigned": len(unsigned)},
    }
    for side, variants in (
        ("server", {"signed": server_signed, "unsigned": server_unsigned}),
        ("edge", {"signed": edge_signed, "unsigned": edge_unsigned, "observation_sha256": edge_hash}),
    ):
        wall, cpu = _alternate(variants, count)
        s: dict[str, Any] = {"wall": {n: summary_ms(v) for n, v in wall.items()}}
        s["cpu"] = {n: summary_ms(v) for n, v in cpu.items()}
        for clock in ("wall", "cpu"):
            for q in ("p50_ms", "p99_ms"):
                s[f"added_{clock}_{q}"] = round(s[clock]["signed"][q] - s[clock]["unsigned"][q], 3)
        result[side] = s
    # The target is on CPU time, what the work costs; wall-clock p99 on a shared machine is its load.
    result["edge"]["target_cpu_p99_ms"] = EDGE_TARGET_P99_MS
    result["edge"]["met"] = result["edge"]["cpu"]["signed"]["p99_ms"] <= EDGE_TARGET_P99_MS
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=2000, help="measured decisions per variant")
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    args = parser.parse_args()
    load_before = os.getloadavg()[0]
    results = bench(args.count)
    results |= {"load_before": load_before, "load_after": os.getloadavg()[0], "python": platform.python_version()}
    print(f"decision signing, per decision ({results['jpeg_bytes']} B JPEG, reply {results['reply_bytes']} B)")
    print(f"{'side':<8}{'variant':<20}{'wall p50':>10}{'wall p99':>10}{'cpu p50':>10}{'cpu p99':>10}  (ms)")
    for side in ("server", "edge"):
        r = results[side]
        for variant in r["wall"]:
            w, c = r["wall"][variant], r["cpu"][variant]
            print(
                f"{side:<8}{variant:<10}{w['p50_ms']:>10.3f}{w['p99_ms']:>10.3f}{c['p50_ms']:>10.3f}{c['p99_ms']:>10.3f}"
            )
        added = [r[f"added_{clock}_{q}"] for clock in ("wall", "cpu") for q in ("p50_ms", "p99_ms")]
        print(f"{side:<8}{'added by signing':<20}" + "".join(f"{a:>10.3f}" for a in added))
    met = "met" if results["edge"]["met"] else "MISSED"
    edge_cpu = results["edge"]["cpu"]["signed"]["p99_ms"]
    print(f"edge, signed, CPU p99 {edge_cpu:.3f} ms against ≤ {EDGE_TARGET_P99_MS} ms: {met}")
    print(f"load average {results['load_before']:.2f} before, {results['load_after']:.2f} after")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
