"""Model versions on a running server (tiny Qwen3-VL checkpoints from a registry): load, activate,
roll back and shadow over Zenoh and HTTP while carts are served; the guard, the pins, the errors."""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
import zenoh

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from transformers import Qwen3VLForConditionalGeneration

from edge_agent.inference import InferenceClient
from model_server.admin import send_command
from model_server.backends.tiny_qwen import init_tiny, save_tiny_adapter
from model_server.config import ServerConfig
from model_server.metrics import MODEL_OPERATIONS, READ_ONLY_MODEL_OPS, model_op_name
from model_server.registry import Registry, pack
from model_server.server import ModelServer
from protos import pb
from services import keys
from services.codec import encode_jpeg
from services.domain import FallbackReason
from services.processes import free_port
from services.zenoh_session import client_config, open_session, router_config
from tests.base_lock import batch_in_flight
from tests.trust import server_key_file, trust_for

pytestmark = pytest.mark.timeout(180)

TOKEN = "s3cret-admin-token"
SERVER = "gpu-v"


@dataclass
class Stack:
    root: Path
    router_port: int
    http: str
    server: ModelServer
    session: zenoh.Session
    key: Ed25519PrivateKey  # the server's decision signing key, pinned by every cart here

    def admin(self, op: int, **fields: object) -> pb.ModelStatus:
        return send_command(self.session, SERVER, pb.ModelCommand(op=op, requested_by="pytest", **fields), 120)

    def digest(self, ref: str) -> str:
        return Registry(self.root).get(ref).digest


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    work = tmp_path_factory.mktemp("versions")
    init_tiny(work / "base", work / "adapter-a", seed=0)
    base = Qwen3VLForConditionalGeneration.from_pretrained(work / "base", local_files_only=True)
    save_tiny_adapter(base, work / "adapter-b", seed=7)
    root = work / "registry"
    pack(work / "base", root, "bilivla", "1.0", notes="tiny base")
    pack(work / "adapter-a", root, "bilivla", "1.1", base=work / "base", evaluation={"miou": 0.5, "pr": 0.6, "sr": 0.7})
    pack(work / "adapter-b", root, "bilivla", "1.2", base=work / "base")
    port = free_port()
    router = open_session(router_config(port))
    http_port = free_port()
    key_file, key = server_key_file(work / "keys", SERVER)
    config = ServerConfig(
        server_id=SERVER,
        registry=str(root),
        version="bilivla/1.0",
        device="cpu",
        max_batch_size=4,
        http_port=http_port,
        admin_token=TOKEN,
        zenoh=client_config(port),
        signing_key=str(key_file),
    )
    server = ModelServer(config)
    server.start()
    session = open_session(client_config(port))
    try:
        yield Stack(root, port, f"http://127.0.0.1:{http_port}", server, session, key)
    finally:
        session.close()
        server.close()
        router.close()


def _frame(seed: int) -> bytes:
    return encode_jpeg((np.random.default_rng(seed).random((480, 640, 3)) * 255).astype(np.uint8))


def _observation(cart: str, seq: int, jpeg: bytes) -> pb.Observation:
    return pb.Observation(
        cart_id=cart, epoch=1, seq=seq, stage=pb.STAGE_LUMEN_TRAVERSAL, jpeg=jpeg, width=640, height=480, deadline_s=3
    )


def _client(
    stack: Stack, cart: str, accept: dict[str, str] | None = None, deadline_s: float = 3.0
) -> tuple[zenoh.Session, InferenceClient]:
    session = open_session(client_config(stack.router_port))
    client = InferenceClient(session, "default", cart, deadline_s, trust_for([(SERVER, stack.key)], accept))
    end = time.monotonic() + 10
    while not client.liveness.alive and time.monotonic() < end:
        time.sleep(0.02)
    return session, client


