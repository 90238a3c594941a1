"""`bilivla edge --sim` as processes: the simulator (`bilivla sim`) is the edge's child, the edge runs a
cart's code on it (frame ring + socketcand) and has imported nothing of sim/, the simulator's ground
truth pairs with the steps by frame id (and the frame-truth queryable of the evaluation's oracle answers
by that id), the phantom's difficulty reaches the simulator, a killed simulator is a latched fault on the edge (never
motion), and a killed edge takes its simulator with it."""

from __future__ import annotations

import re
import signal
import threading
import time
import urllib.request
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from apps.demo import SIM_CAN_ARGS
from protos import pb
from services import keys
from services.domain import ControlCommand, Stage
from services.operator import CartLink
from services.processes import ProcessGroup, free_port
from services.wire import is_model_step
from services.zenoh_session import client_config, open_session
from tests.trust import server_keys_file, signing_args
from tests.waiting import process_alive, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]

SERVER = f"sim-proc-{uuid.uuid4().hex[:6]}"  # signs with tests.trust.SERVER_KEY; the edges pin it


@dataclass
class Watch:
    """Everything the cart and its simulator publish, in arrival order."""

    executed: list[pb.ExecutedDecision] = field(default_factory=list)
    truths: list[pb.SimTruth] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_executed(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.executed.append(pb.ExecutedDecision.FromString(sample.payload.to_bytes()))

    def on_truth(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.truths.append(pb.SimTruth.FromString(sample.payload.to_bytes()))


@dataclass
class SimCart:
    procs: ProcessGroup
    log: Path
    link: CartLink
    watch: Watch
    metrics_port: int
    session: zenoh.Session

    def sim_pid(self) -> int:
        found: list[int] = []

        def started() -> bool:
            found[:] = [int(m) for m in re.findall(r"simulator started \(pid (\d+)\)", self.log.read_text())]
            return bool(found)

        wait_for(started, 30, "the edge's 'simulator started' line")
        return found[0]

    def metric(self, name: str, **labels: str) -> float:
        text = urllib.request.urlopen(f"http://127.0.0.1:{self.metrics_port}/metrics", timeout=5).read().decode()
        selector = ",".join(f'{k}="{v}"' for k, v in labels.items())
        match = re.search(rf"^{name}\{{{selector}\}} (\S+)$", text, re.M)
        return float(match.group(1)) if match else 0.0

    def steps(self) -> list[pb.ExecutedDecision]:
        with self.watch.lock:
            return [e for e in self.watch.executed if is_model_step(e)]


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, zenoh.Session]]:
    """A router and the reference model server as processes; an operator session."""
    from services.processes import wait_port

    logs = tmp_path_factory.mktemp("sim-process") / "logs"
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with ProcessGroup(logs) as procs:
        router = procs.start("router", ["router", "--listen", endpoint])
        wait_port(port, 30, router)
        procs.start("server", ["serve", "--connect", endpoint, "--server-id", SERVER, *signing_args()])
        session = open_session(client_config(port))
        try:
            yield endpoint, session
        finally:
            session.close()


@pytest.fixture
def sim_cart(stack: tuple[str, zenoh.Session], tmp_path: Path) -> Iterator[SimCart]:
    endpoint, session = stack
    cart = f"simproc-{uuid.uuid4().hex[:6]}"
    metrics_port = free_port()
    watch = Watch()
    subs = [
        session.declare_subscriber(keys.executed(cart), watch.on_executed),
        session.declare_subscriber(keys.sim_truth(cart), watch.on_truth),
    ]
    link = CartLink(session, cart, operator_id="test")
    with ProcessGroup(tmp_path / "logs") as procs:
        # The simulator has a process of its own, but this host is shared by the test runner and (in CI)
        # other suites: the demo's CAN margins (apps.demo.SIM_CAN_ARGS) and 0.5 s of frame age, as in
        # tests/sim_harness.py. bench/edge_soak.py measures a cart's defaults.
        procs.start(
            "edge",
            [
                "edge", "--sim", "--sim-seed", "7", "--sim-difficulty", "easy", "--cart-id", cart,
                "--connect", endpoint, "--step-hz", "5",
                "--deadline", "0.15", "--metrics-port", str(metrics_port),
                "--set", f"recorder.directory={tmp_path / 'recordings'}", *SIM_CAN_ARGS,
                "--set", "camera.max_frame_age_s=0.5",
                "--set", f"trust.server_keys_file={server_keys_file([SERVER])}",  # the server signs, as deployed
            ],
        )  # fmt: skip
        try:
            assert link.wait_alive(60), "the edge did not come up: " + (tmp_path / "logs" / "edge.log").read_text()
            assert link.wait_for(lambda s: s.server_alive, 30) is not None, "the edge does not see the server"
            yield SimCart(procs, tmp_path / "logs" / "edge.log", link, watch, metrics_port, session)
        finally:
            link.close()
            for sub in subs:
                sub.undeclare()


def _enable(cart: SimCart) -> None:
    cart.link.send_stage(Stage.ENTRY_NAVIGATION)
    assert cart.link.wait_for(lambda s: s.stage == pb.STAGE_ENTRY_NAVIGATION, 10) is not None
    cart.link.send_control(ControlCommand.ENABLE, "test")
    assert cart.link.wait_for(lambda s: s.mode in (pb.MODE_AUTONOMOUS, pb.MODE_FALLBACK), 10) is not None


