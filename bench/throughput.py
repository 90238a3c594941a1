"""Closed-loop throughput of the qwen-vl backend through the real Engine, for 1, 2, 4 and 8 carts.

Each simulated cart is closed-loop: its own thread submits an Observation (a 640×480 phantom JPEG,
distinct cart id, the stage cycling with the sequence number so every setting sees the same prompt
mix) and submits the next one as soon as its Decision arrives. The deadline is generous, so nothing is
dropped; only ``DECISION_OK`` replies are counted. All settings are measured side by side in one run
on one loaded backend (by default the tiny random Qwen3-VL of ``init_tiny`` on the CPU, 300 image
tokens per frame as on the real model): ``--rounds`` rounds, each running every setting for its share
of ``--seconds`` after a closed-loop warm-up, so that on a shared machine every setting sees the same
load (the 1-minute load average before and after is written to the JSON, the rate per round too).

Reported per setting: decisions/s, the speed-up over 1 cart (target ≥ 2.5× at 4 carts), the mean
backend batch size (per batch, from the batch size each Decision's server timings carry) and the
p50/p99 cart-side latency (submit → Decision, in process: no transport). A profile of single backend
batches of 1 and 4 (``BatchProfiler``) then says where the time of a batch goes, as a fixed cost per
batch and a marginal cost per request, which bounds the speed-up batching can give on this machine.

torch's intra-op threads are set to the machine's core count (``--torch-threads``): the engine runs
one batch at a time, so its forward passes may use every core; the cart threads only wait. The
profile runs on one thread (``--profile-threads``) so that its CPU times are work, not the spinning of
idle OpenMP threads, and add up across parts.

Prints a table and writes JSON (``--out``). The load generator here (``ClosedLoopCart``,
``run_carts``) is reused by ``bench/gpu_decision_latency.py``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import queue
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")  # the entry point: nothing is ever fetched from a hub

import numpy as np  # noqa: E402
import torch  # noqa: E402
from prometheus_client import CollectorRegistry  # noqa: E402

from bench.stats import summary_ms  # noqa: E402
from model_server.backends.base import Backend, BackendRequest  # noqa: E402
from model_server.backends.qwen_vl import QwenVLBackend  # noqa: E402
from model_server.engine import Engine  # noqa: E402
from model_server.metrics import ServerMetrics  # noqa: E402
from protos import pb  # noqa: E402
from services.codec import decode_jpeg, encode_jpeg  # noqa: E402
from services.domain import Stage  # noqa: E402
from services.wire import STAGE_TO_PB  # noqa: E402

CART_COUNTS = (1, 2, 4, 8)
SPEEDUP_TARGET_AT_4 = 2.5
FRAMES_PER_CART = 2
STAGES = list(Stage)


# --- statistics ----------------------------------------------------------------------------------


def platform_info() -> dict[str, Any]:
    import transformers

    info: dict[str, Any] = {
        "machine": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "torch_threads": torch.get_num_threads(),
    }
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
        info["cuda"] = torch.version.cuda
    return info


# --- frames --------------------------------------------------------------------------------------


@functools.cache
def cart_frames(cart: int, count: int = FRAMES_PER_CART) -> tuple[bytes, ...]:
    """JPEGs of ``count`` phantom views for one cart (smooth synthetic frames where the simulator
    cannot be imported, e.g. on a GPU box without the sim extra). Rendered once per process."""
    frames: list[np.ndarray] = []
    try:
        from sim.phantom import Phantom

        phantom = Phantom(1000 + cart)
        rng = np.random.default_rng(cart)
        frames = [phantom.render(phantom.start_joints(STAGES[k % 3], rng)) for k in range(count)]
    except ImportError:
        import cv2

        rng = np.random.default_rng(cart)
        for _ in range(count):
            small = (rng.random((60, 80, 3)) * 255).astype(np.uint8)
            frames.append(cv2.resize(cv2.GaussianBlur(small, (7, 7), 2), (640, 480)))
    return tuple(encode_jpeg(frame, 85) for frame in frames)


# --- the closed loop -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Reply:
    sent: float  # time.monotonic() at submit
    received: float  # time.monotonic() when the Decision reached the cart
    status: int  # pb.DecisionStatus
    batch_size: int  # the backend batch this request was decoded in (0 when never decoded)


class ClosedLoopCart:
    """One simulated cart: submits its next frame as soon as the previous Decision arrives.

    ``request_stop()`` lets the request in flight finish (its Decision is recorded) and submits no more.
    A Decision that does not come within ``reply_timeout_s`` ends the cart (``lost`` is set): the
    engine must answer every request exactly once, so that is a failure of what is measured.
    """

    def __init__(
        self, engine: Engine, cart_id: str, jpegs: Sequence[bytes], deadline_s: float, reply_timeout_s: float
    ) -> None:
        self.engine = engine
        self.cart_id = cart_id
        self.jpegs = list(jpegs)
        self.deadline_s = deadline_s
        self.reply_timeout_s = reply_timeout_s
        self.replies: list[Reply] = []
        self.lost = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"bench-{cart_id}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def request_stop(self) -> None:
        """Submit no more; the request in flight still finishes."""
        self._stop.set()

    def join(self) -> None:
        self._thread.join(timeout=self.reply_timeout_s + 1.0)

    def _observation(self, seq: int) -> pb.Observation:
        stage = STAGES[seq % len(STAGES)]
        return pb.Observation(
            cart_id=self.cart_id,
            epoch=1,
            seq=seq,
            stage=STAGE_TO_PB[stage],
            instruction=stage.instruction,
            jpeg=self.jpegs[seq % len(self.jpegs)],
            width=640,
            height=480,
            deadline_s=self.deadline_s,
        )

    def _run(self) -> None:
        inbox: queue.SimpleQueue[pb.Decision] = queue.SimpleQueue()
        seq = 0
        while not self._stop.is_set():
            seq += 1
            observation = self._observation(seq)
            sent = time.monotonic()
            self.engine.submit(observation, inbox.put)
            try:
                decision = inbox.get(timeout=self.reply_timeout_s)
            except queue.Empty:
                self.lost = True
                return
            self.replies.append(Reply(sent, time.monotonic(), decision.status, decision.timings.batch_size))


def run_carts(
    backend: Backend,
    carts: int,
    jpegs: Sequence[Sequence[bytes]],
    seconds: float,
    warmup_s: float,
    deadline_s: float = 30.0,
    max_batch_size: int = 8,
    batch_window_s: float = 0.0,
    min_decisions: int = 0,
    max_window_s: float = 120.0,
) -> dict[str, Any]:
    """Run ``carts`` closed-loop carts against a fresh Engine on ``backend``; measure ``seconds`` after
    ``warmup_s``, or longer until ``min_decisions`` have come back inside the window (at most
    ``max_window_s``: on a loaded host one tiny-model decision can outlast a short window).
    Counts the Decisions that reached their cart inside the window. Batches are counted
    from the Decisions' own ``timings.batch_size`` (a batch of b contributes b Decisions of 1/b each):
    exact per window, where two reads of the engine's histogram could straddle a batch."""
    registry = CollectorRegistry()
    metrics = ServerMetrics(registry, deadline_s=deadline_s)
    engine = Engine(backend, "bench", metrics, max_batch_size=max_batch_size, batch_window_s=batch_window_s)
    engine.start()
    fleet = [
        ClosedLoopCart(engine, f"cart-{i + 1}", jpegs[i % len(jpegs)], deadline_s, reply_timeout_s=deadline_s + 30)
        for i in range(carts)
    ]
    try:
        for cart in fleet:
            cart.start()
        time.sleep(warmup_s)
        start = time.monotonic()
        time.sleep(seconds)
        while (
            sum(1 for cart in fleet for r in list(cart.replies) if r.received >= start) < min_decisions
            and time.monotonic() - start < max_window_s
        ):
            time.sleep(0.05)
        end = time.monotonic()
    finally:
        for cart in fleet:
            cart.request_stop()
        for cart in fleet:
            cart.join()
        engine.stop()
    window = [r for cart in fleet for r in cart.replies if start <= r.received < end]
    ok = [r for r in window if r.status == pb.DECISION_OK]
    not_ok: dict[str, int] = {}
    for r in window:
        if r.status != pb.DECISION_OK:
            name = pb.DecisionStatus.Name(r.status)
            not_ok[name] = not_ok.get(name, 0) + 1
    batches = sum(1 / r.batch_size for r in ok if r.batch_size > 0)
    return {
        "carts": carts,
        "window_s": round(end - start, 3),
        "decisions": len(window),
        "decisions_ok": len(ok),
        "not_ok": not_ok,
        "lost_carts": sum(cart.lost for cart in fleet),
        "decisions_per_s": round(len(ok) / (end - start), 3),
        "latency": summary_ms([r.received - r.sent for r in ok]),
        "ok_latencies_s": [r.received - r.sent for r in ok],
        "batches": round(batches, 3),
        "mean_batch_size": round(len(ok) / batches, 3) if batches else 0.0,
        "request_weighted_batch_size": round(statistics.fmean(r.batch_size for r in ok), 3) if ok else 0.0,
    }


