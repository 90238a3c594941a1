"""A socketcand server for a bus of this process, so a CANopen master in another process can reach
the simulated drives.

python-can's ``virtual`` bus joins buses within one process only, and vcan is not available on these
machines. The safety test that matters, though ("kill the edge process and the drives stop on their
own"), needs the master in a process of its own. ``SocketcandGateway`` serves a python-can bus of this
process (by default the ``virtual`` bus the ``SimulatedCart`` sits on) over TCP with socketcand's
protocol, so python-can's ``socketcand`` interface, and with it ``CanopenMotorBus`` with
``interface = "socketcand"``, connects to it as it would to socketcand on a CAN host. When that process
dies, the kernel closes its socket and its frames stop, exactly like a master cut off the bus.

The protocol subset served (what python-can's client uses; socketcand's raw mode)::

    server: < hi >                            on connect
    client: < open CHANNEL >      server: < ok >    (or < error … > for another channel)
    client: < rawmode >           server: < ok >
    server: < frame ID SECS.USECS DATA >      every frame on the bus; ID 3 hex digits (11-bit)
                                              or 8 (29-bit), DATA contiguous hex, maybe empty
    client: < send ID LEN B0 B1 … >           put a frame on the bus (LEN and bytes in hex)

Every client sees every frame of the bus and of the other clients, as nodes on one CAN bus do; its
own frames are not echoed back (socketcand's raw CAN socket does not either). Frames that arrive in
the ``HANDSHAKE_GRACE_S`` after a client's ``< rawmode >`` are not sent to it until it sends a frame
itself: python-can's client reads the ``< ok >`` with a single ``recv`` and compares it exactly, so a
frame glued to it would fail the handshake (as it can with socketcand itself). A client that stops
reading (a frozen edge) loses its own frames once its queue is full, and stalls nothing else.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import select
import socket
import threading
import time
from types import TracebackType

import can

from services.realtime import make_current_thread_realtime

log = logging.getLogger(__name__)

# After "< rawmode >", how long a client that has not sent anything yet gets no frames.
HANDSHAKE_GRACE_S = 0.1
_POLL_S = 0.05  # how often the threads look at the stop flag


def frame_line(msg: can.Message) -> str:
    """A received frame in socketcand's raw-mode format."""
    can_id = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    secs, usecs = divmod(round(msg.timestamp * 1_000_000), 1_000_000)
    return f"< frame {can_id} {secs}.{usecs:06d} {bytes(msg.data).hex().upper()} >"


def parse_send(arguments: str) -> can.Message:
    """The frame of a ``< send ID LEN B0 … >`` command (without ``send``). Raises ``ValueError``."""
    words = arguments.split()
    if len(words) < 2:
        raise ValueError("expected '< send ID LEN DATA… >'")
    length = int(words[1], 16)
    data = bytes(int(b, 16) for b in words[2:])
    if length != len(data) or length > 8:
        raise ValueError(f"length {length} does not match {len(data)} data bytes")
    return can.Message(arbitration_id=int(words[0], 16), is_extended_id=len(words[0]) > 3, data=data, dlc=length)


class _Client:
    """One socketcand connection. What the gateway writes to it is queued (``OUTBOX_LINES`` at most) and
    sent by a writer thread of its own, so that a client that stops reading (a frozen edge) loses its own
    frames, as a CAN controller that is not read overruns, and never stalls the bus or the others."""

    OUTBOX_LINES = 20_000  # ~30 s of this cart's traffic

    def __init__(self, sock: socket.socket, address: tuple[str, int]) -> None:
        self.sock = sock
        self.address = address
        self.opened = False
        self.raw_since: float | None = None  # time.monotonic() of "< rawmode >"
        self.has_sent = False
        self.alive = True
        self.dropped = 0  # lines not sent because the client did not read them
        self._outbox: collections.deque[str] = collections.deque()
        self._ready = threading.Condition()

    def wants_frames(self) -> bool:
        if self.raw_since is None or not self.alive:
            return False
        return self.has_sent or time.monotonic() - self.raw_since >= HANDSHAKE_GRACE_S

    def write(self, line: str) -> None:
        with self._ready:
            if len(self._outbox) >= self.OUTBOX_LINES:
                if not self.dropped:
                    log.warning("CAN gateway: %s:%d does not read its frames; dropping them", *self.address)
                self.dropped += 1
                return
            self._outbox.append(line)
            self._ready.notify()

    def run_writer(self) -> None:
        """Send what is queued, in order, several lines per segment when they pile up."""
        while self.alive:
            with self._ready:
                if not self._outbox:
                    self._ready.wait(timeout=_POLL_S)
                lines = "".join(self._outbox)
                self._outbox.clear()
            if not lines:
                continue
            try:
                self.sock.sendall(lines.encode("ascii"))
            except OSError:
                self.alive = False

    def hang_up(self) -> None:
        self.alive = False
        with self._ready:
            self._ready.notify_all()