def _activate(stack: Stack, ref: str) -> None:
    assert stack.admin(pb.MODEL_OP_LOAD, version=ref).ok
    status = stack.admin(pb.MODEL_OP_ACTIVATE, version=ref, force=True)
    assert status.ok, status.error
    assert f"{status.active.name}/{status.active.version}" == ref


def test_swap_under_load_loses_nothing_and_names_the_version_active_at_the_time(stack: Stack) -> None:
    _activate(stack, "bilivla/1.0")
    for ref in ("bilivla/1.1", "bilivla/1.2"):
        assert stack.admin(pb.MODEL_OP_LOAD, version=ref).ok
    # (call started, reply received, version active afterwards); 1.0 is active from the start.
    swaps: list[tuple[float, float, str]] = [(0.0, 0.0, "bilivla/1.0")]
    seen: list[tuple[float, float, str, str, str]] = []
    failures: list[str] = []
    retries = [0]
    running = threading.Event()
    running.set()

    def cart(index: int) -> None:
        session, client = _client(stack, f"cart-{index}")
        jpeg = _frame(index)
        seq = 0
        try:
            ready.wait(30)  # connected (the server's liveliness seen); every request from here on counts
            while running.is_set():
                seq += 1
                sent = time.monotonic()
                result = client.request(_observation(f"cart-{index}", seq, jpeg))
                if result.decision is None:
                    failures.append(f"cart-{index} seq {seq}: {result.failure} {result.detail}")
                else:
                    model = result.decision.message.model
                    seen.append((sent, time.monotonic(), f"{model.name}/{model.version}", model.digest, ""))
                retries[0] += result.retried
                time.sleep(max(0.0, 0.1 - (time.monotonic() - sent)))  # 10 Hz
        finally:
            client.close()
            session.close()

    ready = threading.Barrier(5)
    carts = [threading.Thread(target=cart, args=(i,), daemon=True) for i in range(4)]
    for thread in carts:
        thread.start()
    # A failed swap or a broken barrier must not leave the carts requesting forever (the process hung).
    try:
        ready.wait(30)
        registry = stack.server.registry

        def outcomes() -> dict[str, float]:
            names = ("ok", "format_failure", "deadline_exceeded", "late", "superseded", "overloaded", "cancelled")
            names += ("bad_request", "error")
            return {n: registry.get_sample_value("bilivla_server_requests_total", {"outcome": n}) or 0.0 for n in names}

        before = outcomes()  # every cart finished connecting before the barrier: nothing is in flight
        time.sleep(1.0)
        plan = ["bilivla/1.1", "bilivla/1.2", "rollback", "bilivla/1.0", "rollback", "bilivla/1.1", "bilivla/1.0"]
        for step in plan:
            started = time.monotonic()
            if step == "rollback":
                status = stack.admin(pb.MODEL_OP_ROLLBACK, force=True)
            else:
                status = stack.admin(pb.MODEL_OP_ACTIVATE, version=step, force=True)
            assert status.ok, status.error
            swaps.append((started, time.monotonic(), f"{status.active.name}/{status.active.version}"))
            # Each version stays active until a decision names it (at least 0.6 s, at most 10 s): a fixed
            # 0.6 s window for 1.2 was sometimes too short on a loaded CPU (CI: no decision named 1.2).
            active, done = swaps[-1][2], swaps[-1][1]
            time.sleep(0.6)
            wait_until = time.monotonic() + 10.0
            while time.monotonic() < wait_until and not any(r == active and sent >= done for sent, _, r, _, _ in seen):
                time.sleep(0.05)
    finally:
        running.clear()
        ready.abort()  # a cart still waiting to start gives up at once
        for thread in carts:
            thread.join(30)

    # Nothing lost: every request of every cart got its decision, and the server answered everything it
    # received with one (no error, cancellation, supersession or drop) while the versions changed. The
    # misses this test used to see (about one run in three: "no queryable matched" or a timeout with no
    # reply) were Zenoh dropping DROP messages from a 2-batch real-time queue while the transmit thread
    # was not scheduled (services/zenoh_session.py: REAL_TIME_QUEUE_BATCHES); a query that still ends
    # without any reply is asked again within its deadline, and counted here.
    after = outcomes()
    answered = {n: after[n] - before[n] for n in after}
    # A request the server answered too late (the tiny model on a loaded CPU: outcome "late", or expired
    # in its queue) is a deadline miss the server accounts for, not a lost one: every cart failure must be
    # one of those, exactly; a request lost in transit has no such account and fails here.
    late = answered["late"] + answered["deadline_exceeded"]
    assert len(failures) == late, (failures, retries[0], answered)
    assert all("deadline_miss" in f for f in failures), failures
    assert answered["ok"] >= len(seen), (answered, len(seen))
    assert {n: v for n, v in answered.items() if n not in ("ok", "late", "deadline_exceeded") and v} == {}, answered
    assert len(seen) >= 20  # ~6 s of 4 carts; far fewer than 10 Hz each on a loaded 2-core machine
    print(f"{len(seen)} requests, none lost, {late:.0f} answered late, {retries[0]} asked a second time")
    digests = {ref: stack.digest(ref) for ref in ("bilivla/1.0", "bilivla/1.1", "bilivla/1.2")}
    versions = set()
    for sent, received, ref, digest, _ in seen:
        # Active at some moment of the request: set by a swap that began before the reply arrived and
        # not yet replaced by a swap that had finished before the request went out.
        possible = {
            swaps[i][2]
            for i in range(len(swaps))
            if swaps[i][0] <= received and (i + 1 == len(swaps) or swaps[i + 1][1] >= sent)
        }
        assert ref in possible, (ref, possible)
        assert digest == digests[ref]  # the manifest's digest: a fully loaded, verified version
        versions.add(ref)
    assert versions == {"bilivla/1.0", "bilivla/1.1", "bilivla/1.2"}


