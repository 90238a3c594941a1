"""The Zenoh admin front end: ``bilivla/server/<id>/admin/**``, ModelCommand in, ModelStatus out.

The key's last part names the operation for people reading traces (``…/admin/activate``); the
payload's ``op`` is what counts, and a key that names another operation is refused. Queries are read
from a FIFO channel by one thread: list and status are answered there at once, every other operation
in a thread of its own, so a status or a rollback never waits behind a load (``ModelHost`` serialises
what must be). Every query gets a reply, a refusal with its reason when anything fails; a client
waiting on a load should give its query a long timeout.
Access control (who may send these) is the router's ACL (the deployment's zenohd config).
"""

from __future__ import annotations

import logging
import threading

import zenoh
from google.protobuf.message import DecodeError

from model_server.models import ModelHost
from protos import pb
from services import keys

log = logging.getLogger(__name__)


def op_name(op: int) -> str:
    return pb.ModelOp.Name(op).removeprefix("MODEL_OP_").lower()


class AdminFrontend:
    def __init__(self, session: zenoh.Session, host: ModelHost, server_id: str) -> None:
        self.host = host
        self._queryable = session.declare_queryable(keys.server_admin(server_id), complete=True)
        self._channel = self._queryable.handler
        self._thread = threading.Thread(target=self._receive, name="zenoh-admin", daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        while True:
            try:
                query = self._channel.recv()
            except zenoh.ZError:  # undeclared
                return
            command = self._command(query)
            if command is None or command.op in (pb.MODEL_OP_LIST, pb.MODEL_OP_STATUS):
                self._answer(query, command)
            else:
                worker = threading.Thread(target=self._answer, args=(query, command), name="zenoh-admin-op")
                worker.daemon = True
                worker.start()

    def _command(self, query: zenoh.Query) -> pb.ModelCommand | None:
        """The query's command, or None after replying to one that is not a valid command."""
        payload = query.payload
        try:
            command = pb.ModelCommand.FromString(payload.to_bytes() if payload is not None else b"")
        except DecodeError:
            self._reply(query, pb.ModelStatus(ok=False, error="payload is not a bilivla.v1.ModelCommand"))
            query.drop()
            return None
        named = str(query.key_expr).rsplit("/", 1)[-1]
        if command.op == pb.MODEL_OP_UNSPECIFIED or named != op_name(command.op):
            error = f"the key names {named!r} but the command is {op_name(command.op)!r}"
            self._reply(query, pb.ModelStatus(ok=False, error=error))
            query.drop()
            return None
        return command

    def _answer(self, query: zenoh.Query, command: pb.ModelCommand | None) -> None:
        if command is None:
            return
        try:
            status = self.host.execute(command)
        except Exception as exc:  # ModelHost refuses what it knows; anything else is still answered
            log.exception("could not execute an admin command")
            status = pb.ModelStatus(ok=False, error=f"{type(exc).__name__}: {exc}")
        try:
            self._reply(query, status)
        except Exception:
            log.exception("could not reply to an admin query")
        finally:
            query.drop()

    @staticmethod
    def _reply(query: zenoh.Query, status: pb.ModelStatus) -> None:
        query.reply(query.key_expr, status.SerializeToString())

    def close(self) -> None:
        self._queryable.undeclare()
        self._thread.join(timeout=5.0)


def admin_key(server_id: str, op: int) -> str:
    """The key an operator queries for ``op`` on ``server_id``."""
    return keys.server_admin(server_id).removesuffix("**") + op_name(op)


def send_command(
    session: zenoh.Session, server_id: str, command: pb.ModelCommand, timeout_s: float = 600.0
) -> pb.ModelStatus:
    """Ask one server; raises ``TimeoutError`` when no server ``server_id`` answers (Zenoh ends a query
    without a matching queryable at once, so "not running or not connected" is reported quickly)."""
    replies = session.get(admin_key(server_id, command.op), payload=command.SerializeToString(), timeout=timeout_s)
    for reply in replies:
        if reply.ok is not None:
            return pb.ModelStatus.FromString(reply.ok.payload.to_bytes())
        error = reply.err.payload.to_string() if reply.err is not None else "an error reply"
        raise RuntimeError(f"server {server_id} answered with {error}")
    raise TimeoutError(
        f"no model server {server_id!r} answered on {admin_key(server_id, command.op)} within {timeout_s:g} s: "
        "is it running and connected to this Zenoh network?"
    )