def _merge(runs: Sequence[dict[str, Any]], latencies: Sequence[float]) -> dict[str, Any]:
    window = sum(r["window_s"] for r in runs)
    ok = sum(r["decisions_ok"] for r in runs)
    batches = sum(r["batches"] for r in runs)
    not_ok: dict[str, int] = {}
    for run in runs:
        for name, count in run["not_ok"].items():
            not_ok[name] = not_ok.get(name, 0) + count
    weighted = sum(r["request_weighted_batch_size"] * r["decisions_ok"] for r in runs)
    return {
        "carts": runs[0]["carts"],
        "rounds": len(runs),
        "window_s": round(window, 3),
        "decisions": sum(r["decisions"] for r in runs),
        "decisions_ok": ok,
        "not_ok": not_ok,
        "lost_carts": sum(r["lost_carts"] for r in runs),
        "decisions_per_s": round(ok / window, 3) if window else 0.0,
        "decisions_per_s_by_round": [r["decisions_per_s"] for r in runs],
        "latency": summary_ms(latencies),
        "batches": round(batches, 3),
        "mean_batch_size": round(ok / batches, 3) if batches else 0.0,
        "request_weighted_batch_size": round(weighted / ok, 3) if ok else 0.0,
    }


def measure(
    backend: Backend,
    cart_counts: Sequence[int],
    seconds: float,
    warmup_s: float,
    rounds: int = 3,
    deadline_s: float = 30.0,
    max_batch_size: int = 8,
    batch_window_s: float = 0.0,
    log: Callable[[str], None] = print,
    min_decisions: int = 0,
) -> list[dict[str, Any]]:
    """Every setting on the same backend, side by side: ``rounds`` rounds, each running every setting
    for ``seconds / rounds`` (after its own warm-up), so that all settings see the same machine state
    on a shared or throttling machine. ``speedup_vs_1`` where a 1-cart setting ran."""
    jpegs = [cart_frames(i) for i in range(max(cart_counts))]
    runs: dict[int, list[dict[str, Any]]] = {carts: [] for carts in cart_counts}
    latencies: dict[int, list[float]] = {carts: [] for carts in cart_counts}
    for round_index in range(rounds):
        for carts in cart_counts:
            log(f"… round {round_index + 1}/{rounds}, {carts} cart(s): {seconds / rounds:.1f} s")
            run = run_carts(
                backend,
                carts,
                jpegs,
                seconds / rounds,
                warmup_s,
                deadline_s,
                max_batch_size,
                batch_window_s,
                min_decisions,
            )
            latencies[carts] += run.pop("ok_latencies_s")
            runs[carts].append(run)
    settings = [_merge(runs[carts], latencies[carts]) for carts in cart_counts]
    single = next((s for s in settings if s["carts"] == 1), None)
    for setting in settings:
        if single is not None and single["decisions_per_s"] > 0:
            setting["speedup_vs_1"] = round(setting["decisions_per_s"] / single["decisions_per_s"], 3)
    return settings


