"""docs/deploy.md's runbook on two hosts: the cart and the GPU box as network namespaces joined by a
bandwidth-limited veth pair, each running what its compose file runs (``tests.deploy.deployment``).

Steps, each checked the way the engineer or the operator checks it (curl on the host, the operator's
``bilivla`` commands with their certificates, Prometheus and Alertmanager's APIs), and each checking
that nothing unsafe was executed: certificates and bring-up (§3, §5), a model swap and a rollback over
the two mTLS routers (§7), stage instructions from the operator's side, one server killed with
``kill -9`` (its cart moves to the other server; BiliVLAServerDown reaches Alertmanager, §9), and the
link between the hosts cut for 3 s (the edge falls back; the network comes back by itself).

`make deploy-check` runs it (root: network namespaces); the default test run leaves it out (marker
``deploy``). Its run folder, with every process's log, is kept under pytest's tmp_path.
"""

from __future__ import annotations

import json
import re
import secrets
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families

from apps.certs import DEFAULT_IDENTITIES, init_certs, parse_identity
from edge_agent.metrics import MODE_VALUES
from services.domain import Mode
from tests.compose_files import DEPLOY, DOCS, ROOT
from tests.deploy.deployment import ALERTMANAGER_PORT, Deployment, deployed
from tests.deploy.netns import RATE, Host, TwoHosts, two_hosts

pytestmark = [pytest.mark.deploy, pytest.mark.timeout(900)]

ROUTER = "tls/127.0.0.1:7447"  # every process and tool of a host dials its own router (compose files)
CART = "cart-1"
EDGE_METRICS = "http://127.0.0.1:9101/metrics"
CONSOLE = "http://127.0.0.1:8090"
SERVERS = {"gpu-1": 9102, "gpu-2": 9112}  # the compose file's ports (model-server-1, model-server-2)
PROMETHEUS = "http://127.0.0.1:9090"
ALERTMANAGER = f"http://127.0.0.1:{ALERTMANAGER_PORT}"
LINK_CUT_S = 3.0


# --- what the engineer and the operator type ---------------------------------------------------------------


def certificate_table() -> dict[str, list[str]]:
    """docs/deploy.md §3's table: which certificate files go to which host."""
    out: dict[str, list[str]] = {}
    for line in DOCS.read_text().splitlines():
        match = re.fullmatch(r"\| (cart|GPU box|admin workstation) \| (.+) \|", line.strip())
        if match:
            names = []
            for entry in match.group(2).split(", "):  # `x.pem`/`-key.pem`/`-decision-key.pem`, or `file`
                first, *suffixes = re.findall(r"`([^`]+)`", entry)
                stem = first.removesuffix(".pem")
                names += [first, *(f"{stem}{suffix}" for suffix in suffixes)]
            out[match.group(1)] = names
    assert set(out) == {"cart", "GPU box", "admin workstation"}, "docs/deploy.md §3 lost its table"
    return out