def test_the_edge_runs_a_carts_code_on_the_simulator_process(sim_cart: SimCart) -> None:
    sim_pid = sim_cart.sim_pid()
    edge = sim_cart.procs.procs["edge"]
    _enable(sim_cart)
    wait_for(lambda: len(sim_cart.steps()) >= 8, 60, "eight model steps")
    # The edge process has loaded none of sim/: it says so at start, after the agent is up.
    log = sim_cart.log.read_text()
    (loaded,) = re.findall(r"edge packages loaded: ([\w, ]+) \(camera shm, CAN socketcand\)", log)
    packages = loaded.split(", ")
    assert "edge_agent" in packages and "sim" not in packages, loaded
    # The edge's own code does not render: the phantom runs in the simulator's process.
    assert f"bilivla.sim: simulator up (pid {sim_pid}): phantom seed 7 (easy difficulty)" in log
    # Every model step's ground truth is the frame it was decided on (frame ids of the ring).
    wait_for(lambda: len(sim_cart.watch.truths) >= 8, 10, "ground truth of the steps")
    with sim_cart.watch.lock:
        truths = {t.seq: t for t in sim_cart.watch.truths}
    paired = [(e, truths[e.seq]) for e in sim_cart.steps() if e.seq in truths]
    assert len(paired) >= 5
    assert all(e.frame_id > 0 and t.frame_id == e.frame_id for e, t in paired), [
        (e.frame_id, t.frame_id) for e, t in paired
    ]
    # The oracle's question across the process boundary: that frame's truth by the ring's frame id is
    # the step's; a frame id the simulator never wrote is an error reply, not another frame's truth.
    for e, t in paired[-3:]:
        replies = list(sim_cart.session.get(f"{keys.sim_frame_truth(e.cart_id)}?frame_id={e.frame_id}", timeout=5))
        assert len(replies) == 1 and replies[0].ok is not None, [r.err for r in replies]
        asked = pb.SimTruth.FromString(replies[0].ok.payload.to_bytes())
        assert (asked.frame_id, list(asked.boxes), asked.wall_contact) == (t.frame_id, list(t.boxes), t.wall_contact)
    (unkept,) = sim_cart.session.get(f"{keys.sim_frame_truth(paired[0][0].cart_id)}?frame_id=999999999", timeout=5)
    assert unkept.ok is None and unkept.err is not None and b"no ground truth kept" in unkept.err.payload.to_bytes()

    # A killed edge takes its simulator with it (it is in a process group of its own: the simulator
    # watches its parent), and the ring is gone.
    ring = re.search(r"frame ring '([^']+)'", log)
    assert ring is not None
    sim_cart.procs.kill("edge", signal.SIGKILL)
    assert edge.poll() is not None
    wait_for(lambda: not process_alive(sim_pid), 5, "the simulator to stop after its edge was killed")
    assert not Path(f"/dev/shm/{ring.group(1)}").exists()


def test_a_killed_simulator_latches_a_fault_and_nothing_moves(sim_cart: SimCart) -> None:
    sim_pid = sim_cart.sim_pid()
    _enable(sim_cart)
    wait_for(lambda: len(sim_cart.steps()) >= 3, 60, "three model steps")
    import os

    os.kill(sim_pid, signal.SIGKILL)
    killed_ns = time.monotonic_ns()
    state = sim_cart.link.wait_for(lambda s: s.mode == pb.MODE_FAULT, 10)
    assert state is not None, "no latched fault after the simulator was killed"
    assert "camera" in state.fault or "drive" in state.fault, state.fault
    # Nothing is commanded to move once the fault is latched; before it, at most the steps that were in
    # flight when the kill landed (their set-points went to a socket that was closing: the refusal is
    # what latched the drive fault; ExecutedDecision reports the command, not the bus's refusal).
    time.sleep(1.0)
    with sim_cart.watch.lock:
        later = [e for e in sim_cart.watch.executed if e.sent_mono_ns > killed_ns]
    # In the order the edge sent them (a step's ExecutedDecision may be published after the fault's).
    later.sort(key=lambda e: e.sent_mono_ns)
    latched = next(i for i, e in enumerate(later) if e.mode == pb.MODE_FAULT)
    moves = [e for e in later if e.executed_action != pb.ACTION_UNSPECIFIED]
    assert not [e for e in later[latched:] if e.executed_action != pb.ACTION_UNSPECIFIED], later[latched:]
    assert len(moves) <= 2, moves
    assert later[-1].mode == pb.MODE_FAULT
    # Counted and logged.
    counted = sim_cart.metric("bilivla_edge_fallback_total", reason="camera_stale") + sim_cart.metric(
        "bilivla_edge_fallback_total", reason="drive_fault"
    )
    assert counted >= 1
    log = sim_cart.log.read_text()
    assert "camera stale" in log or "drives refused" in log or "drive fault" in log.lower()
    # The edge itself stays up (an operator sees the fault), and stops cleanly; over the whole run
    # (steps, the fault, the stop) it imported nothing of sim/ either.
    assert sim_cart.procs.stop("edge") == 0
    (loaded,) = re.findall(r"edge packages loaded at exit: ([\w, ]+)$", sim_cart.log.read_text(), re.M)
    assert "edge_agent" in loaded.split(", ") and "sim" not in loaded.split(", "), loaded