def print_settings(settings: Sequence[dict[str, Any]]) -> None:
    head = f"{'carts':>5}{'decisions/s':>13}{'speed-up':>10}{'mean batch':>12}{'p50 ms':>10}{'p99 ms':>10}{'not ok':>8}"
    print(head)
    for s in settings:
        speedup = f"{s['speedup_vs_1']:.2f}×" if "speedup_vs_1" in s else "-"
        not_ok = sum(s["not_ok"].values()) + s["lost_carts"]
        print(
            f"{s['carts']:>5}{s['decisions_per_s']:>13.2f}{speedup:>10}{s['mean_batch_size']:>12.2f}"
            f"{s['latency']['p50_ms']:>10.1f}{s['latency']['p99_ms']:>10.1f}{not_ok:>8}"
        )


# --- where the time of one batch goes ------------------------------------------------------------

PARTS = ("encode_image", "encode_text", "vision", "lm_prefill", "lm_decode", "lm_head", "grammar_step", "other")
Clock = tuple[float, float]  # (wall, this process's CPU) seconds


def _clock() -> Clock:
    return time.perf_counter(), time.process_time()


def _since(started: Clock) -> Clock:
    now = _clock()
    return now[0] - started[0], now[1] - started[1]


class _TimedCallable:
    """Times calls of a wrapped callable; every other attribute is the wrapped object's."""

    def __init__(self, wrapped: Any, sink: Callable[[Clock], None], sync: Callable[[], None]) -> None:
        self._wrapped, self._sink, self._sync = wrapped, sink, sync

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        self._sync()
        started = _clock()
        try:
            return self._wrapped(*args, **kwargs)
        finally:
            self._sync()
            self._sink(_since(started))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._wrapped, name)


