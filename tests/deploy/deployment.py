"""What deploy/cart/compose.yaml and deploy/gpu/compose.yaml run, run on the two hosts of ``netns``.

Every service's command, environment, mounts, ``extra_hosts``, ``depends_on`` order and health check
are read from its compose file (``tests.compose_files``: compose's YAML and interpolation); nothing
here repeats a command. Where this machine differs from a host with Docker, the tables below say how,
and they are the only place that says it (docs/deploy.md §12 lists them):

* ``IMAGES``: the program that stands for an image's entry point;
* ``PROGRAMS``: a program a health check calls that this machine lacks;
* ``IMAGE_PATHS``: a path inside an image and where it is here;
* ``EXTRA_ARGS``, ``SIM_LOAD_ARGS``: what the edge gets on top of its command, and why;
* ``NOT_RUN``: services of the compose files not started here, and why;
* ``prometheus_changes``: the two changes docs/deploy.md tells an engineer to make to
  deploy/prometheus/prometheus.yml for this deployment (a second server, an Alertmanager);
* ``alertmanager``: the one process that is in no compose file (docs/deploy.md §9: "add an
  Alertmanager to page someone"), Debian's prometheus-alertmanager beside Prometheus.

Volumes: a bind mount's host folder is used where it is; a read-only file or folder whose text names a
path inside the container (zenohd's config names /etc/zenoh/certs/…) is copied into the run folder
with those paths replaced by their host paths. Named volumes are folders of the run.
"""

from __future__ import annotations

import contextlib
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import yaml

from apps.demo import SIM_CAN_ARGS
from tests.compose_files import COMPOSE_FILES, ROOT, binds, compose, host_path
from tests.deploy.netns import Host, TwoHosts

VENV_BIN = Path(sys.executable).parent
IMAGES: dict[str, list[str]] = {
    # zenohd is not packaged here: the Python router opens the same JSON5 (tests/deploy/zenohd.py).
    "docker.io/eclipse/zenoh": [sys.executable, "-m", "tests.deploy.zenohd"],
    # ENTRYPOINT ["bilivla"] of both our images: the worktree's editable install.
    "bilivla-edge": [str(VENV_BIN / "bilivla")],
    "bilivla-server": [str(VENV_BIN / "bilivla")],
    # Debian's prometheus package (scripts/install-prometheus.sh).
    "docker.io/prom/prometheus": ["/usr/bin/prometheus"],
}
PROGRAMS: dict[str, list[str]] = {
    # The routers' health check `nc -z HOST PORT` (zenohd's Alpine image has nc; this machine does not).
    "nc": ["bash", "-c", 'exec 3<>"/dev/tcp/$2/$3"', "nc"],
}
IMAGE_PATHS = {"/opt/bilivla": VENV_BIN.parent}  # the images' virtual environment
# The phantom renders inside the edge's process, which here shares two cores with both hosts' processes
# and other work on the machine: a frame 213 ms old latched "camera stale" under the cart's 200 ms at
# load 11 (tests/sim_harness.py found the same). Not solved: since the edge's threads run under
# SCHED_FIFO (services/realtime.py) the heartbeat stalls seen before are gone (none at load 8-11), but
# frames 1061 ms old still latched "camera stale" at load 10 while the cart moved (the phantom renders
# only when the pose changes), so on a busy machine the check can fail there. A cart's camera is a
# capture device; deploy/cart.example.toml is not changed.
SIM_LOAD_ARGS = ["--set", "camera.max_frame_age_s=0.5"]
EXTRA_ARGS: dict[str, tuple[list[str], str]] = {
    "edge": (
        ["--sim", "--set", "can.interface=virtual", *SIM_CAN_ARGS, *SIM_LOAD_ARGS],
        "no camera and no CAN here: the simulated phantom, its drives on the virtual bus in the edge's own "
        "process, with the demo's SDO timing for that (apps/demo.py, SIM_CAN_ARGS) and SIM_LOAD_ARGS",
    ),
}
NOT_RUN = {"grafana": "no Grafana package here; tests/test_monitoring.py checks the metric names its dashboard uses"}
PROFILES = {"second-server"}  # docs/deploy.md §8: `docker compose --profile second-server up -d`
ALERTMANAGER_PORT = 9093


