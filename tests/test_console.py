"""The operator console: its pure parts, the service over a real Zenoh router and a real uvicorn, and
the page in Debian's headless Chromium against the whole stack as processes.

The browser test FAILS (never skips) when Chromium or playwright-core is missing: `make setup`
installs both (scripts/install-browser.sh): /usr/bin/chromium, node, .browser/node_modules/playwright-core.
Screenshots are kept in artifacts/test/ (console.png, console-override.png, console-edge-lost.png).
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

from apps.cart_watch import edge_link
from apps.console import ConsoleSettings, frame_message, parse_command, run_console, same_origin
from bench.console_estop import ConsoleStack, NodeScript, browser_missing
from protos import pb
from services import keys
from services.codec import encode_jpeg
from services.domain import ControlCommand, Stage
from services.processes import free_port, wait_port
from services.wire import PreviewTag
from tests.waiting import wait_for

ROOT = Path(__file__).resolve().parents[1]
SHOTS = ROOT / "artifacts" / "test"


# ----------------------------------------------------------------------------------------- pure parts
@pytest.mark.parametrize(
    ("token", "age", "lost", "words"),
    [
        (True, 0.2, False, ""),
        (False, 0.2, True, "liveliness token is gone"),
        (True, None, True, "no EdgeState received yet"),
        (True, 1.5, True, "no EdgeState for 1.5 s"),
        (False, None, True, "liveliness token is gone"),
    ],
)
def test_edge_link(token: bool, age: float | None, lost: bool, words: str) -> None:
    link = edge_link(token, age, 1.0)
    assert link.lost is lost and words in link.reason


def test_parse_command() -> None:
    assert parse_command({"control": "ESTOP"}) is ControlCommand.ESTOP
    assert parse_command({"stage": "lumen"}) is Stage.LUMEN_TRAVERSAL
    with pytest.raises(ValueError, match="enable, pause, resume, estop or reset"):
        parse_command({"control": "launch"})
    with pytest.raises(ValueError, match="Did you mean 'calculus'"):
        parse_command({"stage": "calculs"})
    with pytest.raises(ValueError, match="either 'control' or 'stage'"):
        parse_command({"move": "forward"})


def test_same_origin_and_frame_layout() -> None:
    assert same_origin({"host": "127.0.0.1:8090"})
    assert same_origin({"host": "127.0.0.1:8090", "origin": "http://127.0.0.1:8090"})
    assert not same_origin({"host": "127.0.0.1:8090", "origin": "http://evil.example"})
    message = frame_message(PreviewTag(frame_id=7, seq=42), b"\xff\xd8jpeg")
    (length,) = struct.unpack(">I", message[:4])
    assert json.loads(message[4 : 4 + length]) == {"frame": 7, "seq": 42} and message[4 + length :] == b"\xff\xd8jpeg"
    assert PreviewTag.parse(PreviewTag(frame_id=9).attachment()) == PreviewTag(frame_id=9, seq=None)
    assert PreviewTag.parse(b"seq=3") is None and PreviewTag.parse(b"\xff") is None and PreviewTag.parse(None) is None


# ----------------------------------------------------------------------------------------- the service
class FakeEdge:
    """Stands in for the edge on the wire only: liveliness token, EdgeState at 10 Hz, a camera frame."""

    def __init__(self, session: zenoh.Session, cart_id: str) -> None:
        self.session = session
        self.cart_id = cart_id
        self.publishing = threading.Event()
        self.publishing.set()
        self.mode = pb.MODE_PAUSED
        self.camera_on = threading.Event()
        self._stop = threading.Event()
        self._token = session.liveliness().declare_token(keys.alive_cart(cart_id))
        self._state = session.declare_publisher(keys.state(cart_id))
        self.controls: list[pb.Control] = []
        self.stages: list[pb.StageCommand] = []
        self._subs = [
            session.declare_subscriber(
                keys.control(cart_id), lambda s: self.controls.append(pb.Control.FromString(s.payload.to_bytes()))
            ),
            session.declare_subscriber(
                keys.stage(cart_id), lambda s: self.stages.append(pb.StageCommand.FromString(s.payload.to_bytes()))
            ),
        ]
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        frame_id = 0
        while not self._stop.wait(1 / 15):
            frame_id += 1
            if self.camera_on.is_set():  # a live camera: a new picture every frame
                image = np.full((480, 640, 3), (frame_id * 7) % 256, np.uint8)
                self.frame(frame_id, encode_jpeg(image, 70))
            if self.publishing.is_set() and frame_id % 2 == 0:
                state = pb.EdgeState(cart_id=self.cart_id, mode=self.mode, stage=pb.STAGE_LUMEN_TRAVERSAL)
                self._state.put(state.SerializeToString())

    def frame(self, frame_id: int, jpeg: bytes, seq: int | None = None) -> None:
        self.session.put(keys.camera(self.cart_id), jpeg, attachment=PreviewTag(frame_id, seq).attachment())

    def drop_token(self) -> None:
        self._token.undeclare()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for sub in self._subs:
            sub.undeclare()
        self._state.undeclare()


@pytest.fixture
def console_service(router_port: int, zsession: Callable[[], zenoh.Session]) -> Iterator[tuple[str, FakeEdge]]:
    """(console base URL, fake edge) with the console service running in this process."""
    edge = FakeEdge(zsession(), "fake-cart")
    port = free_port()
    settings = ConsoleSettings(
        cart_id="fake-cart", port=port, connect=[f"tcp/127.0.0.1:{router_port}"], state_timeout_s=0.5
    )
    stop = threading.Event()
    thread = threading.Thread(target=run_console, args=(settings, stop), daemon=True)
    thread.start()
    try:
        wait_port(port, 15)
        yield f"127.0.0.1:{port}", edge
    finally:
        stop.set()
        thread.join(15)
        edge.close()
    assert not thread.is_alive(), "the console service did not stop"


def _status(
    ws: ClientConnection, predicate: Callable[[dict[str, Any]], bool], timeout_s: float = 5.0
) -> dict[str, Any]:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        message = ws.recv(timeout=timeout_s)
        if isinstance(message, str):
            data = json.loads(message)
            if data["type"] == "status" and predicate(data):
                return data
    raise AssertionError("no matching status message")


def _ack(ws: ClientConnection, ident: int) -> dict[str, Any]:
    while True:
        message = ws.recv(timeout=5)
        if isinstance(message, str) and (data := json.loads(message))["type"] == "ack" and data["id"] == ident:
            return data


@pytest.mark.timeout(60)
def test_service_streams_state_and_sends_commands(console_service: tuple[str, FakeEdge]) -> None:
    host, edge = console_service
    with connect(f"ws://{host}/ws", additional_headers={"Origin": f"http://{host}"}) as ws:
        status = _status(ws, lambda s: not s["edge"]["lost"])
        assert status["state"]["mode"] == "paused" and status["state"]["stage"] == "lumen"
        # Commands go out as operator "console"; a bad one is refused and sends nothing.
        ws.send(json.dumps({"type": "command", "id": 1, "control": "estop"}))
        assert _ack(ws, 1)["ok"] is True
        ws.send(json.dumps({"type": "command", "id": 2, "stage": "calculus"}))
        assert _ack(ws, 2)["ok"] is True
        ws.send(json.dumps({"type": "command", "id": 3, "control": "launch"}))
        assert _ack(ws, 3) == {"type": "ack", "id": 3, "ok": False, "error": _ack_error("launch")}
        wait_for(lambda: len(edge.controls) == 1 and len(edge.stages) == 1, 5, "the commands on Zenoh")
        assert edge.controls[0].command == pb.CONTROL_ESTOP and edge.controls[0].operator_id == "console"
        assert edge.stages[0].stage == pb.STAGE_CALCULUS_LOCALISATION and edge.stages[0].operator_id == "console"
        # The newest preview frame arrives as one binary message, tagged with its frame (and step).
        edge.frame(7, b"\xff\xd8 not really a jpeg", seq=3)
        while not isinstance(message := ws.recv(timeout=5), bytes):
            pass
        (length,) = struct.unpack(">I", message[:4])
        assert json.loads(message[4 : 4 + length]) == {"frame": 7, "seq": 3}
        # State stops: lost after the timeout, with the reason; the token goes: lost for that reason.
        edge.publishing.clear()
        assert "no EdgeState for" in _status(ws, lambda s: s["edge"]["lost"])["edge"]["reason"]
        edge.drop_token()
        _status(ws, lambda s: "liveliness token is gone" in s["edge"]["reason"])
    # Closing the page sent nothing to the cart.
    time.sleep(0.3)
    assert len(edge.controls) == 1 and len(edge.stages) == 1


def _ack_error(name: str) -> str:
    return f"unknown control {name!r}: enable, pause, resume, estop or reset"


@pytest.mark.timeout(60)
def test_service_refuses_other_origins(console_service: tuple[str, FakeEdge]) -> None:
    host, edge = console_service
    with pytest.raises(InvalidStatus), connect(f"ws://{host}/ws", additional_headers={"Origin": "http://evil.example"}):
        pass

    def post(path: str, headers: dict[str, str]) -> int:
        request = urllib.request.Request(f"http://{host}{path}", method="POST", headers=headers)
        try:
            with urllib.request.urlopen(request, timeout=5) as reply:
                return int(reply.status)
        except urllib.error.HTTPError as exc:
            return exc.code

    assert post("/api/control/estop", {}) == 403  # a plain cross-site form post cannot command
    # DNS rebinding: a page of another name that resolves to this host is refused whatever it sends.
    rebound = {"X-Bilivla-Console": "1", "Host": "evil.example", "Origin": "http://evil.example"}
    assert post("/api/control/estop", rebound) == 400
    assert post("/api/control/estop", {"X-Bilivla-Console": "1", "Origin": "http://evil.example"}) == 403
    assert post("/api/control/jump", {"X-Bilivla-Console": "1"}) == 400
    assert not edge.controls
    assert post("/api/control/estop", {"X-Bilivla-Console": "1"}) == 200
    wait_for(lambda: len(edge.controls) == 1, 5, "the HTTP estop on Zenoh")
    with urllib.request.urlopen(f"http://{host}/", timeout=5) as page:
        html = page.read().decode()
    assert 'id="estop"' in html and "http" not in html.split("<body>")[0].replace('href="data:,"', "")


def _metric(host: str, name: str, reason: str) -> float:
    with urllib.request.urlopen(f"http://{host}/metrics", timeout=5) as reply:
        text = reply.read().decode()
    for line in text.splitlines():
        if line.startswith(f'{name}{{reason="{reason}"}}'):
            return float(line.rsplit(" ", 1)[1])
    raise AssertionError(f"{name}{{reason={reason!r}}} not on /metrics")


@pytest.mark.timeout(60)
def test_the_estop_form_stops_from_the_page_only(console_service: tuple[str, FakeEdge]) -> None:
    """POST /api/estop, the E-STOP's no-script path: a form from the page's own origin stops the cart and
    sends the browser back to the page; no origin, another origin or a body that is not a form is refused,
    counted by reason and logged, and sends nothing."""
    host, edge = console_service
    refused = "bilivla_console_commands_refused_total"

    def post(headers: dict[str, str], body: bytes = b"") -> tuple[int, str]:
        request = urllib.request.Request(f"http://{host}/api/estop", data=body, method="POST", headers=headers)
        opener = urllib.request.build_opener(_NoRedirect)
        try:
            with opener.open(request, timeout=5) as reply:
                return int(reply.status), reply.headers.get("location", "")
        except urllib.error.HTTPError as exc:
            return exc.code, exc.headers.get("location", "")

    form = {"Content-Type": "application/x-www-form-urlencoded"}
    assert post(form) == (403, "")  # no Origin: not the page's form
    assert post({**form, "Origin": "http://evil.example"}) == (403, "")
    assert post({"Origin": f"http://{host}", "Content-Type": "application/json"}, b"{}") == (415, "")
    assert _metric(host, refused, "cross_origin") == 2 and _metric(host, refused, "not_a_form") == 1
    time.sleep(0.3)
    assert not edge.controls
    assert post({**form, "Origin": f"http://{host}"}) == (303, "/?estop=sent")
    wait_for(lambda: len(edge.controls) == 1, 5, "the form's estop on Zenoh")
    assert edge.controls[0].command == pb.CONTROL_ESTOP and edge.controls[0].operator_id == "console"
    assert edge.controls[0].reason.startswith("console form ")


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args: Any, **kwargs: Any) -> None:
        return None


# ----------------------------------------------------------------------------------------- in Chromium
@pytest.fixture
def browser_ready() -> None:
    missing = browser_missing()
    if missing:
        pytest.fail(f"the console's browser test cannot run: {missing}")


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.usefixtures("browser_ready")
def test_live_view_in_chromium_while_idle_and_paused(console_service: tuple[str, FakeEdge], tmp_path: Path) -> None:
    """The page against the console service and a fake edge on the wire (no simulator, so the page is
    tested, not the host's load): frames keep coming while idle and while paused, the focus region is
    drawn, and a step's decision is shown with its own frame."""
    host, edge = console_service
    edge.mode = pb.MODE_IDLE
    edge.camera_on.set()
    script = NodeScript(
        ROOT / "tests" / "console" / "live_view.mjs", {"CONSOLE_URL": f"http://{host}/"}, tmp_path / "node.log"
    )
    try:
        script.wait_for("pause", 60)
        edge.mode = pb.MODE_PAUSED
        script.reply("ok")
        script.wait_for("step", 30)
        edge.frame(500, encode_jpeg(np.zeros((480, 640, 3), np.uint8), 70), seq=5)
        executed = pb.ExecutedDecision(cart_id=edge.cart_id, seq=5, frame_id=500, decision_latency_s=0.01)
        executed.decision.CopyFrom(pb.Decision(seq=5, action=pb.ACTION_FORWARD, target=pb.TARGET_PAPILLA))
        edge.session.put(keys.executed(edge.cart_id), executed.SerializeToString())
        script.reply("ok")
        event = script.wait_end(30)
    finally:
        code = script.close()
    events = {e["event"]: e for e in script.seen}
    assert event["event"] == "result" and code == 0 and event["errors"] == [], (event, script.seen[-4:])
    for name in ("idle-live", "paused-live"):
        live = events[name]
        assert live["after"]["n"] >= live["before"]["n"] + 5 and live["after"]["id"] > live["before"]["id"], live
    assert events["focus"]["radius"] == 44
    assert events["step"]["info"].startswith("step #5 on frame #500"), events["step"]


def _status_cli(stack: ConsoleStack) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "apps.status",
            "--cart-id",
            stack.cart_id,
            "--connect",
            stack.endpoint,
            "--once",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
        env=dict(os.environ, COLUMNS="120"),
    )