class BatchProfiler:
    """Wall and CPU time per part of ``QwenVLBackend.infer_batch``, measured from outside the backend.

    Instruments one loaded backend instance: its image processor and ``encode`` (the rest of ``encode``
    is the chat template and tokenisation), ``_grammar_step`` (the grammar masks, the choice among the
    allowed tokens and the forced runs) as instance attributes, and forward hooks on the vision tower, the
    language model (the first call of a batch is the prefill, the rest decode steps) and the LM head.
    ``other`` is what is left of the batch: input assembly, M-RoPE indexes, embedding and image-feature
    scatter, cache bookkeeping. CPU time is this process's (all its threads: with several torch threads
    it includes their spinning); on a machine shared with other work it is the steadier measure.
    On CUDA each part is synchronised, so the parts add up (and the whole is a little slower).
    Nothing of the decoding is changed; ``close()`` removes every wrapper and hook.
    """

    def __init__(self, backend: QwenVLBackend) -> None:
        self.backend = backend
        self.wall: dict[str, float] = dict.fromkeys(PARTS, 0.0)
        self.cpu: dict[str, float] = dict.fromkeys(PARTS, 0.0)
        self._lm_calls = 0
        self._started: dict[str, Clock] = {}
        cuda = backend.device.type == "cuda"
        self._sync: Callable[[], None] = torch.cuda.synchronize if cuda else (lambda: None)
        core: Any = backend._model.get_base_model() if hasattr(backend._model, "get_base_model") else backend._model
        self._hooks = []
        for name, module in (("vision", core.model.visual), ("lm", core.model.language_model), ("head", core.lm_head)):
            self._hooks.append(module.register_forward_pre_hook(self._pre(name)))
            self._hooks.append(module.register_forward_hook(self._post(name)))
        self._image_processor = backend.image_processor
        backend.image_processor = _TimedCallable(backend.image_processor, self._add("encode_image"), self._sync)
        encode = _TimedCallable(backend.encode, self._add("encode_text"), self._sync)
        step = _TimedCallable(backend._grammar_step, self._add("grammar_step"), lambda: None)
        setattr(backend, "encode", encode)  # noqa: B010 - an instance attribute shadowing the method
        setattr(backend, "_grammar_step", step)  # noqa: B010

    def _add(self, part: str) -> Callable[[Clock], None]:
        def add(elapsed: Clock) -> None:
            self.wall[part] += elapsed[0]
            self.cpu[part] += elapsed[1]

        return add

    def _pre(self, name: str) -> Callable[..., None]:
        def pre(module: Any, args: Any) -> None:
            self._sync()
            self._started[name] = _clock()

        return pre

    def _post(self, name: str) -> Callable[..., None]:
        def post(module: Any, args: Any, output: Any) -> None:
            self._sync()
            elapsed = _since(self._started.pop(name))
            if name == "lm":
                self._add("lm_prefill" if self._lm_calls == 0 else "lm_decode")(elapsed)
                self._lm_calls += 1
            else:
                self._add("vision" if name == "vision" else "lm_head")(elapsed)

        return post

    def batch(self, requests: Sequence[BackendRequest]) -> dict[str, dict[str, float]]:
        """One ``infer_batch`` of ``requests``: ``{"wall": {part: s, "total": s}, "cpu": {…}}``."""
        self.wall, self.cpu = dict.fromkeys(PARTS, 0.0), dict.fromkeys(PARTS, 0.0)
        self._lm_calls = 0
        self._sync()
        started = _clock()
        results = self.backend.infer_batch(requests)
        self._sync()
        total = _since(started)
        if not all(r.ok for r in results):
            raise RuntimeError(f"profiled batch had format failures: {[r.error for r in results if not r.ok]}")
        out: dict[str, dict[str, float]] = {}
        for kind, parts, whole in (("wall", self.wall, total[0]), ("cpu", self.cpu, total[1])):
            parts["encode_text"] -= parts["encode_image"]  # encode() was timed whole, image processor inside
            parts["other"] = whole - sum(parts[p] for p in PARTS if p != "other")
            out[kind] = parts | {"total": whole}
        return out

    def close(self) -> None:
        for hook in self._hooks:
            hook.remove()
        self.backend.image_processor = self._image_processor
        del self.backend.encode
        del self.backend._grammar_step


