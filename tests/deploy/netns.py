"""Two hosts on one machine: network namespaces ``cart`` and ``gpu`` joined by a veth pair.

Each namespace has its own loopback (so both hosts use the compose files' own ports, 7447 on both) and
one end of the pair with a private address that exists only inside it; a ``tc … tbf`` qdisc limits the
link's bandwidth in both directions (the kernel here has no netem). Names are unique per run
(``bilivla-<pid>-<random>-cart``) and everything is removed on exit, also on failure and Ctrl-C; a run
also removes what a killed earlier run left (its pid is in the names). ``ip netns exec`` bind-mounts
``/etc/netns/<name>/hosts`` over ``/etc/hosts`` for what runs inside: that file is compose's
``extra_hosts``. Needs root (``ip netns``).
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

PREFIX = "bilivla-"
NETNS_ETC = Path("/etc/netns")
SUBNET = "10.47.0"  # a /24 that exists only inside the two namespaces
# The link between the cart and the GPU box: a hospital network's share, well above what a cart needs
# (a 640×480 JPEG of ~40 KB at 2 Hz is under 1 Mbit/s).
RATE = "20mbit"
BURST = "32kbit"
LATENCY = "400ms"


class HostsError(RuntimeError):
    """The namespaces could not be made (not root, no iproute2): the message says what to check."""


@dataclass(frozen=True)
class Host:
    role: str  # "cart" or "gpu"
    netns: str
    interface: str  # its end of the veth pair
    address: str

    def exec_prefix(self) -> list[str]:
        """Run a command inside this host: ``[*host.exec_prefix(), program, …]``."""
        return ["ip", "netns", "exec", self.netns]


def _ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if done.returncode != 0:
        raise HostsError(f"`ip {' '.join(args)}` failed: {done.stderr.strip()}")


def _tc(host: Host, *args: str) -> str:
    done = subprocess.run(["tc", "-n", host.netns, *args], capture_output=True, text=True, timeout=30)
    if done.returncode != 0:
        raise HostsError(f"`tc -n {host.netns} {' '.join(args)}` failed: {done.stderr.strip()}")
    return done.stdout


def namespaces() -> list[str]:
    done = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=30)
    return [line.split()[0] for line in done.stdout.splitlines() if line.strip()]


def remove_namespace(netns: str) -> None:
    """Kill every process inside ``netns`` (its processes only), then delete it and its /etc/netns folder."""
    pids = subprocess.run(["ip", "netns", "pids", netns], capture_output=True, text=True, timeout=30).stdout.split()
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(int(pid), signal.SIGKILL)
    subprocess.run(["ip", "netns", "del", netns], capture_output=True, timeout=30)
    shutil.rmtree(NETNS_ETC / netns, ignore_errors=True)
    with contextlib.suppress(OSError):
        NETNS_ETC.rmdir()  # only when empty: another run may be using it


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def remove_leftovers() -> list[str]:
    """Namespaces of earlier runs whose process is gone (killed before it could clean up)."""
    removed = []
    for netns in namespaces():
        match = re.fullmatch(rf"{PREFIX}(\d+)-[0-9a-f]+-(cart|gpu)", netns)
        if match and not _alive(int(match.group(1))):
            remove_namespace(netns)
            removed.append(netns)
    return removed


@dataclass
class TwoHosts:
    cart: Host
    gpu: Host

    def hosts(self) -> tuple[Host, Host]:
        return self.cart, self.gpu

    def set_extra_hosts(self, host: Host, names: dict[str, str]) -> None:
        """compose's ``extra_hosts`` of everything that runs on ``host``: its /etc/hosts inside."""
        folder = NETNS_ETC / host.netns
        folder.mkdir(parents=True, exist_ok=True)
        lines = ["127.0.0.1 localhost", *(f"{address} {name}" for name, address in sorted(names.items()))]
        (folder / "hosts").write_text("\n".join(lines) + "\n")

    def link(self, up: bool) -> None:
        """Cut (``up=False``) or restore the inter-host link: the cart's end of the pair goes down/up."""
        _ip("-n", self.cart.netns, "link", "set", self.cart.interface, "up" if up else "down")

    def qdisc(self, host: Host) -> str:
        return _tc(host, "qdisc", "show", "dev", host.interface)


@contextlib.contextmanager
def two_hosts() -> Iterator[TwoHosts]:
    """Make the two hosts; remove them (and every process still inside) however the block ends."""
    if os.geteuid() != 0:
        raise HostsError("the deployment check makes network namespaces: run it as root (make deploy-check)")
    if shutil.which("ip") is None or shutil.which("tc") is None:
        raise HostsError("the deployment check needs iproute2 (`ip`, `tc`): apt-get install iproute2")
    remove_leftovers()
    tag = f"{os.getpid()}-{secrets.token_hex(3)}"
    short = secrets.token_hex(3)  # interface names have at most 15 characters
    hosts = TwoHosts(
        cart=Host("cart", f"{PREFIX}{tag}-cart", f"bvc-{short}", f"{SUBNET}.1"),
        gpu=Host("gpu", f"{PREFIX}{tag}-gpu", f"bvg-{short}", f"{SUBNET}.2"),
    )
    made: list[str] = []
    try:
        for host in hosts.hosts():
            _ip("netns", "add", host.netns)
            made.append(host.netns)
        _ip("link", "add", hosts.cart.interface, "type", "veth", "peer", "name", hosts.gpu.interface)
        for host in hosts.hosts():
            _ip("link", "set", host.interface, "netns", host.netns)
            _ip("-n", host.netns, "addr", "add", f"{host.address}/24", "dev", host.interface)
            _ip("-n", host.netns, "link", "set", "lo", "up")
            _ip("-n", host.netns, "link", "set", host.interface, "up")
            _tc(host, "qdisc", "add", "dev", host.interface, "root", "tbf", "rate", RATE, "burst", BURST,
                "latency", LATENCY)  # fmt: skip
        yield hosts
    finally:
        for netns in made:
            remove_namespace(netns)
        # The pair went with its namespaces; wait until the kernel has let the names go.
        end = time.monotonic() + 5
        while any(n in namespaces() for n in made) and time.monotonic() < end:
            time.sleep(0.05)