def test_bad_versions_are_clear_errors_and_the_active_one_keeps_serving(stack: Stack) -> None:
    _activate(stack, "bilivla/1.0")
    work = stack.root.parent
    pack(work / "adapter-a", stack.root, "bilivla", "2.0-changed", base=work / "base")
    weights = stack.root / "bilivla" / "2.0-changed" / "adapter" / "adapter_model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    pack(work / "adapter-b", stack.root, "bilivla", "2.0-missing", base=work / "base")
    (stack.root / "bilivla" / "2.0-missing" / "adapter" / "adapter_config.json").unlink()
    broken = stack.root / "bilivla" / "2.0-broken"
    broken.mkdir()
    (broken / "manifest.json").write_text('{"name": "bilivla", "version": "2.0-broken"}')
    cases = {
        "bilivla/9.9": "unknown model version",
        "bilivla/2.0-changed": "adapter/adapter_model.safetensors: sha256 mismatch",
        "bilivla/2.0-missing": "missing file(s) adapter/adapter_config.json",
        "bilivla/2.0-broken": "cannot be used",
    }
    session, client = _client(stack, "cart-err")
    try:
        for seq, (ref, says) in enumerate(cases.items(), start=1):
            status = stack.admin(pb.MODEL_OP_LOAD, version=ref)
            assert not status.ok and says in status.error, (ref, status.error)
            assert status.active.version == "1.0"
            result = client.request(_observation("cart-err", seq, _frame(seq)))
            assert result.decision is not None and result.decision.message.model.version == "1.0"
        refused = stack.admin(pb.MODEL_OP_ACTIVATE, version="bilivla/9.9", force=True)
        assert not refused.ok and "not loaded" in refused.error
        listing = stack.admin(pb.MODEL_OP_LIST)
        assert any("2.0-broken" in problem for problem in listing.problems)
    finally:
        client.close()
        session.close()


