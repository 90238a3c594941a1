"""The routers' access-control policy, generated from the identities a deployment has issued.

Zenoh's routers match a peer's certificate common name (``<role>-<id>``, ``apps/certs.py``) against the
subjects of their ``access_control`` section, deny by default. Roles that act on every cart or server
(operators, admins, routers) get one policy each; every cart and every server gets rules naming its own
id, so that none can speak for another:

* ``edge-<cart>`` publishes only its own cart's state, executed decisions and camera, listens only to
  its own stage and control, declares only its own liveliness tokens (``bilivla/alive/cart/<cart>`` and
  its pool membership ``bilivla/alive/pool/*/cart/<cart>``), queries the pools' servers
  (``bilivla/infer/*/*``) and watches the servers' and the pools' liveliness;
* ``server-<id>`` declares and answers only its own queryables of the pools (``bilivla/infer/*/<id>``)
  and its own ``bilivla/server/<id>/admin/**``, declares only its own ``bilivla/alive/server/<id>`` and
  ``bilivla/alive/pool/*/server/<id>``, and watches the carts' states (the activation guard). So no
  server can answer for another, nor claim another's place in a pool and with it its carts;
* operators publish stage and control of any cart and watch states, decisions, camera and liveliness;
  admins query every server's admin keys; routers relay everything to each other.

Flows are the router's: ``ingress`` is what a subject sends into the router, ``egress`` what the router
sends to it. A client also needs the egress of the declarations it matches (a querier only asks where
a queryable is declared; a publisher only sends where a subscriber is declared).
``access_control(identities)`` is the whole section; ``write_router_configs`` puts it into zenohd
config files (JSON with ``//`` comment lines), leaving everything else in them as it was.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from services import keys

# Messages a policy rule can name (Zenoh's access-control vocabulary).
_ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]


def _rule(rule_id: str, messages: list[str], flow: str | list[str], key_exprs: list[str]) -> dict[str, Any]:
    flows = [flow] if isinstance(flow, str) else flow
    return {"id": rule_id, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": key_exprs}


def _cart_rules(cart: str) -> list[dict[str, Any]]:
    own = [keys.state(cart), keys.executed(cart), keys.camera(cart)]
    commands = [keys.stage(cart), keys.control(cart)]
    name = f"edge-{cart}"
    return [
        _rule(f"{name}-sends", ["put"], "ingress", own),
        _rule(f"{name}-asks", ["query"], "ingress", [keys.ALL_POOLS]),
        _rule(f"{name}-listens", ["declare_subscriber"], "ingress", commands),
        _rule(f"{name}-hears", ["put"], "egress", commands),
        _rule(f"{name}-answered", ["reply"], "egress", [keys.ALL_POOLS]),
        _rule(f"{name}-alive", ["liveliness_token"], "ingress", [keys.alive_cart(cart), keys.every_pool_cart(cart)]),
        _rule(f"{name}-sees-servers", ["declare_queryable"], "egress", [keys.ALL_POOLS]),
        _rule(f"{name}-sees-watchers", ["declare_subscriber"], "egress", own),
    ]


def _server_rules(server: str) -> list[dict[str, Any]]:
    serves = [keys.every_pool(server), keys.server_admin(server)]
    name = f"server-{server}"
    alive = [keys.alive_server(server), keys.every_pool_server(server)]
    return [
        _rule(f"{name}-serves", ["declare_queryable"], "ingress", serves),
        _rule(f"{name}-replies", ["reply"], "ingress", serves),
        _rule(f"{name}-is-asked", ["query"], "egress", serves),
        _rule(f"{name}-alive", ["liveliness_token"], "ingress", alive),
    ]


def _shared_rules() -> list[dict[str, Any]]:
    """Rules of whole roles: routers, operators, admins, and what every edge or server does alike."""
    cart_out = [keys.every_cart("state"), keys.every_cart("executed"), keys.every_cart("camera")]
    commands = [keys.every_cart("stage"), keys.every_cart("control")]
    membership = [keys.ALIVE_SERVERS, keys.ALL_POOL_SERVERS, keys.ALL_POOL_CARTS]
    return [
        _rule("router-link", _ALL_MESSAGES, ["ingress", "egress"], [keys.EVERYTHING]),
        _rule("edge-watches-servers", ["liveliness_token"], "egress", membership),
        _rule(
            "edge-watches-servers-declare",
            ["declare_liveliness_subscriber", "liveliness_query"],
            "ingress",
            membership,
        ),
        _rule("server-watches-carts", ["declare_subscriber"], "ingress", [keys.ALL_CART_STATES]),
        _rule("server-hears-carts", ["put"], "egress", [keys.ALL_CART_STATES]),
        _rule("operator-commands", ["put"], "ingress", commands),
        _rule("operator-watches", ["declare_subscriber"], "ingress", cart_out),
        _rule("operator-sees", ["put"], "egress", cart_out),
        _rule(
            "operator-liveliness", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", [keys.ALL_ALIVE]
        ),
        _rule("operator-liveliness-seen", ["liveliness_token"], "egress", [keys.ALL_ALIVE]),
        _rule("operator-sees-carts", ["declare_subscriber"], "egress", commands),
        _rule("admin-asks", ["query"], "ingress", [keys.ALL_SERVER_ADMIN]),
        _rule("admin-answered", ["reply"], "egress", [keys.ALL_SERVER_ADMIN]),
        _rule("admin-sees-servers", ["declare_queryable"], "egress", [keys.ALL_SERVER_ADMIN]),
    ]


def access_control(identities: Iterable[tuple[str, str]]) -> dict[str, Any]:
    """The ``access_control`` section for (role, id) pairs; ``operator`` covers admins too (an admin is
    also an operator). Raises ``ValueError`` for an id the key space refuses."""
    by_role: dict[str, list[str]] = {}
    for role, name in sorted(set(identities)):
        by_role.setdefault(role, []).append(name)
    rules = _shared_rules()
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def subject(subject_id: str, names: Sequence[str], rule_ids: list[str]) -> None:
        if names:
            subjects.append({"id": subject_id, "cert_common_names": list(names)})
            policies.append({"id": subject_id, "rules": rule_ids, "subjects": [subject_id]})

    shared = [r["id"] for r in rules]
    subject("routers", [f"router-{n}" for n in by_role.get("router", [])], ["router-link"])
    for cart in by_role.get("edge", []):
        own = _cart_rules(cart)
        rules += own
        watch = [i for i in shared if i.startswith("edge-watches")]
        subject(f"edge-{cart}", [f"edge-{cart}"], [r["id"] for r in own] + watch)
    for server in by_role.get("server", []):
        own = _server_rules(server)
        rules += own
        watch = [i for i in shared if i.startswith("server-")]
        subject(f"server-{server}", [f"server-{server}"], [r["id"] for r in own] + watch)
    operators = [f"operator-{n}" for n in by_role.get("operator", [])] + [
        f"admin-{n}" for n in by_role.get("admin", [])
    ]
    subject("operators", operators, [i for i in shared if i.startswith("operator-")])
    subject("admins", [f"admin-{n}" for n in by_role.get("admin", [])], [i for i in shared if i.startswith("admin-")])
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def read_json5(path: Path) -> tuple[list[str], dict[str, Any]]:
    """A config file of ours: its leading ``//`` comment lines and the JSON after them."""
    lines = path.read_text().splitlines()
    comments = [line for line in lines if line.lstrip().startswith("//")]
    body: dict[str, Any] = json.loads("\n".join(line for line in lines if not line.lstrip().startswith("//")))
    return comments, body


def write_router_configs(paths: Iterable[Path], section: dict[str, Any]) -> list[Path]:
    """Replace the ``access_control`` section of each zenohd config; returns the files rewritten."""
    written = []
    for path in paths:
        comments, body = read_json5(path)
        body["access_control"] = section
        path.write_text("\n".join([*comments, json.dumps(body, indent=2, ensure_ascii=False)]) + "\n")
        written.append(path)
    return written