class SocketcandGateway:
    """Serve ``channel`` (a python-can ``virtual`` bus of this process, or ``bus``) to socketcand
    clients on ``host:port``; ``port = 0`` picks a free one (read ``port`` after ``start()``)."""

    def __init__(
        self,
        channel: str,
        host: str = "127.0.0.1",
        port: int = 0,
        bus: can.BusABC | None = None,
        *,
        realtime_priority: int = 30,
    ) -> None:
        self.channel = channel
        # SCHED_FIFO priority of the forwarding threads: they stand in for the wire (0: normal).
        self.realtime_priority = realtime_priority
        self.host = host
        self._requested_port = port
        self._given_bus = bus
        self._bus: can.BusABC | None = None
        self._server: socket.socket | None = None
        self._clients: list[_Client] = []
        self._clients_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []  # accept and bus threads
        self._client_threads: list[threading.Thread] = []  # guarded by _clients_lock

    @property
    def port(self) -> int:
        """The TCP port clients connect to. Raises ``RuntimeError`` before ``start()``."""
        if self._server is None:
            raise RuntimeError("the gateway is not started")
        return int(self._server.getsockname()[1])

    def start(self) -> None:
        """Listen and forward. Raises ``OSError`` when the port cannot be bound."""
        from can.interfaces.virtual import VirtualBus

        self._server = socket.create_server((self.host, self._requested_port))
        self._server.settimeout(_POLL_S)
        self._bus = self._given_bus or VirtualBus(channel=self.channel)
        self._stop.clear()
        for target, name in ((self._accept, "accept"), (self._forward_bus, "bus")):
            thread = threading.Thread(target=target, name=f"can-gateway-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)
        log.info("CAN gateway: socketcand for %r on %s:%d", self.channel, self.host, self.port)

    def stop(self) -> None:
        """Close every connection and stop; the bus is shut down unless it was given. Idempotent."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)  # no new clients after this
        self._threads = []
        with self._clients_lock:
            clients, self._clients = self._clients, []
            client_threads, self._client_threads = self._client_threads, []
        for client in clients:
            self._hang_up(client)
        for thread in client_threads:
            thread.join(timeout=2.0)
        if self._server is not None:
            self._server.close()
            self._server = None
        bus, self._bus = self._bus, None
        if bus is not None and bus is not self._given_bus:
            bus.shutdown()

    @property
    def client_count(self) -> int:
        with self._clients_lock:
            return sum(1 for c in self._clients if c.alive)

    # -- threads -----------------------------------------------------------------------------------

    def _accept(self) -> None:
        assert self._server is not None
        while not self._stop.is_set():
            try:
                sock, address = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            sock.settimeout(None)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # one small frame per segment
            client = _Client(sock, address)
            thread = threading.Thread(target=self._serve, args=(client,), name="can-gateway-client", daemon=True)
            with self._clients_lock:
                self._clients.append(client)
                self._client_threads.append(thread)
            thread.start()

    def _forward_bus(self) -> None:
        """Frames of the bus → every raw-mode client."""
        make_current_thread_realtime(self.realtime_priority, "the CAN gateway's bus thread")
        bus = self._bus
        assert bus is not None
        while not self._stop.is_set():
            try:
                msg = bus.recv(timeout=_POLL_S)
            except can.CanError:
                return  # the bus was shut down under us
            if msg is None or msg.is_error_frame or msg.is_remote_frame:
                continue
            self._broadcast(frame_line(msg), sender=None)

    def _serve(self, client: _Client) -> None:
        """One client's commands, until it hangs up (or dies: the kernel closes its socket)."""
        make_current_thread_realtime(self.realtime_priority, "the CAN gateway's client thread")
        writer = threading.Thread(target=client.run_writer, name="can-gateway-writer", daemon=True)
        writer.start()
        client.write("< hi >")
        pending = ""
        try:
            while not self._stop.is_set() and client.alive:
                readable, _, _ = select.select([client.sock], [], [], _POLL_S)
                if not readable:
                    continue
                chunk = client.sock.recv(4096)
                if not chunk:
                    break
                pending += chunk.decode("ascii", errors="replace")
                while (start := pending.find("<")) != -1 and (end := pending.find(">", start)) != -1:
                    command, pending = pending[start + 1 : end].strip(), pending[end + 1 :]
                    self._handle(client, command)
        except (OSError, ValueError):
            pass  # a reset connection is a client that went away
        finally:
            with self._clients_lock:
                if client in self._clients:
                    self._clients.remove(client)
            self._hang_up(client)

    def _handle(self, client: _Client, command: str) -> None:
        word, _, arguments = command.partition(" ")
        if word == "open":
            if arguments.strip() != self.channel:
                client.write(f"< error no bus {arguments.strip()!r} here, only {self.channel!r} >")
                return
            client.opened = True
            client.write("< ok >")
        elif word == "rawmode" and client.opened:
            client.raw_since = time.monotonic()
            client.write("< ok >")
        elif word == "send" and client.opened:
            try:
                msg = parse_send(arguments)
            except ValueError as exc:
                client.write(f"< error {exc} >")
                return
            client.has_sent = True
            bus = self._bus
            if bus is None:
                return
            try:
                bus.send(msg)
            except can.CanError as exc:  # e.g. a virtual bus whose receivers' queues are full
                client.write(f"< error {exc} >")
                return
            msg.timestamp = time.time()
            self._broadcast(frame_line(msg), sender=client)
        elif word == "echo":
            client.write("< echo >")
        else:
            client.write(f"< error unsupported command {word!r} >")

    def _broadcast(self, line: str, sender: _Client | None) -> None:
        with self._clients_lock:
            clients = [c for c in self._clients if c is not sender]
        for client in clients:
            if client.wants_frames():
                client.write(line)

    @staticmethod
    def _hang_up(client: _Client) -> None:
        client.hang_up()
        with contextlib.suppress(OSError):
            client.sock.shutdown(socket.SHUT_RDWR)
        client.sock.close()

    def __enter__(self) -> SocketcandGateway:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