def test_activation_is_refused_while_a_cart_is_autonomous_unless_forced(stack: Stack) -> None:
    _activate(stack, "bilivla/1.0")
    assert stack.admin(pb.MODEL_OP_LOAD, version="bilivla/1.1").ok
    publisher = stack.session.declare_publisher(keys.state("cart-7"))
    state = pb.EdgeState(cart_id="cart-7", mode=pb.MODE_AUTONOMOUS)
    end = time.monotonic() + 5
    refused = None
    while time.monotonic() < end:
        publisher.put(state.SerializeToString())
        refused = stack.admin(pb.MODEL_OP_ACTIVATE, version="bilivla/1.1")
        if not refused.ok:
            break
        stack.admin(pb.MODEL_OP_ROLLBACK, force=True)  # the state had not arrived yet
        time.sleep(0.05)
    assert refused is not None and not refused.ok and "cart-7 is autonomous" in refused.error
    assert refused.active.version == "1.0"
    publisher.put(state.SerializeToString())
    forced = stack.admin(pb.MODEL_OP_ACTIVATE, version="bilivla/1.1", force=True)
    assert forced.ok and forced.active.version == "1.1"
    publisher.put(pb.EdgeState(cart_id="cart-7", mode=pb.MODE_PAUSED).SerializeToString())
    time.sleep(0.2)
    assert stack.admin(pb.MODEL_OP_ROLLBACK).ok  # paused: no force needed
    publisher.undeclare()


def test_a_cart_pinned_to_a_version_falls_back_on_any_other(stack: Stack) -> None:
    _activate(stack, "bilivla/1.1")
    session, client = _client(stack, "cart-pin", accept={"bilivla/1.0": stack.digest("bilivla/1.0")})
    bogus, bogus_client = _client(stack, "cart-bogus", accept={"bilivla/1.0": "0" * 64})
    try:
        result = client.request(_observation("cart-pin", 1, _frame(1)))
        assert result.decision is None and result.failure is FallbackReason.UNACCEPTED_MODEL
        assert "bilivla/1.1" in result.detail
        _activate(stack, "bilivla/1.0")
        assert client.request(_observation("cart-pin", 2, _frame(1))).decision is not None
        # The pin is the digest, not the name: the accepted version under another digest is refused too.
        other = bogus_client.request(_observation("cart-bogus", 1, _frame(1)))
        assert other.decision is None and other.failure is FallbackReason.UNACCEPTED_MODEL
    finally:
        for c, s in ((client, session), (bogus_client, bogus)):
            c.close()
            s.close()


def test_shadow_never_changes_what_a_cart_receives(stack: Stack) -> None:
    _activate(stack, "bilivla/1.0")
    assert stack.admin(pb.MODEL_OP_LOAD, version="bilivla/1.2").ok
    session, client = _client(stack, "cart-sh")
    frames = [_frame(100 + i) for i in range(6)]

    def answers(first_seq: int) -> list[tuple[str, str]]:
        out = []
        for i, jpeg in enumerate(frames):
            result = client.request(_observation("cart-sh", first_seq + i, jpeg))
            assert result.decision is not None, result.detail
            message = result.decision.message
            out.append((message.raw_output, message.model.version))
        return out

    try:
        plain = answers(1)
        status = stack.admin(pb.MODEL_OP_SHADOW, version="bilivla/1.2")
        assert status.ok and status.shadow.version == "1.2"
        shadowed = answers(100)
        assert shadowed == plain and {v for _, v in shadowed} == {"1.0"}
        end = time.monotonic() + 5  # the shadow runs after the replies went out
        report = stack.admin(pb.MODEL_OP_STATUS).shadow_report
        while report.compared + report.shadow_failures < len(frames) and time.monotonic() < end:
            time.sleep(0.05)
            report = stack.admin(pb.MODEL_OP_STATUS).shadow_report
        assert report.shadow.version == "1.2" and report.compared == len(frames)
        assert 0 <= report.agreed <= report.compared and 0.0 <= report.mean_iou <= 1.0
        assert sum(pair.count for pair in report.confusion) == report.compared
        stopped = stack.admin(pb.MODEL_OP_SHADOW, stop=True)
        assert stopped.ok and not stopped.shadow.name
    finally:
        client.close()
        session.close()