@contextmanager
def profiling(backend: QwenVLBackend) -> Iterator[BatchProfiler]:
    profiler = BatchProfiler(backend)
    try:
        yield profiler
    finally:
        profiler.close()


def _split(by_size: dict[str, dict[str, float]], low: int, high: int, extra_ms: float) -> dict[str, Any]:
    """Fixed cost per batch and marginal cost per request from batches of ``low`` and ``high``."""
    marginal = {p: round((by_size[str(high)][p] - by_size[str(low)][p]) / (high - low), 3) for p in (*PARTS, "total")}
    fixed = {p: round(by_size[str(low)][p] - marginal[p] * low, 3) for p in (*PARTS, "total")}
    per_request_low = (by_size[str(low)]["total"] + extra_ms * low) / low
    per_request_high = (by_size[str(high)]["total"] + extra_ms * high) / high
    return {
        "fixed_ms_per_batch": fixed,
        "marginal_ms_per_request": marginal,
        "batching_speedup_bound": round(per_request_low / per_request_high, 3),
    }


def profile_batches(backend: QwenVLBackend, sizes: Sequence[int], repeats: int = 7) -> dict[str, Any]:
    """Milliseconds per part for batches of each size (wall and CPU), and the fixed / per-request split
    between the smallest and the largest size, with the speed-up that split allows (engine JPEG decode
    included). Sizes alternate batch by batch; per size the parts of its fastest batch are kept (the
    least disturbed one on a shared machine), with the median total beside it."""
    jpegs = [cart_frames(i)[0] for i in range(max(sizes))]
    started = time.process_time()
    images = [decode_jpeg(j) for j in jpegs]
    decode_jpeg_ms = (time.process_time() - started) / len(jpegs) * 1000
    requests = [BackendRequest(img, STAGES[i % 3], STAGES[i % 3].instruction) for i, img in enumerate(images)]
    runs: dict[int, list[dict[str, dict[str, float]]]] = {size: [] for size in sizes}
    passes: dict[int, int] = {}
    with profiling(backend) as profiler:
        for size in sizes:
            profiler.batch(requests[:size])  # warm-up (grammar masks are cached after the first)
        for _ in range(repeats):
            for size in sizes:
                runs[size].append(profiler.batch(requests[:size]))
                passes[size] = backend.last_stats.forward_passes
    result: dict[str, Any] = {
        "engine_decode_jpeg_ms_per_request": round(decode_jpeg_ms, 3),
        "forward_passes": {str(size): passes[size] for size in sizes},
    }
    for kind in ("wall", "cpu"):
        by_size: dict[str, dict[str, float]] = {}
        for size in sizes:
            fastest = min(runs[size], key=lambda run: run[kind]["total"])[kind]
            by_size[str(size)] = {part: round(fastest[part] * 1000, 3) for part in (*PARTS, "total")}
            median = statistics.median(r[kind]["total"] for r in runs[size])
            by_size[str(size)]["median_total"] = round(median * 1000, 3)
        result[kind] = {"ms_per_batch": by_size}
        if max(sizes) > min(sizes):
            result[kind] |= _split(by_size, min(sizes), max(sizes), decode_jpeg_ms)
    return result


def print_profile(profile: dict[str, Any]) -> None:
    print(
        f"\nwhere a backend batch goes (ms, fastest of the batches profiled; the engine's JPEG decode, "
        f"{profile['engine_decode_jpeg_ms_per_request']:.2f} ms CPU per request, comes on top)"
    )
    for kind in ("wall", "cpu"):
        data = profile[kind]
        sizes = list(data["ms_per_batch"])
        columns = [f"{kind} b={s}" for s in sizes]
        if "fixed_ms_per_batch" in data:
            columns += ["fixed/batch", "per request"]
        print(f"{'part':<14}" + "".join(f"{c:>13}" for c in columns))
        for part in (*PARTS, "total"):
            cells = [data["ms_per_batch"][s][part] for s in sizes]
            if "fixed_ms_per_batch" in data:
                cells += [data["fixed_ms_per_batch"][part], data["marginal_ms_per_request"][part]]
            print(f"{part:<14}" + "".join(f"{c:>13.2f}" for c in cells))
        if "batching_speedup_bound" in data:
            print(
                f"batching speed-up this split allows ({kind}, b={sizes[-1]} over b={sizes[0]}): "
                f"{data['batching_speedup_bound']:.2f}×\n"
            )


