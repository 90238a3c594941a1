"""The camera rate held (``make bench``): the edge at 30 Hz for a long run, and the demo at 30 Hz.

1. **Soak**: a Zenoh router, the model server (reference backend) and ``bilivla edge --sim`` (which starts
   ``bilivla sim``: the edge process runs a cart's code, the phantom and the drives run in the
   simulator's) as processes on loopback, with a real cart's CAN defaults (100 ms heartbeat, 0.3 s per
   configuration SDO) and frame-age limit (0.2 s) unless ``--sim-can-margins`` (the demo's). This
   process acts as the operator, in back-to-back episodes: each a fresh edge (a new start pose, as when the scope is
   re-placed) through the three stages (the next one on the stage's success judged on the
   simulator's ground truth, or after ``--stage-steps`` model steps), ended by the last stage or a
   latched fault; the clock runs only while the cart steps. It prints and writes: model steps,
   request failures (deadline misses and every other reason a request can fail) against the < 0.1 %
   target, fallbacks by reason, latched faults by kind (infrastructure: camera stale, drive fault,
   the heartbeat among them; timing: retreats exhausted on request failures; policy: retreats
   exhausted on wall contact or the stage's wall-contact limit, the baseline's own path, reported but
   not the camera rate's), decision latency, and the CPU seconds per step of the edge process and of the simulator
   (``/proc/<pid>/stat``, user + system, over the stepping windows). The phantom is the demo's ``easy``
   preset by default (``--difficulty``): the reference backend succeeds on it, which keeps policy faults
   (and the episode restarts they cost) out of a figure that is about the camera rate; they are still
   counted and printed.
2. **Demo at 30 Hz**: ``bilivla demo --step-hz 30`` (``apps.demo.run_demo``) on seeds the tests do not
   use (they use 7 and 3): every stage a success with no fallback.

The duration is a flag (``--duration``, seconds; the issue's target is 600 s on an idle machine). The
load average before and after is printed: on a shared host the numbers are the host's, not the edge's.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import threading
import time
import uuid
from collections import Counter
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from apps.demo import SIM_CAMERA_ARGS, SIM_CAN_ARGS, DemoOptions, run_demo  # noqa: E402
from bench.stats import summary_ms  # noqa: E402
from protos import pb  # noqa: E402
from services import keys  # noqa: E402
from services.config import ZenohConfig  # noqa: E402
from services.domain import ControlCommand, Stage  # noqa: E402
from services.operator import CartLink  # noqa: E402
from services.processes import ProcessGroup, free_port, wait_port  # noqa: E402
from services.signing import throwaway_keys  # noqa: E402
from services.wire import PB_TO_REASON, STAGE_TO_PB, is_model_step  # noqa: E402
from services.zenoh_session import open_session  # noqa: E402
from sim.success import stage_succeeded  # noqa: E402

STAGES = (Stage.ENTRY_NAVIGATION, Stage.LUMEN_TRAVERSAL, Stage.CALCULUS_LOCALISATION)
MISS_TARGET = 0.001  # request failures per model step
DEMO_SEEDS = (11, 12, 13)
# The processes whose CPU time over the stepping windows is reported ("sim": the edge's simulator child).
PROCESSES = ("edge", "sim", "server", "router")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far (``/proc/<pid>/stat``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class SoakWatch:
    """Counts what the cart publishes; keeps only what the operator loop needs (no frames)."""

    def __init__(self, session: zenoh.Session, cart: str) -> None:
        self.changed = threading.Condition()
        self.steps = 0
        self.failures: Counter[str] = Counter()  # request failures of model steps, by reason
        self.fallbacks: Counter[str] = Counter()  # every command's fallback reason
        self.latencies: list[float] = []
        self.last_action = pb.ACTION_UNSPECIFIED
        self.truth: pb.SimTruth | None = None
        self._subs = [
            session.declare_subscriber(keys.executed(cart), self._on_executed),
            session.declare_subscriber(keys.sim_truth(cart), self._on_truth),
        ]

    def _on_executed(self, sample: zenoh.Sample) -> None:
        e = pb.ExecutedDecision.FromString(sample.payload.to_bytes())
        reason = PB_TO_REASON.get(e.reason)
        with self.changed:
            if reason is not None:
                self.fallbacks[reason.value] += 1
            if is_model_step(e):
                self.steps += 1
                self.last_action = e.executed_action
                if reason is not None and reason.is_request_failure:
                    self.failures[reason.value] += 1
                if e.HasField("decision"):
                    self.latencies.append(e.decision_latency_s)
            self.changed.notify_all()

    def _on_truth(self, sample: zenoh.Sample) -> None:
        with self.changed:
            self.truth = pb.SimTruth.FromString(sample.payload.to_bytes())
            self.changed.notify_all()

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


class EpisodeStartError(RuntimeError):
    """The edge of an episode did not come up (e.g. a drive's configuration SDO timed out): counted as
    an infrastructure fault of the run, which goes on with the next episode."""


class Episode:
    """One fresh ``bilivla edge --sim`` at a new start pose (re-placing the scope), with its own cart id
    (so no state of the one before is read for it), watched until it ends."""

    def __init__(
        self, procs: ProcessGroup, session: zenoh.Session, args: list[str], logs: Path, n: int, others: dict[str, int]
    ) -> None:
        self.procs, self.name, self.logs = procs, f"edge-{n}", logs
        self.cart = f"soak-{uuid.uuid4().hex[:6]}-{n}"
        self.link = CartLink(session, self.cart, operator_id="soak")
        self.watch = SoakWatch(session, self.cart)
        edge = procs.start(self.name, [*args, "--cart-id", self.cart, "--sim-start-seed", str(1000 + n)])
        if not self.link.wait_alive(90) or self.link.wait_for(lambda s: s.server_alive, 60) is None:
            self.procs.stop(self.name)
            self.watch.close()
            self.link.close()
            log = (logs / f"{self.name}.log").read_text().strip().splitlines()
            raise EpisodeStartError(f"episode {n}: the edge did not come up: {log[-1] if log else 'no log'}")
        found = re.findall(r"simulator started \(pid (\d+)\)", (logs / f"{self.name}.log").read_text())
        self.pids = {"edge": edge.pid, "sim": int(found[0]), **others}
        self.link.send_stage(STAGES[0])
        self.link.wait_for(lambda s: s.stage == STAGE_TO_PB[STAGES[0]], 10)
        self.cpu_at = {k: cpu_seconds(pid) for k, pid in self.pids.items()}
        self.link.send_control(ControlCommand.ENABLE, f"soak episode {n}")

    def close(self) -> dict[str, float]:
        """Stop the edge (its simulator with it); the CPU seconds each process spent since the enable."""
        cpu = {k: cpu_seconds(pid) - self.cpu_at[k] for k, pid in self.pids.items()}
        self.procs.stop(self.name)
        self.watch.close()
        self.link.close()
        return cpu


def fault_kind(state: pb.EdgeState) -> str:
    """infrastructure (camera stale, drive/heartbeat), timing (retreats exhausted on deadline misses) or
    policy (retreats exhausted on wall contact, or the stage's wall-contact limit: the baseline's own path
    on the phantom)."""
    reason = PB_TO_REASON.get(state.last_fallback)
    if reason is not None and reason.value in ("camera_stale", "drive_fault"):
        return f"infrastructure: {reason.value}"
    if "deadline_miss" in state.fault or "no_server" in state.fault:
        return "timing: retreats exhausted on request failures"
    if reason is not None and reason.value == "exhausted":
        return "policy: retreats exhausted on wall contact"
    if reason is not None and reason.value == "wall_contact_limit":
        return "policy: the stage's wall-contact limit"
    return f"other: {state.fault}"


def soak(
    duration_s: float,
    step_hz: float,
    stage_steps: int,
    margins: bool,
    out: Path,
    seed: int,
    max_episodes: int,
    max_wall_s: float,
    difficulty: str = "easy",
    edge_sets: tuple[str, ...] = (),
) -> dict[str, Any]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    deadline = min(0.25, 0.6 / step_hz)
    logs = out / "soak-logs"
    faults: Counter[str] = Counter()
    failures: Counter[str] = Counter()
    fallbacks: Counter[str] = Counter()
    latencies: list[float] = []
    cpu = dict.fromkeys(PROCESSES, 0.0)
    window, steps, episodes = 0.0, 0, 0
    started = time.monotonic()
    with ProcessGroup(logs) as procs:
        router = procs.start("router", ["router", "--listen", endpoint])
        wait_port(port, 30, router)
        # The product path with throwaway keys: the server signs every decision, the edge verifies.
        server_id = f"soak-{uuid.uuid4().hex[:6]}"
        server_keys = throwaway_keys(out / "soak-keys", [server_id])
        signing_key = f"signing_key={out / 'soak-keys' / f'server-{server_id}-decision-key.pem'}"
        server = procs.start("server", ["serve", "--connect", endpoint, "--server-id", server_id, "--set", signing_key])
        edge_args = ["edge", "--sim", "--sim-seed", str(seed), "--sim-difficulty", difficulty, "--connect", endpoint]
        edge_args += ["--set", f"trust.server_keys_file={server_keys}"]
        edge_args += ["--step-hz", str(step_hz), "--deadline", str(deadline), "--metrics-port", "0"]
        edge_args += [
            "--set",
            f"recorder.directory={out / 'soak-recordings'}",
            *((SIM_CAN_ARGS + SIM_CAMERA_ARGS) if margins else []),
            *(arg for setting in edge_sets for arg in ("--set", setting)),
        ]
        session = open_session(ZenohConfig(mode="client", connect=[endpoint]))
        try:
            while window < duration_s and episodes < max_episodes and time.monotonic() - started < max_wall_s:
                episodes += 1
                others = {"server": server.pid, "router": router.pid}
                try:
                    episode = Episode(procs, session, edge_args, logs, episodes, others)
                except EpisodeStartError as exc:
                    faults["infrastructure: the edge did not start"] += 1
                    print(f"  {exc}", flush=True)
                    continue
                watch, link = episode.watch, episode.link
                began, stage_index, stage_began = time.monotonic(), 0, 0
                try:
                    while window + time.monotonic() - began < duration_s:
                        with watch.changed:
                            watch.changed.wait(0.1)
                            at, truth, last = watch.steps, watch.truth, watch.last_action
                        state = link.state
                        if state is not None and state.mode == pb.MODE_FAULT:
                            faults[fault_kind(state)] += 1
                            print(f"  episode {episodes}: latched fault at step {at}: {state.fault}", flush=True)
                            break
                        succeeded = truth is not None and stage_succeeded(STAGES[stage_index], truth, last)
                        if succeeded or at - stage_began >= stage_steps:
                            if stage_index == len(STAGES) - 1:
                                break  # the episode is over: re-place the scope
                            stage_index, stage_began = stage_index + 1, at
                            link.send_stage(STAGES[stage_index])
                    window += time.monotonic() - began
                finally:
                    for key, seconds in episode.close().items():
                        cpu[key] += seconds
                with watch.changed:
                    steps += watch.steps
                    failures.update(watch.failures)
                    fallbacks.update(watch.fallbacks)
                    latencies += watch.latencies
        finally:
            session.close()
    failed = sum(failures.values())
    blocking = {k: v for k, v in faults.items() if not k.startswith("policy")}
    return {
        "duration_s": round(window, 1),
        "wall_s": round(time.monotonic() - started, 1),
        "stopped_by": "duration"
        if window >= duration_s
        else "max_episodes"
        if episodes >= max_episodes
        else "max_wall",
        "episodes": episodes,
        "step_hz": step_hz,
        "difficulty": difficulty,
        "deadline_s": deadline,
        "can_margins": margins,
        "edge_sets": list(edge_sets),
        "model_steps": steps,
        "steps_per_s": round(steps / window, 2) if window else None,
        "request_failures": dict(failures),
        "miss_rate": failed / steps if steps else None,
        "miss_target": MISS_TARGET,
        "fallbacks": dict(fallbacks),
        "latched_faults": dict(faults),
        "decision_latency": summary_ms(latencies),
        **{f"{k}_cpu_ms_per_step": round(1000 * v / steps, 3) if steps else None for k, v in cpu.items()},
        **{f"{k}_cpu_share": round(v / window, 3) if window else None for k, v in cpu.items()},
        "met": bool(steps) and failed / steps < MISS_TARGET and not blocking,
    }


def demo_runs(seeds: tuple[int, ...], step_hz: float, out: Path) -> list[dict[str, Any]]:
    results = []
    for seed in seeds:
        report = run_demo(DemoOptions(seed=seed, step_hz=step_hz, out=out / f"demo-{seed}", quiet=True, gif=False))
        fallbacks = sum(sum(s["fallbacks"].values()) for s in report["stages"])
        results.append(
            {
                "seed": seed,
                "ok": report["ok"],
                "stages": {s["stage"]: s["success"] for s in report["stages"]},
                "steps": [s["steps"] for s in report["stages"]],
                "fallbacks": fallbacks,
                "latency_ms_p99": [s["latency_ms_p99"] for s in report["stages"]],
                "met": report["ok"] and fallbacks == 0,
            }
        )
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=600.0, help="Soak length, seconds (stepping).")
    parser.add_argument("--step-hz", type=float, default=30.0)
    parser.add_argument("--stage-steps", type=int, default=150, help="Model steps before moving to the next stage.")
    parser.add_argument("--seed", type=int, default=21, help="The soak's phantom seed.")
    parser.add_argument(
        "--difficulty", default="easy", help="Phantom preset (sim.difficulty); easy keeps policy faults rare."
    )
    parser.add_argument(
        "--max-episodes",
        type=int,
        default=1000,
        help="Stop after this many episodes (a host too loaded to step; an easy-phantom episode steps ~3 s).",
    )
    parser.add_argument(
        "--max-wall", type=float, default=3600.0, help="Start no episode after this many seconds (a loaded host)."
    )
    parser.add_argument("--sim-can-margins", action="store_true", help="The demo's 1 s SDOs and 0.5 s frame age.")
    parser.add_argument(
        "--edge-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="An edge config override for every episode (bilivla edge --set), repeatable: for A/B runs.",
    )
    parser.add_argument("--demo-seeds", default=",".join(map(str, DEMO_SEEDS)), help="Comma-separated; empty: skip.")
    parser.add_argument("--out", type=Path, default=ROOT / "artifacts" / "bench" / "edge_soak.json")
    args = parser.parse_args()
    work = args.out.parent / "edge_soak"
    work.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()
    print(f"edge soak: {args.duration:.0f} s at {args.step_hz:g} Hz (load average {load_before[0]:.2f})", flush=True)
    margins = args.sim_can_margins
    result = soak(
        args.duration,
        args.step_hz,
        args.stage_steps,
        margins,
        work,
        args.seed,
        args.max_episodes,
        args.max_wall,
        args.difficulty,
        tuple(args.edge_set),
    )
    seeds = tuple(int(s) for s in args.demo_seeds.split(",") if s.strip())
    demos = demo_runs(seeds, args.step_hz, work) if seeds else []
    load_after = os.getloadavg()
    report = {
        "soak": result,
        "demo": demos,
        "load_before": load_before,
        "load_after": load_after,
        "host": platform.node(),
        "cpus": os.cpu_count(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    lat = result["decision_latency"]
    rate = result["miss_rate"]
    print(
        f"soak: {result['model_steps']} model steps in {result['duration_s']} s ({result['steps_per_s']}/s); "
        f"request failures {sum(result['request_failures'].values())} = "
        f"{'-' if rate is None else f'{100 * rate:.3f}'} % (target < {100 * MISS_TARGET:.1f} %) "
        f"{result['request_failures']}"
    )
    policy = {k: v for k, v in result["latched_faults"].items() if k.startswith("policy")}
    print(
        f"  episodes {result['episodes']} in {result['wall_s']} s (stopped by {result['stopped_by']}, "
        f"{args.difficulty} phantom); latched faults {result['latched_faults'] or 'none'} "
        f"(policy: {sum(policy.values())})"
    )
    print(f"  fallbacks {result['fallbacks'] or 'none'}")
    print(f"  decision latency p50 {lat['p50_ms']} ms, p99 {lat['p99_ms']} ms, max {lat['max_ms']} ms")
    shares = ", ".join(
        f"{k} {result[f'{k}_cpu_ms_per_step']} ms ({100 * (result[f'{k}_cpu_share'] or 0):.0f} % of a core)"
        for k in PROCESSES
    )
    print(f"  CPU per step: {shares}")
    print(f"  {'MET' if result['met'] else 'NOT MET'}: < 0.1 % misses, no infrastructure or timing fault")
    for d in demos:
        print(
            f"demo --step-hz {args.step_hz:g} seed {d['seed']}: {'success' if d['ok'] else 'FAILED'} {d['stages']}, "
            f"steps {d['steps']}, fallbacks {d['fallbacks']}, p99 ms {d['latency_ms_p99']} -> "
            f"{'MET' if d['met'] else 'NOT MET'}"
        )
    print(f"load average {load_before[0]:.2f} before, {load_after[0]:.2f} after; written {args.out}")


if __name__ == "__main__":
    main()