def test_unload_frees_only_inactive_versions(stack: Stack) -> None:
    _activate(stack, "bilivla/1.0")
    assert not stack.admin(pb.MODEL_OP_UNLOAD, version="bilivla/1.0").ok  # active
    assert stack.admin(pb.MODEL_OP_LOAD, version="bilivla/1.2").ok
    status = stack.admin(pb.MODEL_OP_UNLOAD, version="bilivla/1.2")
    assert status.ok, status.error
    states = {f"{v.ref.name}/{v.ref.version}": v.state for v in status.versions}
    assert states["bilivla/1.2"] == pb.VERSION_STATE_AVAILABLE and states["bilivla/1.0"] == pb.VERSION_STATE_ACTIVE


def test_http_admin_needs_the_token_and_maps_vllm_lora_routes(stack: Stack) -> None:
    assert httpx.get(f"{stack.http}/admin/models", timeout=10).status_code == 401
    wrong = httpx.get(f"{stack.http}/admin/models", headers={"Authorization": "Bearer nope"}, timeout=10)
    assert wrong.status_code == 403 and "wrong admin token" in wrong.json()["error"]["message"]
    auth = {"Authorization": f"Bearer {TOKEN}"}
    listing = httpx.get(f"{stack.http}/admin/models", headers=auth, timeout=10)
    assert listing.status_code == 200
    rows = {f"{v['ref']['name']}/{v['ref']['version']}": v for v in listing.json()["versions"]}
    assert rows["bilivla/1.1"]["has_evaluation"] and rows["bilivla/1.1"]["sr"] == pytest.approx(0.7)
    body = {"lora_name": "bilivla/1.2", "lora_path": str(stack.root / "bilivla" / "1.2")}
    loaded = httpx.post(f"{stack.http}/v1/load_lora_adapter", json=body, headers=auth, timeout=60)
    assert loaded.status_code == 200, loaded.text
    elsewhere = {"lora_name": "bilivla/1.2", "lora_path": str(stack.root.parent / "adapter-b")}
    refused = httpx.post(f"{stack.http}/v1/load_lora_adapter", json=elsewhere, headers=auth, timeout=60)
    assert refused.status_code == 400 and "bilivla model pack" in refused.json()["error"]["message"]
    activate = httpx.post(
        f"{stack.http}/admin/models/activate", json={"version": "bilivla/9.9"}, headers=auth, timeout=10
    )
    assert activate.status_code == 409 and "not loaded" in activate.json()["error"]["message"]
    assert httpx.post(f"{stack.http}/admin/models/activate", json={}, timeout=10).status_code == 401
    unloaded = httpx.post(f"{stack.http}/v1/unload_lora_adapter", json={"lora_name": "bilivla/1.2"}, headers=auth)
    assert unloaded.status_code == 200 or "active" in unloaded.text


def _cli(stack: Stack, *args: str, server: str = SERVER) -> subprocess.CompletedProcess[str]:
    """``bilivla model ARGS`` in its own process, against the stack's router."""
    where = ["--server", server, "--connect", f"tcp/127.0.0.1:{stack.router_port}"]
    return subprocess.run(
        [sys.executable, "-m", "apps.cli", "model", *args, *where],
        cwd=Path(__file__).resolve().parents[1],
        capture_output=True,
        text=True,
        timeout=60,
        env={"HF_HUB_OFFLINE": "1", "PATH": "/usr/bin:/bin"},
    )


