"""The Zenoh key space of DESIGN §3, in one place: nothing else builds key strings.

bilivla/infer/<pool>/<server>        edge → a server  queryable (Observation → Decision): each server of a
                                     pool answers on its own key, each cart asks the one assigned to it
bilivla/cart/<cart>/camera           edge → viewers   JPEG preview, dropped when congested
bilivla/cart/<cart>/stage            operator → edge  StageCommand, reliable
bilivla/cart/<cart>/control          operator → edge  Control, reliable
bilivla/cart/<cart>/state            edge → all       EdgeState
bilivla/cart/<cart>/executed         edge → all       ExecutedDecision
bilivla/server/<id>/admin/**         operator → server model commands
bilivla/alive/cart/<id>              liveliness token of a cart
bilivla/alive/server/<id>            liveliness token of a server
bilivla/alive/pool/<pool>/server/<id> a server's membership of a pool (liveliness): what carts balance over
bilivla/alive/pool/<pool>/cart/<id>  a cart's membership of a pool (liveliness): who balances with it
bilivla/sim/<cart>/truth             simulator → demo / evaluation: the phantom's ground truth
bilivla/sim/<cart>/frame-truth       simulator queryable: the ground truth of one camera frame
                                     (``?frame_id=`` or ``?capture_ns=``), for the oracle only
"""

from __future__ import annotations

import re

ROOT = "bilivla"

_ID = re.compile(r"^[A-Za-z0-9_.-]+$")


def _check(kind: str, value: str) -> str:
    if not _ID.match(value):
        raise ValueError(
            f"{kind} id {value!r} may only contain letters, digits, '-', '_' and '.' "
            "(no '/', '*', '$' or spaces: it becomes part of a Zenoh key)"
        )
    return value


def infer(pool: str, server_id: str) -> str:
    """The queryable of one server of a pool."""
    return f"{ROOT}/infer/{_check('pool', pool)}/{_check('server', server_id)}"


def cart(cart_id: str, topic: str) -> str:
    if topic not in ("camera", "stage", "control", "state", "executed"):
        raise ValueError(f"unknown cart topic {topic!r}")
    return f"{ROOT}/cart/{_check('cart', cart_id)}/{topic}"


def camera(cart_id: str) -> str:
    return cart(cart_id, "camera")


def stage(cart_id: str) -> str:
    return cart(cart_id, "stage")


def control(cart_id: str) -> str:
    return cart(cart_id, "control")


def state(cart_id: str) -> str:
    return cart(cart_id, "state")


def executed(cart_id: str) -> str:
    return cart(cart_id, "executed")


def server_admin(server_id: str) -> str:
    return f"{ROOT}/server/{_check('server', server_id)}/admin/**"


def alive_cart(cart_id: str) -> str:
    return f"{ROOT}/alive/cart/{_check('cart', cart_id)}"


def alive_server(server_id: str) -> str:
    return f"{ROOT}/alive/server/{_check('server', server_id)}"


def pool_server(pool: str, server_id: str) -> str:
    return f"{ROOT}/alive/pool/{_check('pool', pool)}/server/{_check('server', server_id)}"


def pool_cart(pool: str, cart_id: str) -> str:
    return f"{ROOT}/alive/pool/{_check('pool', pool)}/cart/{_check('cart', cart_id)}"


def pool_servers(pool: str) -> str:
    """``bilivla/alive/pool/<pool>/server/*``: the servers of a pool."""
    return pool_server(pool, "x").replace("/server/x", "/server/*")


def pool_carts(pool: str) -> str:
    """``bilivla/alive/pool/<pool>/cart/*``: the carts of a pool."""
    return pool_cart(pool, "x").replace("/cart/x", "/cart/*")


def sim_truth(cart_id: str) -> str:
    return f"{ROOT}/sim/{_check('cart', cart_id)}/truth"


def sim_frame_truth(cart_id: str) -> str:
    return f"{ROOT}/sim/{_check('cart', cart_id)}/frame-truth"


ALIVE_SERVERS = f"{ROOT}/alive/server/*"
ALL_CART_STATES = f"{ROOT}/cart/*/state"
ALIVE_CARTS = f"{ROOT}/alive/cart/*"
# Patterns for the routers' access control (apps/acl.py).
EVERYTHING = f"{ROOT}/**"
ALL_POOLS = f"{ROOT}/infer/*/*"
ALL_POOL_SERVERS = f"{ROOT}/alive/pool/*/server/*"
ALL_POOL_CARTS = f"{ROOT}/alive/pool/*/cart/*"
ALL_SERVER_ADMIN = f"{ROOT}/server/*/admin/**"
ALL_ALIVE = f"{ROOT}/alive/**"


def every_cart(topic: str) -> str:
    """``bilivla/cart/*/<topic>``: that topic of every cart."""
    return cart("x", topic).replace("/x/", "/*/")


def every_pool(server_id: str) -> str:
    """``bilivla/infer/*/<server>``: the queryables of one server in every pool."""
    return infer("x", server_id).replace("/infer/x/", "/infer/*/")


def every_pool_server(server_id: str) -> str:
    """``bilivla/alive/pool/*/server/<server>``: one server's membership of every pool."""
    return pool_server("x", server_id).replace("/pool/x/", "/pool/*/")


def every_pool_cart(cart_id: str) -> str:
    """``bilivla/alive/pool/*/cart/<cart>``: one cart's membership of every pool."""
    return pool_cart("x", cart_id).replace("/pool/x/", "/pool/*/")


def last_segment(key: str) -> str:
    """The id at the end of a liveliness key (``bilivla/alive/server/gpu-1`` → ``gpu-1``)."""
    return str(key).rsplit("/", 1)[-1]