# --- the command ---------------------------------------------------------------------------------


def load_backend(model_dir: Path | None, device: str, dtype: str | None, workdir: Path) -> QwenVLBackend:
    if model_dir is None:
        from model_server.backends.tiny_qwen import init_tiny

        model_dir = workdir / "tiny-qwen3-vl"
        init_tiny(model_dir, seed=0)
    backend = QwenVLBackend(str(model_dir), device=device, dtype=dtype)
    backend.load()
    return backend


def warm_up(backend: Backend, max_carts: int) -> None:
    images = [decode_jpeg(cart_frames(i)[0]) for i in range(max_carts)]
    for size in sorted({1, max_carts}):
        requests = [BackendRequest(img, STAGES[i % 3], STAGES[i % 3].instruction) for i, img in enumerate(images)]
        backend.infer_batch(requests[:size])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--carts", type=int, nargs="+", default=list(CART_COUNTS), help="settings to measure")
    parser.add_argument("--seconds", type=float, default=10.0, help="measured wall time per setting")
    parser.add_argument("--warmup-s", type=float, default=1.0, help="closed-loop warm-up before each measured block")
    parser.add_argument("--rounds", type=int, default=5, help="blocks per setting, the settings alternating")
    parser.add_argument("--deadline-s", type=float, default=30.0, help="deadline in every Observation (generous)")
    parser.add_argument("--max-batch-size", type=int, default=8, help="the engine's max_batch_size")
    parser.add_argument("--batch-window-ms", type=float, default=0.0, help="the engine's batch window (default 0)")
    parser.add_argument("--torch-threads", type=int, default=os.cpu_count() or 1, help="torch intra-op threads")
    parser.add_argument("--model-dir", type=Path, default=None, help="a checkpoint; default: a tiny random one")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default=None, help="default: float32 on cpu, bfloat16 on cuda")
    parser.add_argument("--profile-sizes", type=int, nargs="*", default=[1, 4], help="batch sizes to profile")
    parser.add_argument(
        "--profile-threads",
        type=int,
        default=1,
        help="torch threads while profiling (1: CPU time is work, not spinning)",
    )
    parser.add_argument("--out", type=Path, default=Path("artifacts/bench/throughput.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.torch_threads)
    with tempfile.TemporaryDirectory(prefix="bench-throughput-") as workdir:
        backend = load_backend(args.model_dir, args.device, args.dtype, Path(workdir))
        warm_up(backend, max(args.carts))
        load_before = os.getloadavg()
        settings = measure(
            backend, args.carts, args.seconds, args.warmup_s, args.rounds, args.deadline_s, args.max_batch_size,
            args.batch_window_ms / 1000,
        )  # fmt: skip
        profile = None
        if args.profile_sizes:
            torch.set_num_threads(args.profile_threads)
            profile = profile_batches(backend, args.profile_sizes) | {"torch_threads": args.profile_threads}
            torch.set_num_threads(args.torch_threads)
    results: dict[str, Any] = {
        "bench": "throughput",
        "platform": platform_info(),
        "model": {"dir": str(args.model_dir) if args.model_dir else "tiny random Qwen3-VL (init_tiny)"},
        "device": args.device,
        "dtype": str(backend.dtype).removeprefix("torch."),
        "engine": {"max_batch_size": args.max_batch_size, "batch_window_s": args.batch_window_ms / 1000},
        "deadline_s": args.deadline_s,
        "load_average_1min": {"before": round(load_before[0], 2), "after": round(os.getloadavg()[0], 2)},
        "settings": settings,
    }
    at_4 = next((s for s in settings if s["carts"] == 4 and "speedup_vs_1" in s), None)
    if at_4 is not None:
        results |= {
            "speedup_at_4": at_4["speedup_vs_1"],
            "speedup_target_at_4": SPEEDUP_TARGET_AT_4,
            "speedup_target_met": at_4["speedup_vs_1"] >= SPEEDUP_TARGET_AT_4,
        }
    if profile is not None:
        results["profile"] = profile
    print()
    print_settings(settings)
    if at_4 is not None:
        verdict = "met" if results["speedup_target_met"] else "MISSED"
        print(f"speed-up at 4 carts: {at_4['speedup_vs_1']:.2f}× (target ≥ {SPEEDUP_TARGET_AT_4}×): {verdict}")
    if profile is not None:
        print_profile(profile)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