def test_cli_lists_and_activates_over_zenoh(stack: Stack) -> None:
    _activate(stack, "bilivla/1.0")
    listing = _cli(stack, "list")
    assert listing.returncode == 0, listing.stderr
    assert "bilivla/1.0" in listing.stdout and "active" in listing.stdout and "0.50" in listing.stdout
    missing = _cli(stack, "activate", "bilivla/9.9")
    assert missing.returncode == 1 and "refused: " in missing.stderr and "not loaded" in missing.stderr
    nobody = _cli(stack, "status", server="nobody")
    assert nobody.returncode == 1 and "no model server 'nobody'" in nobody.stderr


def _operations(stack: Stack, op: str, outcome: str) -> float:
    labels = {"operation": op, "outcome": outcome}
    return stack.server.registry.get_sample_value("bilivla_server_model_operations_total", labels) or 0.0


def test_status_and_list_answer_on_both_front_ends_while_a_load_runs(stack: Stack) -> None:
    """A load held waiting (a batch in flight on its base holds the base's lock): Zenoh status and list,
    the CLI's status and HTTP /admin/status and /admin/models all answer at once, saying what loads."""
    _activate(stack, "bilivla/1.0")  # the carts' version has its own base: serving does not wait here
    assert stack.admin(pb.MODEL_OP_LOAD, version="bilivla/1.1").ok  # holds the base 4.0-held goes on
    work = stack.root.parent
    pack(work / "adapter-b", stack.root, "bilivla", "4.0-held", base=work / "base")
    (shared,) = [b for key, b in stack.server.host.bases._bases.items() if Path(key[0]) == (work / "base").resolve()]
    loads: list[pb.ModelStatus] = []
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with batch_in_flight(shared.lock):
        loader = threading.Thread(
            target=lambda: loads.append(stack.admin(pb.MODEL_OP_LOAD, version="bilivla/4.0-held"))
        )
        loader.start()
        end = time.monotonic() + 20
        while stack.admin(pb.MODEL_OP_STATUS).message != "loading bilivla/4.0-held":
            assert time.monotonic() < end, "the load did not start"
            time.sleep(0.05)
        for op in (pb.MODEL_OP_STATUS, pb.MODEL_OP_LIST):
            started = time.monotonic()
            status = send_command(stack.session, SERVER, pb.ModelCommand(op=op, requested_by="pytest"), 10)
            assert status.ok and status.message == "loading bilivla/4.0-held", status
            assert time.monotonic() - started < 5.0
        for route in ("/admin/status", "/admin/models"):
            started = time.monotonic()
            answer = httpx.get(f"{stack.http}{route}", headers=auth, timeout=10)
            assert answer.status_code == 200 and answer.json()["message"] == "loading bilivla/4.0-held", answer.text
            assert time.monotonic() - started < 5.0
        cli = _cli(stack, "status")
        assert cli.returncode == 0 and "loading bilivla/4.0-held" in cli.stdout, cli.stderr
        assert loader.is_alive() and not loads  # all of that while the load still waited
    loader.join(120)
    assert loads and loads[0].ok, loads
    states = {f"{v.ref.name}/{v.ref.version}": v.state for v in loads[0].versions}
    assert states["bilivla/4.0-held"] == pb.VERSION_STATE_LOADED and not loads[0].message.startswith("loading")
    assert stack.admin(pb.MODEL_OP_UNLOAD, version="bilivla/4.0-held").ok


