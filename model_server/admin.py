"""The Zenoh admin front end: ``bilivla/server/<id>/admin/**``, ModelCommand in, ModelStatus out.

The key's last part names the operation for people reading traces (``…/admin/activate``); the
payload's ``op`` is what counts, and a key that names another operation is refused. Queries are read
from a FIFO channel by one thread, so operations run one after another and a long load does not
block Zenoh's own threads; a client waiting on a load should give its query a long timeout.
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
            try:
                self._on_query(query)
            except Exception:
                log.exception("could not answer an admin query")
            finally:
                query.drop()

    def _on_query(self, query: zenoh.Query) -> None:
        payload = query.payload
        try:
            command = pb.ModelCommand.FromString(payload.to_bytes() if payload is not None else b"")
        except DecodeError:
            self._reply(query, pb.ModelStatus(ok=False, error="payload is not a bilivla.v1.ModelCommand"))
            return
        named = str(query.key_expr).rsplit("/", 1)[-1]
        if command.op == pb.MODEL_OP_UNSPECIFIED or named != op_name(command.op):
            error = f"the key names {named!r} but the command is {op_name(command.op)!r}"
            self._reply(query, pb.ModelStatus(ok=False, error=error))
            return
        self._reply(query, self.host.execute(command))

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
