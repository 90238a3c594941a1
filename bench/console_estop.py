"""Click-to-estop latency of the web console (``make bench``), target ≤ 100 ms.

A Zenoh router, the model server (reference backend), the edge on the simulated cart and the
console service run as processes on loopback; headless Chromium (Debian's, driven by playwright-core)
opens the console and presses E-STOP N times (``tests/console/estop_bench.mjs``), by default while
the cart is autonomous (the edge's step loop busy, as in a procedure). Each latency runs from the
press as the page registered it (the pointerdown event's timestamp) to this process receiving, over
Zenoh, the first EdgeState in MODE_ESTOP: browser → WebSocket → console service → Zenoh → edge
supervisor → quick stop on the (simulated) CAN bus → EdgeState → Zenoh → here. The time from
Playwright's click call is reported too (it adds Playwright's own round trips to the browser).
Both clocks are this host's wall clock (the browser and this process run side by side).

Also used by ``tests/test_console.py``: ``ConsoleStack`` and ``NodeScript``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from apps.demo import SIM_CAN_ARGS  # noqa: E402
from protos import pb  # noqa: E402
from services import keys  # noqa: E402
from services.config import ZenohConfig  # noqa: E402
from services.processes import ProcessGroup, free_port, wait_port  # noqa: E402
from services.signing import throwaway_keys  # noqa: E402
from services.stats import percentile  # noqa: E402
from services.zenoh_session import open_session  # noqa: E402

CHROMIUM = os.environ.get("BILIVLA_CHROMIUM", "/usr/bin/chromium")
PLAYWRIGHT_CORE = Path(
    os.environ.get("BILIVLA_PLAYWRIGHT_CORE", ROOT / ".browser" / "node_modules" / "playwright-core")
)
TARGET_MS = 100.0

# The simulated camera renders in the simulator's process, which shares two cores with the edge, the
# router, the server, the console, Chromium and (in CI) the test runner: it renders 15 frames a second
# instead of 30 and a frame counts as stale after 0.5 s instead of 0.2 s, so that the console is
# tested, not the machine's load (a real cart's camera is its own hardware).
SIM_LOAD_ARGS = ["--set", "camera.fps=15", "--set", "camera.max_frame_age_s=0.5"]


def browser_missing() -> str | None:
    """Why the browser tests cannot run here (None when they can): names the fix."""
    missing = []
    if not (Path(CHROMIUM).is_file() and os.access(CHROMIUM, os.X_OK)):
        missing.append(f"Chromium ({CHROMIUM})")
    if shutil.which("node") is None:
        missing.append("node")
    if not (PLAYWRIGHT_CORE / "package.json").is_file():
        missing.append(f"playwright-core ({PLAYWRIGHT_CORE})")
    if not missing:
        return None
    return f"{' and '.join(missing)} not installed: run `make setup` (or scripts/install-browser.sh)"


class ConsoleStack:
    """Router, model server, simulated edge and console service as processes, plus an observer
    session here that keeps every EdgeState with its receipt time (wall clock, seconds)."""

    def __init__(self, log_dir: Path, step_hz: float = 2.0, seed: int = 3) -> None:
        self.log_dir = log_dir
        self.cart_id = f"console-{uuid.uuid4().hex[:6]}"
        self.router_port = free_port()
        self.console_port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.router_port}"
        self.url = f"http://127.0.0.1:{self.console_port}/"
        self.step_hz = step_hz
        self.seed = seed
        self.procs = ProcessGroup(log_dir)
        self.states: list[tuple[float, pb.EdgeState]] = []
        self.executed: list[tuple[float, pb.ExecutedDecision]] = []
        # Every operator command on the cart's topics, whoever sent it.
        self.commands: list[tuple[float, pb.Control | pb.StageCommand]] = []
        self.changed = threading.Condition()
        self._session: zenoh.Session | None = None
        self._decl: list[Any] = []
        self._console_log: IO[bytes] | None = None

    def __enter__(self) -> ConsoleStack:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def start(self, timeout_s: float = 60.0) -> None:
        router = self.procs.start("router", ["router", "--listen", self.endpoint])
        wait_port(self.router_port, 15.0, router)
        # The product path with throwaway keys: the server signs every decision, the edge verifies.
        server_id = f"{self.cart_id}-server"
        server_keys = throwaway_keys(self.log_dir / "keys", [server_id])
        signing_key = self.log_dir / "keys" / f"server-{server_id}-decision-key.pem"
        serve = ["serve", "--connect", self.endpoint, "--server-id", server_id, "--set", f"signing_key={signing_key}"]
        self.procs.start("server", serve)
        deadline = min(0.25, 0.6 / self.step_hz)
        self.procs.start(
            "edge",
            [
                "edge", "--sim", "--sim-seed", str(self.seed), "--cart-id", self.cart_id, "--connect", self.endpoint,
                "--step-hz", str(self.step_hz), "--deadline", str(deadline), "--metrics-port", "0",
                "--set", f"recorder.directory={self.log_dir / 'recordings'}",
                "--set", f"trust.server_keys_file={server_keys}",
                *SIM_CAN_ARGS, *SIM_LOAD_ARGS,
            ],
        )  # fmt: skip
        self.start_console()
        self._session = open_session(ZenohConfig(mode="client", connect=[self.endpoint]))
        self._decl = [
            self._session.declare_subscriber(keys.state(self.cart_id), self._on_state),
            self._session.declare_subscriber(keys.executed(self.cart_id), self._on_executed),
            self._session.declare_subscriber(keys.control(self.cart_id), self._on_control),
            self._session.declare_subscriber(keys.stage(self.cart_id), self._on_stage),
        ]
        self.wait_state(lambda s: s.mode == pb.MODE_IDLE, timeout_s, "the edge's first EdgeState (idle)")

    def start_console(self) -> subprocess.Popen[bytes]:
        """(Re)start the console service on its port (``python -m apps.console``)."""
        if self._console_log is None:
            self._console_log = open(self.log_dir / "console.log", "wb")  # noqa: SIM115 - closed in close()
        proc = subprocess.Popen(
            [
                sys.executable, "-m", "apps.console", "--cart-id", self.cart_id, "--port",
                str(self.console_port), "--connect", self.endpoint,
            ],
            cwd=ROOT, stdout=self._console_log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True, env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )  # fmt: skip
        self.procs.procs["console"] = proc  # stopped (SIGINT, then SIGKILL) with the others
        wait_port(self.console_port, 30.0, proc)
        return proc

    def kill(self, name: str) -> None:
        """SIGKILL one process (``console``, ``edge`` …): the way a crash looks."""
        self.procs.kill(name, signal.SIGKILL)

    def _on_state(self, sample: zenoh.Sample) -> None:
        state = pb.EdgeState.FromString(sample.payload.to_bytes())
        with self.changed:
            self.states.append((time.time(), state))
            self.changed.notify_all()

    def _on_executed(self, sample: zenoh.Sample) -> None:
        e = pb.ExecutedDecision.FromString(sample.payload.to_bytes())
        with self.changed:
            self.executed.append((time.time(), e))
            self.changed.notify_all()

    def _on_control(self, sample: zenoh.Sample) -> None:
        with self.changed:
            self.commands.append((time.time(), pb.Control.FromString(sample.payload.to_bytes())))

    def _on_stage(self, sample: zenoh.Sample) -> None:
        with self.changed:
            self.commands.append((time.time(), pb.StageCommand.FromString(sample.payload.to_bytes())))

    def wait_state(self, predicate: Callable[[pb.EdgeState], bool], timeout_s: float, what: str) -> pb.EdgeState:
        """The newest EdgeState once it satisfies ``predicate``. Raises ``TimeoutError`` naming ``what``."""
        end = time.monotonic() + timeout_s
        with self.changed:
            while not (self.states and predicate(self.states[-1][1])):
                remaining = end - time.monotonic()
                if remaining <= 0:
                    last = self.states[-1][1] if self.states else None
                    raise TimeoutError(
                        f"no {what} within {timeout_s:.0f} s (last EdgeState: {last}); logs in {self.log_dir}"
                    )
                self.changed.wait(remaining)
            return self.states[-1][1]

    def first_estop_after(self, t: float) -> float | None:
        """Receipt time of the first MODE_ESTOP EdgeState received after wall-clock time ``t``."""
        with self.changed:
            return next((at for at, s in self.states if at >= t and s.mode == pb.MODE_ESTOP), None)

    def close(self) -> None:
        for decl in self._decl:
            decl.undeclare()
        self._decl.clear()
        if self._session is not None:
            self._session.close()
            self._session = None
        self.procs.stop_all()
        if self._console_log is not None:
            self._console_log.close()
            self._console_log = None


class NodeScript:
    """A Node Playwright script speaking ``tests/console/lib.mjs``'s line protocol."""

    def __init__(self, script: Path, env: dict[str, str], log: Path) -> None:
        self._log = open(log, "wb")  # noqa: SIM115 - closed in close()
        self.proc = subprocess.Popen(
            ["node", str(script)],
            cwd=ROOT,
            env=dict(os.environ, **env),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._log,
            text=True,
        )
        self.events: queue.Queue[dict[str, Any]] = queue.Queue()
        self.seen: list[dict[str, Any]] = []
        threading.Thread(target=self._read, name="node-stdout", daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.strip()
            if not line:
                continue
            try:
                event = json.loads(line)
            except json.JSONDecodeError:
                event = {"event": "text", "text": line}
            self.seen.append(event)
            self.events.put(event)
        self.events.put({"event": "exit"})

    def next(self, timeout_s: float) -> dict[str, Any]:
        try:
            return self.events.get(timeout=timeout_s)
        except queue.Empty:
            raise TimeoutError(
                f"the browser script said nothing for {timeout_s:.0f} s; seen: {self.seen[-5:]}"
            ) from None

    def wait_for(self, name: str, timeout_s: float) -> dict[str, Any]:
        """Skip to the script's ``wait`` event called ``name`` (or its result/failure)."""
        while True:
            event = self.next(timeout_s)
            if event["event"] == "wait" and event.get("name") == name:
                return event
            if event["event"] in ("failed", "exit", "result"):
                raise AssertionError(f"browser script ended before {name!r}: {event}; stderr in {self._log.name}")

    def wait_end(self, timeout_s: float, ends: tuple[str, ...] = ("result", "failed", "exit")) -> dict[str, Any]:
        """Skip to the script's last word: the first event named in ``ends`` (each within ``timeout_s``)."""
        while (event := self.next(timeout_s))["event"] not in ends:
            pass
        return event

    def reply(self, word: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(word + "\n")
        self.proc.stdin.flush()

    def close(self, timeout_s: float = 10.0) -> int:
        with contextlib.suppress(BrokenPipeError, OSError):
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        try:
            code = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait(timeout=5)
        self._log.close()
        return code


def run_bench(repetitions: int, mode: str, log_dir: Path, screenshot: Path | None = None) -> dict[str, Any]:
    log_dir.mkdir(parents=True, exist_ok=True)
    with ConsoleStack(log_dir) as stack:
        env = {"CONSOLE_URL": stack.url, "REPETITIONS": str(repetitions), "WHILE": mode}
        if screenshot is not None:
            env["SCREENSHOT"] = str(screenshot)
        script = NodeScript(ROOT / "tests" / "console" / "estop_bench.mjs", env, log_dir / "estop_bench.node.log")
        presses: list[dict[str, Any]] = []
        result: dict[str, Any] = {}
        try:
            while True:
                event = script.next(120.0)
                if event["event"] == "press":
                    presses.append(event)
                elif event["event"] in ("result", "failed", "exit"):
                    result = event
                    break
        finally:
            code = script.close()
        if result.get("event") != "result" or code != 0:
            raise RuntimeError(f"the browser script failed ({code}): {result}; see {log_dir}")
        from_event, from_call, modes, seen_at = [], [], [], []
        for press in presses:
            seen = stack.first_estop_after(press["t_event_ms"] / 1000)
            if seen is None:
                raise RuntimeError(f"press {press['rep']}: no MODE_ESTOP EdgeState seen over Zenoh after it")
            seen_at.append(seen)
            from_event.append(seen * 1000 - press["t_event_ms"])
            from_call.append(seen * 1000 - press["t_call_ms"])
            modes.append(press["mode_before"])
    breakdown = _breakdown(log_dir, presses, seen_at)
    return {
        "machine": platform.platform(),
        "python": platform.python_version(),
        "chromium": result.get("browser", ""),
        "repetitions": len(from_event),
        "while": mode,
        "modes_before": {m: modes.count(m) for m in sorted(set(modes))},
        "target_ms": TARGET_MS,
        "press_to_estop_seen": _summary(from_event),
        "playwright_click_to_estop_seen": _summary(from_call),
        "within_target": bool(from_event) and (percentile(from_event, 99) or 0) <= TARGET_MS,
        # From the services' log lines (1 ms resolution); None if they could not be matched to presses.
        "breakdown": breakdown,
        "load_average_1m": round(os.getloadavg()[0], 2),
        "cpus": os.cpu_count(),
        "samples_ms": [round(v, 2) for v in from_event],
    }


def _logged_estops(log: Path, marker: str) -> list[float]:
    """Wall-clock times (s) of the log lines containing ``marker`` (our logging format, local time, ms)."""
    import datetime

    times = []
    for line in log.read_text(errors="replace").splitlines():
        if marker in line:
            stamp = datetime.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f")
            times.append(stamp.timestamp())
    return times


def _breakdown(log_dir: Path, presses: list[dict[str, Any]], seen: list[float]) -> dict[str, Any] | None:
    """Where the time went, from the console's and the edge's log lines (1 ms resolution): press →
    console service received it → edge received it → EdgeState seen here. None when the logs do not
    hold exactly one line per press."""
    at_console = _logged_estops(log_dir / "console.log", "control estop from the console")
    at_edge = _logged_estops(log_dir / "edge.log", "control estop from console")
    if not (len(at_console) == len(at_edge) == len(presses) == len(seen)):
        return None
    parts: dict[str, list[float]] = {"press_to_console": [], "console_to_edge": [], "edge_to_seen": []}
    for press, c, e, s in zip(presses, at_console, at_edge, seen, strict=True):
        parts["press_to_console"].append(c * 1000 - press["t_event_ms"])
        parts["console_to_edge"].append((e - c) * 1000)
        parts["edge_to_seen"].append((s - e) * 1000)
    return {name: _summary(values) for name, values in parts.items()}


def _summary(values: list[float]) -> dict[str, float | None]:
    def r(v: float | None) -> float | None:
        return None if v is None else round(v, 2)

    return {
        "p50_ms": r(percentile(values, 50)),
        "p99_ms": r(percentile(values, 99)),
        "min_ms": r(min(values)) if values else None,
        "max_ms": r(max(values)) if values else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-n", "--repetitions", type=int, default=30)
    parser.add_argument(
        "--while", dest="mode", choices=("autonomous", "idle"), default="autonomous", help="cart mode at each press"
    )
    parser.add_argument("--out", type=Path, default=ROOT / "artifacts" / "bench" / "console_estop.json")
    parser.add_argument("--logs", type=Path, default=ROOT / "artifacts" / "bench" / "console_estop_logs")
    args = parser.parse_args()
    missing = browser_missing()
    if missing:
        sys.exit(f"error: {missing}")
    report = run_bench(args.repetitions, args.mode, args.logs)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    s, c = report["press_to_estop_seen"], report["playwright_click_to_estop_seen"]
    modes = ", ".join(f"{m} {n}" for m, n in report["modes_before"].items())
    print(f"console estop ({report['repetitions']} presses, cart {modes} at the press; Chromium headless):")
    print(f"  press → MODE_ESTOP seen over Zenoh:   p50 {s['p50_ms']} ms  p99 {s['p99_ms']} ms  max {s['max_ms']} ms")
    print(f"  Playwright click() → MODE_ESTOP seen: p50 {c['p50_ms']} ms  p99 {c['p99_ms']} ms  max {c['max_ms']} ms")
    if report["breakdown"]:
        parts = ", ".join(
            f"{name.replace('_', ' ')} p50 {v['p50_ms']} / p99 {v['p99_ms']} ms"
            for name, v in report["breakdown"].items()
        )
        print(f"  where: {parts}")
    print(f"  load average {report['load_average_1m']} on {report['cpus']} CPUs")
    print(f"  target ≤ {TARGET_MS:.0f} ms: {'met' if report['within_target'] else 'NOT met'}  ({args.out})")
    if not report["within_target"]:
        sys.exit(1)


if __name__ == "__main__":
    main()