def test_a_load_that_fails_is_refused_with_its_reason_on_both_front_ends(
    stack: Stack, caplog: pytest.LogCaptureFixture
) -> None:
    """A RuntimeError inside the load (a shape mismatch; a CUDA out-of-memory takes the same path) is a
    refusal within seconds: a ModelStatus with ok=false and the reason over Zenoh, a 409 over HTTP; the
    active version keeps serving, nothing is loaded, each refusal is counted and logged."""
    _activate(stack, "bilivla/1.0")
    broken = stack.root.parent / "broken-base"
    shutil.copytree(stack.root.parent / "base", broken)
    config = json.loads((broken / "config.json").read_text())
    config["text_config"]["intermediate_size"] = 96  # the weights are 64 wide: a size mismatch on load
    (broken / "config.json").write_text(json.dumps(config))
    pack(broken, stack.root, "broken", "1.0")
    refused_before = _operations(stack, "load", "refused")
    with caplog.at_level(logging.INFO, logger="model_server.models"):
        started = time.monotonic()
        status = stack.admin(pb.MODEL_OP_LOAD, version="broken/1.0")
        over_zenoh_s = time.monotonic() - started
        started = time.monotonic()
        answer = httpx.post(
            f"{stack.http}/admin/models/load",
            json={"version": "broken/1.0"},
            headers={"Authorization": f"Bearer {TOKEN}"},
            timeout=120,
        )
        over_http_s = time.monotonic() - started
    assert not status.ok and "loading broken/1.0 failed: RuntimeError" in status.error, status.error
    assert "ignore_mismatched_sizes" in status.error and over_zenoh_s < 60  # transformers' own reason
    assert answer.status_code == 409 and over_http_s < 60
    assert answer.json()["error"]["message"] == status.error
    assert status.active.version == "1.0"
    states = {f"{v.ref.name}/{v.ref.version}": v.state for v in status.versions}
    assert states["broken/1.0"] == pb.VERSION_STATE_AVAILABLE  # listed, not loaded
    assert _operations(stack, "load", "refused") == refused_before + 2
    refusals = [r for r in caplog.records if "model load broken/1.0" in r.getMessage()]
    assert len(refusals) == 2 and all("refused: loading broken/1.0 failed" in r.getMessage() for r in refusals)
    # A generous deadline: this asks whether 1.0 still serves, not how fast a loaded 2-core machine is.
    session, client = _client(stack, "cart-after-refusal", deadline_s=15.0)
    try:
        observation = _observation("cart-after-refusal", 1, _frame(1))
        observation.deadline_s = 15.0
        result = client.request(observation)
        assert result.decision is not None and result.decision.message.model.version == "1.0"
    finally:
        client.close()
        session.close()


def test_pack_cli_writes_a_version(tmp_path: Path, stack: Stack) -> None:
    root = Path(__file__).resolve().parents[1]
    src = tmp_path / "adapter"
    shutil.copytree(stack.root.parent / "adapter-a", src)
    out = subprocess.run(
        [
            *(sys.executable, "-m", "apps.cli", "model", "pack", str(src), "--name", "bilivla"),
            *("--version", "3.0", "--registry", str(tmp_path / "reg")),
            *("--base", str(stack.root.parent / "base"), "--sr", "0.9"),
        ],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=60,
        env={"HF_HUB_OFFLINE": "1", "PATH": "/usr/bin:/bin"},
    )
    assert out.returncode == 0, out.stderr
    assert "packed bilivla/3.0" in out.stdout
    assert Registry(tmp_path / "reg").get("bilivla/3.0").evaluation == {"sr": 0.9}


def test_every_model_operation_has_a_handler_and_a_counted_outcome(stack: Stack) -> None:
    """Each ModelOp of the wire contract is handled (never "unknown model operation"), and each that
    changes something is counted under its own name, so a new op cannot go uncounted."""
    changing = {model_op_name(op) for op in pb.ModelOp.values() if op and op not in READ_ONLY_MODEL_OPS}
    assert set(MODEL_OPERATIONS) == changing == {"load", "activate", "rollback", "unload", "shadow"}
    for op in pb.ModelOp.values():
        if op == pb.MODEL_OP_UNSPECIFIED:
            continue
        name = model_op_name(op)
        before = _operations(stack, name, "refused") + _operations(stack, name, "ok")
        status = stack.admin(op, version="bilivla/0.0-missing")
        assert not status.error.startswith("unknown model operation"), (name, status)
        counted = _operations(stack, name, "refused") + _operations(stack, name, "ok") - before
        assert counted == (0 if op in READ_ONLY_MODEL_OPS else 1), (name, status)