@pytest.mark.slow
@pytest.mark.timeout(180)
@pytest.mark.usefixtures("browser_ready")
def test_console_in_chromium(tmp_path: Path) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    for old in SHOTS.glob("console*.png"):
        old.unlink()
    with ConsoleStack(tmp_path / "logs") as stack:
        script = NodeScript(
            ROOT / "tests" / "console" / "console_e2e.mjs",
            {"CONSOLE_URL": stack.url, "SCREENSHOT_DIR": str(SHOTS)},
            tmp_path / "node.log",
        )
        result: dict[str, Any] = {}
        try:
            # The model server dies while autonomous: the page must mark the supervisor's fallback.
            script.wait_for("kill-server", 90)
            stack.kill("server")
            script.reply("killed")
            # Losing the console (SIGKILL of the service) while paused moves nothing.
            script.wait_for("kill-console", 30)
            paused = stack.wait_state(lambda s: s.mode == pb.MODE_PAUSED, 5, "paused")
            executed_before = len(stack.executed)
            stack.kill("console")
            time.sleep(1.5)
            after = stack.wait_state(lambda s: True, 1, "an EdgeState after the console died")
            assert after.mode == pb.MODE_PAUSED
            assert after.joints == paused.joints and after.seq == paused.seq
            assert len(stack.executed) == executed_before, "something was executed after the console died"
            out = _status_cli(stack)
            assert out.returncode == 0 and "PAUSED" in out.stdout and "lumen traversal" in out.stdout, out
            script.reply("killed")
            script.wait_for("restart-console", 15)
            stack.start_console()
            script.reply("restarted")

            # The click's E-STOP is on the edge's own state, over Zenoh.
            clicked = script.wait_for("estop-clicked", 30)
            seen = stack.first_estop_after(clicked["t_event_ms"] / 1000)
            assert seen is not None, "no MODE_ESTOP EdgeState after the click"
            assert seen * 1000 - clicked["t_event_ms"] < 1000  # the benchmark holds the 100 ms target
            script.reply("ok")
            script.wait_for("estop-key", 20)
            stack.wait_state(lambda s: s.mode == pb.MODE_ESTOP, 5, "estop after Space")
            script.reply("ok")

            # Losing the edge: the page says EDGE LOST (checked there), so does `status`.
            script.wait_for("kill-edge", 20)
            stack.kill("edge")
            script.reply("killed")
            result = script.wait_end(30)
        finally:
            code = script.close()
            events = script.seen
        assert result.get("event") == "result", f"browser script: {result}; events: {events[-6:]}"
        assert code == 0 and result["errors"] == [], result
        out = _status_cli(stack)
        assert out.returncode == 1 and "EDGE LOST" in out.stdout, out

        # The stage buttons changed the edge's stage: none → entry → lumen, as the edge reported it.
        stages = [s.stage for _, s in stack.states]
        assert stages[0] == pb.STAGE_UNSPECIFIED
        assert stages.index(pb.STAGE_ENTRY_NAVIGATION) < stages.index(pb.STAGE_LUMEN_TRAVERSAL)
        # Exactly the commands the operator gave, all from the console: Cancel on the reset
        # confirmation, the console's death and restart, and Space on a focused button sent nothing else.
        sent = [
            (c.operator_id, pb.ControlCommand.Name(c.command) if isinstance(c, pb.Control) else pb.Stage.Name(c.stage))
            for _, c in stack.commands
        ]
        assert sent == [
            ("console", "STAGE_ENTRY_NAVIGATION"),
            ("console", "CONTROL_ENABLE"),
            ("console", "STAGE_LUMEN_TRAVERSAL"),
            ("console", "CONTROL_PAUSE"),
            ("console", "CONTROL_ESTOP"),
            ("console", "CONTROL_RESET"),
            ("console", "CONTROL_ESTOP"),
        ], sent
        # The E-STOP pressed while the service was down was not delivered later (nothing is replayed).
        assert all("http" not in c.reason for _, c in stack.commands if isinstance(c, pb.Control))
    # Frames kept coming while idle and while paused (the preview does not depend on stepping).
    for name in ("idle-live", "paused-live"):
        seen_live = next(e for e in events if e["event"] == name)
        assert seen_live["after"]["n"] >= seen_live["before"]["n"] + 5, seen_live
        assert seen_live["after"]["id"] > seen_live["before"]["id"], seen_live
    live = next(e for e in events if e["event"] == "live")
    assert live["second"]["seq"] > live["first"]["seq"] and live["second"]["hash"] != live["first"]["hash"]
    lost = next(e for e in events if e["event"] == "edge-lost")
    assert "liveliness token is gone" in lost["reason"] or "no EdgeState" in lost["reason"]
    assert any(e["event"] == "override" for e in events)
    for name in ("console.png", "console-override.png", "console-edge-lost.png"):
        assert (SHOTS / name).stat().st_size > 20_000, name