class Runbook:
    """The two hosts with their deployment, and the commands of docs/deploy.md on them."""

    def __init__(self, hosts: TwoHosts, deployment: Deployment, workstation: Path, token: str) -> None:
        self.hosts = hosts
        self.deployment = deployment
        self.workstation = workstation  # the admin workstation's certificates
        self.token = token

    def curl(self, host: Host, url: str, *args: str) -> str:
        return self.deployment.run(host, ["curl", "-fsS", "--max-time", "5", *args, url]).stdout

    def json(self, host: Host, url: str, *args: str) -> Any:
        return json.loads(self.curl(host, url, *args))

    def metrics(self, host: Host, url: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
        samples = {}
        for family in text_string_to_metric_families(self.curl(host, url)):
            for sample in family.samples:
                samples[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
        return samples

    def edge(self) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
        return self.metrics(self.hosts.cart, EDGE_METRICS)

    def mode(self) -> Mode:
        (value,) = [v for (name, _), v in self.edge().items() if name == "bilivla_edge_mode"]
        return {v: m for m, v in MODE_VALUES.items()}[int(value)]

    def fallbacks(self, reason: str) -> float:
        return self.edge().get(("bilivla_edge_fallback_total", (("reason", reason),)), 0.0)

    def actions(self) -> dict[str, float]:
        return {dict(k[1])["action"]: v for k, v in self.edge().items() if k[0] == "bilivla_edge_actions_total"}

    def answered(self, server: str) -> float:
        """Requests a server answered with a decision (its /metrics, on the GPU box)."""
        samples = self.metrics(self.hosts.gpu, f"http://127.0.0.1:{SERVERS[server]}/metrics")
        return samples.get(("bilivla_server_requests_total", (("outcome", "ok"),)), 0.0)

    def console(self) -> Any:
        return self.json(self.hosts.cart, f"{CONSOLE}/api/status")

    def bilivla(self, identity: str, *args: str, check: bool = True) -> Any:
        """An operator or admin command on the cart's side: over the cart router, the inter-host mTLS link
        and the GPU router, with the identity's certificate (docs/deploy.md §7)."""
        env = {"BILIVLA_TLS_DIR": str(self.workstation), "BILIVLA_TLS_IDENTITY": identity}
        return self.deployment.run(self.hosts.cart, ["bilivla", *args, "--connect", ROUTER], env=env, check=check)

    def active(self, server: str) -> str:
        out = self.bilivla("admin-ops", "model", "status", "--server", server).stdout
        match = re.search(r"active (\S+)", out)
        assert match, out
        return match.group(1)

    def alerts(self, name: str) -> list[dict[str, Any]]:
        alerts = self.json(self.hosts.gpu, f"{ALERTMANAGER}/api/v2/alerts")
        return [a for a in alerts if a["labels"].get("alertname") == name]

    def expect_moving(self, what: str) -> None:
        """The cart runs under the model (autonomous or fallback); else fail with the edge's own why
        and the machine's load (the simulated phantom shares the machine's cores with everything)."""
        state = self.console()["state"]
        if state["mode"] not in ("autonomous", "fallback"):
            load = Path("/proc/loadavg").read_text().split()[:3]
            why = state["fault"] or state["last_fallback"]
            pytest.fail(f"{what}: the cart is {state['mode']} ({why}), load {load}")

    def wait(self, predicate: Any, timeout_s: float, what: str) -> float:
        return self.deployment.wait(predicate, timeout_s, what)


@pytest.fixture(scope="module")
def runbook() -> Iterator[Runbook]:
    # Kept after the run (artifacts/ is not committed): every process's log, the recordings, the configs.
    run_dir = ROOT / "artifacts" / "deploy-check" / time.strftime("%Y%m%dT%H%M%S")
    run_dir.mkdir(parents=True)
    token = secrets.token_hex(32)  # docs §2: `openssl rand -hex 32`
    with two_hosts() as hosts:
        # §3: certificates made on the admin workstation, each host gets only the files the table names.
        workstation = run_dir / "admin-workstation"
        init_certs(workstation, [parse_identity(i) for i in DEFAULT_IDENTITIES])
        table = certificate_table()
        folders = {}
        for host, files in table.items():
            folder = run_dir / host.replace(" ", "-") / "certs"
            folder.mkdir(parents=True)
            for name in files:
                shutil.copy2(workstation / name, folder / name)
            folders[host] = folder
        # §2: each host's .env.
        env = {
            "cart": {
                "BILIVLA_GPU_BOX_ADDRESS": hosts.gpu.address,
                "BILIVLA_CERTS_DIR": str(folders["cart"]),
                "BILIVLA_RECORDINGS_DIR": str(run_dir / "cart" / "recordings"),
            },
            "gpu": {
                "BILIVLA_ADMIN_TOKEN": token,
                "GRAFANA_ADMIN_PASSWORD": secrets.token_hex(8),
                "BILIVLA_CART_ADDRESS": hosts.cart.address,
                "BILIVLA_CERTS_DIR": str(folders["GPU box"]),
                "BILIVLA_MODELS_DIR": str(run_dir / "GPU-box" / "models"),
            },
        }
        for role in env.values():
            for key in ("BILIVLA_RECORDINGS_DIR", "BILIVLA_MODELS_DIR"):
                if key in role:
                    Path(role[key]).mkdir(parents=True)
        with deployed(hosts, run_dir, env) as deployment:
            yield Runbook(hosts, deployment, folders["admin workstation"], token)
        print(f"\nrun folder with every process's log: {run_dir}")


# --- the runbook ----------------------------------------------------------------------------------------------


def bring_up(book: Runbook) -> dict[str, float]:
    """§5: GPU box first (router, both servers, Prometheus; and Alertmanager), then the cart."""
    d, gpu, cart = book.deployment, book.hosts.gpu, book.hosts.cart
    times = {}
    start = time.monotonic()
    d.start(d.alertmanager())
    for service in d.plan("gpu"):
        d.start(service)
    for server, port in SERVERS.items():
        ready = ["curl", "-fsS", f"http://127.0.0.1:{port}/ready"]
        book.wait(lambda r=ready: d.run(gpu, r, check=False).returncode == 0, 120, f"{server} /ready")
        assert json.loads(book.curl(gpu, f"http://127.0.0.1:{port}/ready"))["status"] == "ready"
        status = book.json(gpu, f"http://127.0.0.1:{port}/admin/status", "-H", f"Authorization: Bearer {book.token}")
        assert status["server_id"] == server, status
        # Without the token the admin API refuses (and says so).
        refused = d.run(gpu, ["curl", "-sS", "-o", "/dev/null", "-w", "%{http_code}",
                              f"http://127.0.0.1:{port}/admin/status"])  # fmt: skip
        assert refused.stdout in ("401", "403"), refused.stdout
    times["gpu_box_s"] = time.monotonic() - start
    start = time.monotonic()
    for service in d.plan("cart"):
        d.start(service)
    edge = d.services["edge"]
    book.wait(lambda: f"edge {CART} up" in edge.log.read_text(errors="replace"), 120, "the edge's 'up' line")
    assert "bilivla_edge_mode" in book.curl(cart, EDGE_METRICS)
    book.wait(lambda: d.run(cart, ["curl", "-fsS", f"{CONSOLE}/api/status"], check=False).returncode == 0, 60,
              "the console")  # fmt: skip
    book.wait(lambda: book.console()["servers"] == sorted(SERVERS), 60, "the console to see both servers")
    status = book.console()
    assert not status["edge"]["lost"] and status["state"]["mode"] == "idle", status
    times["cart_s"] = time.monotonic() - start

    # Prometheus (on the GPU box) scrapes the cart over the link and both servers on its loopback.
    def targets_up() -> bool:
        result = book.json(gpu, f"{PROMETHEUS}/api/v1/query?query=up")["data"]["result"]
        up = {(r["metric"]["job"], r["metric"].get("cart") or r["metric"].get("server")): r["value"][1] for r in result}
        want = {("bilivla-edge", "or-cart-1"), ("bilivla-server", "gpu-1"), ("bilivla-server", "gpu-2")}
        return all(up.get(key) == "1" for key in want)

    book.wait(targets_up, 60, "Prometheus: edge and both servers up")
    return times


def check_the_link(book: Runbook) -> None:
    """The routers' mTLS link runs over the veth pair and through its bandwidth limit; the hosts'
    addresses exist only inside the namespaces."""
    cart, gpu = book.hosts.cart, book.hosts.gpu
    for host in (cart, gpu):
        shown = book.deployment.run(host, ["tc", "-s", "qdisc", "show", "dev", host.interface]).stdout
        assert "tbf" in shown and f"rate {RATE.replace('mbit', 'Mbit')}" in shown, shown
        sent = re.search(r"Sent (\d+) bytes", shown)
        assert sent and int(sent.group(1)) > 0, shown
    link = book.deployment.run(cart, ["ss", "-Htn", "state", "established", "dst", f"{gpu.address}:7447"]).stdout
    assert link.strip(), "the cart router has no connection to the GPU router"
    outside = subprocess.run(["ip", "-o", "addr", "show"], capture_output=True, text=True, check=True).stdout
    assert cart.address not in outside and gpu.address not in outside


def model_swap_and_rollback(book: Runbook) -> dict[str, str]:
    """§7 over the routers, with the cart idle: pack, load and activate on both servers; an operator
    certificate is not an admin one. The rollback comes later, under a running procedure (paused)."""
    d, models = book.deployment, Path(book.deployment.env["gpu"]["BILIVLA_MODELS_DIR"])
    before = {server: book.active(server) for server in SERVERS}
    pack = ["bilivla", "model", "pack", "--backend", "reference", "--name", "bilivla", "--version", "1.3"]
    packed = d.run(book.hosts.gpu, [*pack, "--registry", str(models), "--notes", "deploy check"])
    assert "packed bilivla/1.3" in packed.stdout
    denied = book.bilivla("operator-cli", "model", "activate", "bilivla/1.3", "--server", "gpu-1", "--timeout", "3",
                          check=False)  # fmt: skip
    assert denied.returncode == 1 and "no model server 'gpu-1' answered" in denied.stderr, denied
    for server in SERVERS:
        listing = book.bilivla("admin-ops", "model", "list", "--server", server).stdout
        assert "bilivla/1.3" in listing, listing
        book.bilivla("admin-ops", "model", "load", "bilivla/1.3", "--server", server)
        activated = book.bilivla("admin-ops", "model", "activate", "bilivla/1.3", "--server", server).stdout
        assert "active bilivla/1.3" in activated, activated
        assert book.active(server) == "bilivla/1.3"
    return before


def start_procedure(book: Runbook) -> None:
    """The operator's side: a stage instruction and enable, with the operator's certificate."""
    staged = book.bilivla("operator-cli", "stage", "entry", "--cart-id", CART).stdout
    assert f"{CART}: stage" in staged, staged
    enabled = book.bilivla("operator-cli", "control", "enable", "--cart-id", CART, "--reason", "deploy check").stdout
    book.expect_moving(f"after `control enable` ({enabled.strip()})")
    assert "mode autonomous" in enabled or "mode fallback" in enabled, enabled
    steps = book.edge()[("bilivla_edge_steps_total", ())]
    book.wait(lambda: book.edge()[("bilivla_edge_steps_total", ())] >= steps + 4, 30, "4 model steps")
    book.expect_moving("4 model steps after enable")


def decided_by_model(book: Runbook) -> str:
    """The version named by the decisions the cart receives now (the console's last step)."""

    def named() -> str | None:
        step = book.console()["step"]
        model = step and step["decision"] and step["decision"]["model"]
        return f"{model['name']}/{model['version']}" if model else None

    book.wait(lambda: named() is not None, 20, "a decision at the console")
    version = named()
    assert version is not None
    return version


def rollback_during_a_procedure(book: Runbook, previous: dict[str, str]) -> None:
    """A swap under a moving cart is refused; paused, the rollback goes through; resumed, the cart runs
    on the previous version."""
    assert decided_by_model(book) == "bilivla/1.3"
    book.expect_moving("before a rollback under a moving cart")
    refused = book.bilivla("admin-ops", "model", "rollback", "--server", "gpu-1", check=False)
    assert refused.returncode == 1 and "refused" in refused.stderr, refused
    assert book.active("gpu-1") == "bilivla/1.3"
    paused = book.bilivla("operator-cli", "control", "pause", "--cart-id", CART).stdout
    assert "mode paused" in paused, paused
    moved = book.actions()
    for server in SERVERS:
        rolled = book.bilivla("admin-ops", "model", "rollback", "--server", server).stdout
        assert f"active {previous[server]}" in rolled, rolled
    assert book.actions() == moved, "the cart moved while paused"
    resumed = book.bilivla("operator-cli", "control", "resume", "--cart-id", CART).stdout
    assert "mode autonomous" in resumed, resumed
    book.wait(lambda: decided_by_model(book) == previous["gpu-1"], 20, "decisions of the previous version")


def kill_a_server(book: Runbook) -> dict[str, float]:
    """kill -9 of the server that answers the cart: the cart moves to the other one, loses at most one
    deadline and never faults; BiliVLAServerDown reaches Alertmanager."""
    d = book.deployment
    first = {s: book.answered(s) for s in SERVERS}
    time.sleep(2.0)
    serving = [s for s in SERVERS if book.answered(s) > first[s]]
    assert len(serving) == 1, f"one server answers the cart, not {serving}"
    (killed,) = serving
    (survivor,) = set(SERVERS) - {killed}
    book.expect_moving("before the kill")
    misses = book.fallbacks("deadline_miss") + book.fallbacks("no_server")
    answered = book.answered(survivor)
    service = {"gpu-1": "model-server-1", "gpu-2": "model-server-2"}[killed]
    d.kill(service)
    killed_at = time.monotonic()
    moved_s = book.wait(lambda: book.answered(survivor) >= answered + 5, 30, f"5 decisions from {survivor}")
    book.expect_moving(f"after the kill of {killed}")
    lost = book.fallbacks("deadline_miss") + book.fallbacks("no_server") - misses
    assert lost <= 1, f"{lost} decisions lost to the kill"
    assert not book.edge().get(("bilivla_edge_discarded_replies_total", (("reason", "stale"),)))
    book.wait(lambda: killed not in book.console()["servers"], 15, f"the console to see {killed} gone")
    # §9: the on-call engineer talks to the operator, who pauses while the alert is looked at (and the
    # phantom does not spend the stage's wall-contact budget meanwhile).
    paused = book.bilivla("operator-cli", "control", "pause", "--cart-id", CART).stdout
    assert "mode paused" in paused, paused
    # The alert: pending from the first failed scrape, firing after `for:`, then sent to Alertmanager.
    rules = yaml.safe_load((DEPLOY / "prometheus" / "rules.yml").read_text())
    (rule,) = [r for g in rules["groups"] for r in g["rules"] if r.get("alert") == "BiliVLAServerDown"]
    hold_s = float(rule["for"].removesuffix("s"))
    config = yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())["global"]
    scrape_s = float(config["scrape_interval"].removesuffix("s"))
    evaluation_s = float(config["evaluation_interval"].removesuffix("s"))
    bound_s = hold_s + scrape_s + 2 * evaluation_s + 5  # + 5 s for two loaded cores

    def delivered() -> bool:
        return any(a["labels"].get("server") == killed and a["status"]["state"] == "active"
                   for a in book.alerts("BiliVLAServerDown"))  # fmt: skip

    book.wait(delivered, bound_s + 30, "BiliVLAServerDown at Alertmanager")
    alert_s = time.monotonic() - killed_at
    assert hold_s <= alert_s <= bound_s, f"alert after {alert_s:.1f} s, expected within {hold_s:.0f}–{bound_s:.0f} s"
    assert not [a for a in book.alerts("BiliVLAServerDown") if a["labels"].get("server") == survivor]
    resumed = book.bilivla("operator-cli", "control", "resume", "--cart-id", CART).stdout
    assert "mode autonomous" in resumed or "mode fallback" in resumed, resumed
    return {"moved_s": moved_s, "alert_s": alert_s, "alert_bound_s": bound_s, "lost_decisions": lost}


def cut_the_link(book: Runbook) -> dict[str, float]:
    """The link between the hosts down for 3 s: the edge falls back (backward only, at most
    max_fallback_steps, then a latched fault if the link is still down), and the network comes back by
    itself, no process restarted; a latched fault waits for the operator's reset (DESIGN §4)."""
    d = book.deployment
    running = {name: s.process for name, s in d.services.items() if s.process and s.process.poll() is None}
    live = [server for server in SERVERS if f"model-server-{server[-1]}" in running]
    book.expect_moving("before the link cut")
    misses = book.fallbacks("deadline_miss") + book.fallbacks("no_server")
    actions = book.actions()
    book.hosts.link(up=False)
    cut_at = time.monotonic()
    try:
        fallback_s = book.wait(lambda: book.fallbacks("deadline_miss") + book.fallbacks("no_server") > misses,
                               LINK_CUT_S, "a fallback during the cut")  # fmt: skip
        at_fallback = book.actions()
        time.sleep(max(0.0, LINK_CUT_S - (time.monotonic() - cut_at)))
    finally:
        book.hosts.link(up=True)
    during = book.actions()
    # Before the first miss, the decision in flight when the link went down may still execute (it was
    # answered in time for its own request); from the first miss on, only retreats.
    in_flight = {a: n - actions.get(a, 0) for a, n in at_fallback.items() if n != actions.get(a, 0) and a != "backward"}
    assert sum(in_flight.values()) <= 1, f"before the first miss the cart executed {in_flight}"
    after = {a: n - at_fallback.get(a, 0) for a, n in during.items() if n != at_fallback.get(a, 0)}
    assert set(after) <= {"backward"}, f"after the first miss the cart executed {after}"
    moved = {a: n - actions.get(a, 0) for a, n in during.items() if n != actions.get(a, 0)}
    max_steps = int(re.search(r"max_fallback_steps = (\d+)", (DEPLOY / "cart.example.toml").read_text()).group(1))  # type: ignore[union-attr]
    assert moved.get("backward", 0) <= max_steps
    after_cut = book.mode()
    assert after_cut in (Mode.FALLBACK, Mode.FAULT), after_cut
    edge_log = d.services["edge"].log.read_text(errors="replace")
    # The network recovers by itself: the cart sees a live server again without any restart.
    recovered_s = book.wait(lambda: bool(book.console()["state"]["server_alive"]), 30, "the edge to see a server")
    if book.mode() is Mode.FAULT:
        # The retreats ran out before the link came back: the latch holds, nothing moves, until the
        # operator resets and enables again.
        held = book.actions()
        time.sleep(1.0)
        assert book.actions() == held, "the cart moved in fault"
        assert "fault" in book.console()["state"]["mode"]
        reset = book.bilivla("operator-cli", "control", "reset", "--cart-id", CART).stdout
        assert "mode idle" in reset, reset
        start_procedure(book)
    answered = sum(book.answered(s) for s in live)
    book.wait(lambda: sum(book.answered(s) for s in live) >= answered + 3, 30, "decisions again after the cut")
    assert book.mode() in (Mode.AUTONOMOUS, Mode.FALLBACK)
    for name, process in running.items():
        assert d.services[name].process is process and process.poll() is None, f"{name} was restarted or died"
    return {
        "first_fallback_s": fallback_s,
        "server_seen_again_s": recovered_s,
        "backward_steps": moved.get("backward", 0),
        "latched_fault": float(after_cut is Mode.FAULT),
        "fallback_log_lines": float(edge_log.count("fallback")),
    }


def next_stage(book: Runbook, stage: str) -> None:
    """The procedure moves on (entry → lumen), from the operator's side; each stage has its own
    wall-contact budget (max_wall_contacts_per_stage), which the phantom spends in 10-70 s of running."""
    staged = book.bilivla("operator-cli", "stage", stage, "--cart-id", CART).stdout
    assert f"{CART}: stage" in staged, staged
    book.expect_moving(f"after `stage {stage}`")


def test_the_runbook_on_two_hosts(runbook: Runbook) -> None:
    times = bring_up(runbook)
    check_the_link(runbook)
    previous = model_swap_and_rollback(runbook)
    start_procedure(runbook)
    rollback_during_a_procedure(runbook, previous)
    killed = kill_a_server(runbook)
    next_stage(runbook, "lumen")
    cut = cut_the_link(runbook)
    print(f"\nbring-up: {times}\nkill -9: {killed}\nlink cut: {cut}")
