"""Starting and stopping our own processes (router, model server, edge) for the demo and the tests.

Children run ``python -m apps.cli …`` in their own process group; ``ProcessGroup.stop_all`` sends
SIGINT (a clean Zenoh close), then SIGKILL to whatever is still there, so Ctrl-C leaves nothing running.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import IO


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def port_or_free(port: int, what: str) -> int:
    """``port`` when it is free on 127.0.0.1, a free one for 0. Raises ``ValueError`` when it is taken:
    a router started there would fail while another (say a demo's) answers in its place."""
    if not port:
        return free_port()
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            raise ValueError(
                f"{what} port {port} is in use (another demo or evaluation?): choose another or leave it out "
                "for a free one"
            ) from exc
    return port


def wait_port(port: int, timeout_s: float = 10.0, process: subprocess.Popen[bytes] | None = None) -> None:
    """Wait until something accepts TCP on 127.0.0.1:port. Raises ``TimeoutError``."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if process is not None and process.poll() is not None:
            raise RuntimeError(f"process exited with {process.returncode} before listening on port {port}")
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout_s:.0f} s")


class ProcessGroup:
    """Our child processes by name. Their output goes to ``<log_dir>/<name>.log``; without a ``log_dir``
    it is dropped, or with ``inherit_output`` goes where this process's own goes."""

    def __init__(self, log_dir: Path | None = None, inherit_output: bool = False) -> None:
        self.log_dir = log_dir
        self.inherit_output = inherit_output
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        if log_dir is not None:
            log_dir.mkdir(parents=True, exist_ok=True)
            (log_dir / "pids").write_text("")
        self._logs: list[IO[bytes]] = []

    def start(self, name: str, args: list[str]) -> subprocess.Popen[bytes]:
        """Start ``python -m apps.cli ARGS`` named ``name``; its output goes to ``<log_dir>/<name>.log``."""
        out: int | IO[bytes] | None = None if self.inherit_output else subprocess.DEVNULL
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            out = open(self.log_dir / f"{name}.log", "wb")  # noqa: SIM115 - closed in stop_all
            self._logs.append(out)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        proc = subprocess.Popen(
            [sys.executable, "-m", "apps.cli", *args],
            stdout=out,
            stderr=None if out is None else subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env=env,
        )
        self.procs[name] = proc
        if self.log_dir is not None:
            # Which processes are ours, for an operator (and the tests) to check nothing is left.
            with open(self.log_dir / "pids", "a") as pids:
                pids.write(f"{name} {proc.pid}\n")
        return proc

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        proc = self.procs[name]
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        proc.wait(timeout=10)

    def stop(self, name: str, timeout_s: float = 5.0) -> int | None:
        proc = self.procs.get(name)
        if proc is None or proc.poll() is not None:
            return None if proc is None else proc.returncode
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGINT)
        try:
            return proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            return proc.wait(timeout=5)

    def stop_all(self) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name)
        for log in self._logs:
            log.close()
        self._logs.clear()

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop_all()