@dataclass
class Service:
    """One service of a compose file as it runs here."""

    host: Host
    name: str
    argv: list[str]
    env: dict[str, str]
    healthcheck: list[str] | None
    depends_on: list[str]
    log: Path
    process: subprocess.Popen[bytes] | None = None
    _out: IO[bytes] | None = field(default=None, repr=False)


def _image_key(image: str) -> str:
    return image.split("@")[0].rsplit(":", 1)[0]


def _replace_paths(text: str, paths: dict[str, str]) -> str:
    """Replace each container path (a whole path component prefix) by its host path, longest first."""
    for inside in sorted(paths, key=len, reverse=True):
        text = re.sub(rf"(?<![\w./-]){re.escape(inside)}(?=/|$|[\s\"',;\]])", paths[inside], text)
    return text


def _mentions(path: Path, inside: list[str]) -> bool:
    try:
        text = path.read_text()
    except (UnicodeDecodeError, OSError):
        return False
    return any(p in text for p in inside)


class Deployment:
    """Starts and stops the compose services on their hosts; see the module docstring."""

    def __init__(self, hosts: TwoHosts, run_dir: Path, env: dict[str, dict[str, str]]) -> None:
        self.hosts = hosts
        self.run_dir = run_dir
        self.env = env  # each host's .env (docs/deploy.md §2): role → settings
        self.services: dict[str, Service] = {}
        self.documents = {role: compose(role, env[role]) for role in COMPOSE_FILES}

    # --- reading the compose files -------------------------------------------------------------------

    def _mounts(self, role: str, name: str, service: dict[str, Any]) -> dict[str, str]:
        """Container path → host path of every volume of ``service``; see the module docstring."""
        compose_file = COMPOSE_FILES[role]
        mounts: dict[str, str] = {}
        read_only: set[str] = set()
        for source, target, ro in binds(service):
            if not source.startswith((".", "/")):  # a named volume
                where = self.run_dir / "volumes" / source
                where.mkdir(parents=True, exist_ok=True)
                mounts[target] = str(where)
            else:
                mounts[target] = str(host_path(compose_file, source))
            if ro:
                read_only.add(target)
        for target in read_only:
            mounts[target] = str(self._materialise(name, Path(mounts[target]), mounts))
        return mounts

    def _materialise(self, name: str, source: Path, mounts: dict[str, str]) -> Path:
        """``source`` itself, or a copy in the run folder when its text names container paths or a
        config change applies to it."""
        others = [p for p in mounts if mounts[p] != str(source)]
        files = [source] if source.is_file() else sorted(p for p in source.rglob("*") if p.is_file())
        changed = [f for f in files if f.name in CONFIG_CHANGES or _mentions(f, others)]
        if not changed:
            return source
        copy = self.run_dir / "files" / name / source.name
        if source.is_dir():
            shutil.copytree(source, copy, dirs_exist_ok=True)
        else:
            copy.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, copy)
        for original in changed:
            target = copy if source.is_file() else copy / original.relative_to(source)
            text = _replace_paths(original.read_text(), {p: mounts[p] for p in others})
            if original.name in CONFIG_CHANGES:
                text = CONFIG_CHANGES[original.name](self, text)
            target.write_text(text)
        return copy

    def _service(self, role: str, name: str, service: dict[str, Any]) -> Service:
        host = self.hosts.cart if role == "cart" else self.hosts.gpu
        mounts = self._mounts(role, name, service)
        paths = {**mounts, **{k: str(v) for k, v in IMAGE_PATHS.items()}}
        entrypoint = service.get("entrypoint")
        command = service.get("command", [])
        command = shlex.split(command) if isinstance(command, str) else list(command)
        argv = list(entrypoint) if entrypoint else list(IMAGES[_image_key(service["image"])])
        argv += command
        if name in EXTRA_ARGS:
            argv += EXTRA_ARGS[name][0]
        argv = [_replace_paths(word, paths) for word in argv]
        environment = {k: _replace_paths(str(v), paths) for k, v in (service.get("environment") or {}).items()}
        # The images put their virtual environment first on PATH (ENV PATH=/opt/bilivla/bin:$PATH).
        env = {"PATH": f"{VENV_BIN}:/usr/sbin:/usr/bin:/sbin:/bin", "HOME": str(self.run_dir), "PYTHONUNBUFFERED": "1"}
        env |= {"PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1", **environment}
        check = (service.get("healthcheck") or {}).get("test")
        healthcheck = None
        if check:
            assert check[0] == "CMD", f"{name}: only CMD health checks are supported, not {check[0]}"
            words = [_replace_paths(word, paths) for word in check[1:]]
            healthcheck = PROGRAMS.get(words[0], [words[0]]) + words[1:]
        return Service(
            host=host,
            name=name,
            argv=argv,
            env=env,
            healthcheck=healthcheck,
            depends_on=sorted(service.get("depends_on") or {}),
            log=self.run_dir / "logs" / f"{name}.log",
        )

    def plan(self, role: str) -> list[Service]:
        """The services of one host in the order ``depends_on`` gives, with its ``extra_hosts`` set."""
        document = self.documents[role]
        wanted = {
            name: s
            for name, s in document["services"].items()
            if name not in NOT_RUN and set(s.get("profiles", [])) <= PROFILES
        }
        names: dict[str, str] = {}
        for s in wanted.values():
            for entry in s.get("extra_hosts", []):
                alias, address = entry.split(":", 1)
                assert names.get(alias, address) == address, f"{alias} means two addresses on {role}"
                names[alias] = address
        self.hosts.set_extra_hosts(self.hosts.cart if role == "cart" else self.hosts.gpu, names)
        ordered: list[str] = []

        def visit(name: str) -> None:
            if name not in ordered:
                for dependency in wanted[name].get("depends_on") or {}:
                    visit(dependency)
                ordered.append(name)

        for name in wanted:
            visit(name)
        return [self._service(role, name, wanted[name]) for name in ordered]

    # --- running ---------------------------------------------------------------------------------------

    def start(self, service: Service, healthy_within_s: float = 90.0) -> None:
        service.log.parent.mkdir(parents=True, exist_ok=True)
        service._out = open(service.log, "ab")  # noqa: SIM115 - closed in stop()
        service.process = subprocess.Popen(
            [*service.host.exec_prefix(), *service.argv],
            env=service.env,
            cwd=self.run_dir,
            stdout=service._out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
        self.services[service.name] = service
        if service.healthcheck is not None:
            self.wait(lambda: self.healthy(service), healthy_within_s, f"{service.name} healthy")

    def healthy(self, service: Service) -> bool:
        assert service.healthcheck is not None and service.process is not None
        if service.process.poll() is not None:
            raise RuntimeError(f"{service.name} exited with {service.process.returncode}: {self.log_tail(service)}")
        done = self.run(service.host, service.healthcheck, env=service.env, check=False, timeout_s=10)
        return done.returncode == 0

    def run(
        self,
        host: Host,
        argv: list[str],
        env: dict[str, str] | None = None,
        check: bool = True,
        timeout_s: float = 60,
    ) -> subprocess.CompletedProcess[str]:
        """Run a command on ``host`` (an operator's or engineer's command) and return what it printed."""
        base = {"PATH": f"{VENV_BIN}:/usr/sbin:/usr/bin:/sbin:/bin", "HOME": str(self.run_dir)}
        done = subprocess.run(
            [*host.exec_prefix(), *argv],
            env={**base, "PYTHONPATH": str(ROOT), **(env or {})},
            cwd=self.run_dir,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
        if check and done.returncode != 0:
            raise AssertionError(f"`{shlex.join(argv)}` on {host.role} exited {done.returncode}: {done.stderr}")
        return done

    @staticmethod
    def wait(predicate: Callable[[], bool], timeout_s: float, what: str, every_s: float = 0.25) -> float:
        start = time.monotonic()
        while not predicate():
            if time.monotonic() - start > timeout_s:
                raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
            time.sleep(every_s)
        return time.monotonic() - start

    def kill(self, name: str) -> None:
        """``kill -9`` of a service's process (no goodbye: its sockets just close)."""
        process = self.services[name].process
        assert process is not None
        os.kill(process.pid, signal.SIGKILL)
        process.wait(timeout=10)

    def stop(self, name: str, timeout_s: float = 15.0) -> None:
        """As compose stops a service: SIGTERM, SIGKILL after the grace period."""
        service = self.services[name]
        process = service.process
        if process is not None and process.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGTERM)
            try:
                process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(process.pid, signal.SIGKILL)
                process.wait(timeout=5)
        if service._out is not None:
            service._out.close()
            service._out = None

    def stop_all(self) -> None:
        for name in reversed(list(self.services)):
            self.stop(name)

    @staticmethod
    def log_tail(service: Service, lines: int = 30) -> str:
        try:
            return "\n".join(service.log.read_text(errors="replace").splitlines()[-lines:])
        except FileNotFoundError:
            return "(no log)"

    # --- what no compose file runs ------------------------------------------------------------------

    def alertmanager(self) -> Service:
        """Debian's prometheus-alertmanager on the GPU box's loopback, no receiver but its own API."""
        config = self.run_dir / "files" / "alertmanager" / "alertmanager.yml"
        config.parent.mkdir(parents=True, exist_ok=True)
        # One receiver without integrations: the check reads the alerts from the API (/api/v2/alerts).
        config.write_text(yaml.safe_dump({"route": {"receiver": "on-call"}, "receivers": [{"name": "on-call"}]}))
        storage = self.run_dir / "volumes" / "alertmanager"
        storage.mkdir(parents=True, exist_ok=True)
        listen = f"127.0.0.1:{ALERTMANAGER_PORT}"
        return Service(
            host=self.hosts.gpu,
            name="alertmanager",
            argv=[
                "prometheus-alertmanager",
                f"--config.file={config}",
                f"--storage.path={storage}",
                f"--web.listen-address={listen}",
                "--cluster.listen-address=",  # one Alertmanager: no gossip port
            ],
            env={"PATH": "/usr/bin:/bin"},
            healthcheck=["wget", "-q", "--spider", f"http://{listen}/-/ready"],
            depends_on=[],
            log=self.run_dir / "logs" / "alertmanager.log",
        )


def _prometheus_changes(deployment: Deployment, text: str) -> str:
    """docs/deploy.md §8 (a `bilivla-server` target for gpu-2) and §9 (an Alertmanager under `alerting:`)."""
    config = yaml.safe_load(text)
    (servers,) = [job for job in config["scrape_configs"] if job["job_name"] == "bilivla-server"]
    servers["static_configs"].append({"targets": ["gpu-2:9112"], "labels": {"server": "gpu-2"}})
    config["alerting"] = {"alertmanagers": [{"static_configs": [{"targets": [f"127.0.0.1:{ALERTMANAGER_PORT}"]}]}]}
    return str(yaml.safe_dump(config, sort_keys=False))


CONFIG_CHANGES: dict[str, Callable[[Deployment, str], str]] = {"prometheus.yml": _prometheus_changes}


@contextlib.contextmanager
def deployed(hosts: TwoHosts, run_dir: Path, env: dict[str, dict[str, str]]) -> Iterator[Deployment]:
    deployment = Deployment(hosts, run_dir, env)
    try:
        yield deployment
    finally:
        deployment.stop_all()
