"""Which server of a pool carries which cart: one deterministic assignment every cart computes alike.

Each model server of a pool answers on its own key (``bilivla/infer/<pool>/<server>``) and says it is in
the pool with a liveliness token (``bilivla/alive/pool/<pool>/server/<id>``); each cart says so with its
own (``…/cart/<id>``). From that membership, and nothing else, every cart computes the same assignment
(``assign``): the carts in the order of their ids, each taking, among the servers with a place left, the
one that ranks highest for it by rendezvous hashing. Places are shared out so that each server carries
⌊N/M⌋ or ⌈N/M⌉ of N carts. Nobody arbitrates: no broker, no registry process, no election. A cart keeps
its server while the membership does not change (its prefix and cache stay warm), a joining server takes
its share as soon as its token is seen, and a lost server's carts move with the liveliness "gone" (about
6 ms after its process dies; a frozen one is caught by the decision deadline and the lease).

Why this rather than servers advertising their load and carts choosing the least loaded: a load figure is
stale by the time carts act on it, so carts that read it together all pick the same server and move
again; an assignment computed from one membership view has no such race, and its only transient is two
carts seeing a change a few milliseconds apart (each server then briefly carries one cart more or less).
"""

from __future__ import annotations

import functools
import hashlib
import logging
import threading
from collections.abc import Callable, Iterable, Mapping
from types import MappingProxyType

import zenoh

from services import keys

log = logging.getLogger(__name__)


def _rank(cart_id: str, server_id: str) -> bytes:
    """Rendezvous weight of a (cart, server) pair: the same in every process (not Python's salted hash)."""
    return hashlib.blake2b(f"{cart_id}\0{server_id}".encode(), digest_size=8).digest()


def assign(carts: Iterable[str], servers: Iterable[str]) -> dict[str, str]:
    """cart → server for the whole pool. Each server carries ⌊N/M⌋ or ⌈N/M⌉ carts; the servers that
    carry one more are the first ``N mod M`` in id order. Empty when there is no server."""
    cart_ids, server_ids = sorted(set(carts)), sorted(set(servers))
    if not server_ids:
        return {}
    share, extra = divmod(len(cart_ids), len(server_ids))
    places = {server: share + (1 if i < extra else 0) for i, server in enumerate(server_ids)}
    assigned: dict[str, str] = {}
    for cart in cart_ids:
        server = max((s for s in server_ids if places[s] > 0), key=lambda s: _rank(cart, s))
        places[server] -= 1
        assigned[cart] = server
    return assigned


def server_for(cart_id: str, carts: Iterable[str], servers: Iterable[str]) -> str | None:
    """The server that carries ``cart_id`` (counted in the pool even before its own token is seen).
    Asked on every request: the assignment of one membership is computed once and kept (a few of them)."""
    return _assigned(frozenset({*carts, cart_id}), frozenset(servers)).get(cart_id)


@functools.lru_cache(maxsize=16)
def _assigned(carts: frozenset[str], servers: frozenset[str]) -> Mapping[str, str]:
    return MappingProxyType(assign(carts, servers))  # shared between callers: read-only


class Members:
    """The ids whose liveliness tokens match ``pattern`` (the last key segment), kept current by Zenoh;
    ``on_change(kind, id, members)`` is told of every change (on Zenoh's thread: keep it short)."""

    def __init__(
        self,
        session: zenoh.Session,
        pattern: str,
        on_change: Callable[[zenoh.SampleKind, str, frozenset[str]], None] | None = None,
    ) -> None:
        self._members: frozenset[str] = frozenset()
        self._lock = threading.Lock()
        self._on_change = on_change
        self._subscriber: zenoh.Subscriber[None] | None = session.liveliness().declare_subscriber(
            pattern, self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        member = keys.last_segment(str(sample.key_expr))
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._members = self._members | {member}
            else:
                self._members = self._members - {member}
            members = self._members
        if self._on_change is not None:
            self._on_change(sample.kind, member, members)

    @property
    def members(self) -> frozenset[str]:
        with self._lock:
            return self._members

    def close(self) -> None:
        """Undeclare the subscriber (again: nothing)."""
        subscriber, self._subscriber = self._subscriber, None
        if subscriber is not None:
            subscriber.undeclare()