@pytest.mark.timeout(120)
@pytest.mark.usefixtures("browser_ready")
def test_estop_in_chromium_before_the_script_runs(console_service: tuple[str, FakeEdge], tmp_path: Path) -> None:
    """With console.js blocked (not yet run, or failed) a click on E-STOP still stops the cart, once, by
    the page's form; with the script running the click goes over the WebSocket once and the form stays."""
    host, edge = console_service
    script = NodeScript(
        ROOT / "tests" / "console" / "estop_no_script.mjs", {"CONSOLE_URL": f"http://{host}/"}, tmp_path / "node.log"
    )
    try:
        script.wait_for("form-seen", 60)
        wait_for(lambda: len(edge.controls) >= 1, 5, "the form's estop on Zenoh")
        time.sleep(0.3)
        form_controls = list(edge.controls)
        script.reply("ok")
        script.wait_for("scripted-seen", 60)
        wait_for(lambda: len(edge.controls) >= 2, 5, "the page's estop on Zenoh")
        time.sleep(0.3)
        script.reply("ok")
        event = script.wait_end(30)
    finally:
        code = script.close()
    events = {e["event"]: e for e in script.seen}
    assert event["event"] == "result" and code == 0 and event["errors"] == [], (event, script.seen[-4:])
    assert events["form"]["scripted"] is False and events["form"]["status"] == 303, events["form"]
    assert [c.command for c in form_controls] == [pb.CONTROL_ESTOP]
    assert form_controls[0].reason.startswith("console form ")
    assert events["scripted"]["via"] == ["pointer"] and events["scripted"]["formPosts"] == 0, events["scripted"]
    assert len(edge.controls) == 2 and not edge.controls[1].reason.startswith("console form ")
