"""Who may do what on a run's keys: one grant per principal, and the Zenoh access-control rules that
enforce them in the router (docs/security.md).

A principal is a process identity: ``plant``, ``bridge``, ``recorder``, ``viewer``, ``dso``,
``launcher``, ``operator`` and ``agent-<DG>`` for every converter. Its grant lists the keys (relative to
``gs/<run>/``) it may put, subscribe to, query and serve. On top of its grant every principal may
put its own events (``events/<role>/<ident>``), declare its own liveliness token
(``alive/<role>/<ident>``), watch the run's liveliness and hear the run's ``control`` key.
Everything else is denied: the router drops it before it reaches anyone.

The same rules serve both ways of telling principals apart: by user name (the per-run
user/password authentication of a local run) and by certificate common name (a TLS deployment).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from gridswarm.bridge.keys import Keys

AGENT_PREFIX = "agent-"


@dataclass(frozen=True)
class Grant:
    """What one principal may do, as key expressions relative to ``gs/<run>/``."""

    role: str  # the Role.role of its process ("agent" for agent-DG3)
    ident: str  # its Role.ident ("DG3")
    publish: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()


def agent_principal(dg: str) -> str:
    return f"{AGENT_PREFIX}{dg}"


def grants(agents: list[str] | tuple[str, ...], has_dso: bool) -> dict[str, Grant]:
    """The grant of every principal of a run with converters ``agents`` (and a DSO if ``has_dso``)."""
    g = {
        "plant": Grant(
            "plant",
            "plant",
            publish=("plant/meas/*", "plant/clock", "plant/profile"),
            subscribe=("plant/cmd/*", "bridge/tick/plant"),
            serve=("plant/breaker",),
        ),
        "bridge": Grant(
            "bridge",
            "bridge",
            publish=("link/*/*", "bridge/**"),
            subscribe=("plant/clock", "agent/*/out", "dso/out"),
            serve=("admin/links",),
        ),
        "recorder": Grant("recorder", "recorder", subscribe=("**",)),
        # The live view (`gridswarm run --view`): it watches, and puts nothing but its own events.
        "viewer": Grant("viewer", "viewer", subscribe=("**",)),
        # The launcher of a local run watches it and ends it; it operates nothing.
        "launcher": Grant("launcher", "launcher", publish=("control",), subscribe=("**",)),
        # A person at the controls: links (`gridswarm links`), manual breaker operations, stop.
        "operator": Grant(
            "operator", "operator", publish=("control",), subscribe=("**",), query=("admin/links", "plant/breaker")
        ),
    }
    if has_dso:
        g["dso"] = Grant(
            "dso",
            "dso",
            publish=("dso/out", "dso/status"),
            subscribe=("bridge/tick/dso", "link/*/dso"),
            query=("plant/breaker",),
        )
    for dg in agents:
        g[agent_principal(dg)] = Grant(
            "agent",
            dg,
            publish=(f"plant/cmd/{dg}", f"agent/{dg}/*"),
            subscribe=(f"plant/meas/{dg}", f"bridge/tick/{dg}", f"link/*/{dg}"),
        )
    return g


def _rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> dict:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys}


def _rules(name: str, g: Grant, k: Keys) -> list[dict]:
    """The Zenoh ACL rules of one principal: ingress is what it sends, egress what it is sent."""
    full = lambda keys: [f"{k.root}/{key}" for key in keys]
    own_events = f"{k.root}/events/{g.role}/{g.ident}"
    # A client puts only where someone listens, so it must be told of the subscribers (and a
    # querier of the queryables) that match its keys, wildcard ones included (the recorder's
    # ``**``): every principal hears every declaration. A declaration carries no data.
    rules = [
        _rule(f"{name}-put", "ingress", ["put", "delete"], full(g.publish) + [own_events]),
        _rule(f"{name}-listeners", "egress", ["declare_subscriber", "declare_queryable"], [f"{k.root}/**"]),
        _rule(f"{name}-token", "ingress", ["liveliness_token"], [k.alive(g.role, g.ident)]),
        _rule(f"{name}-watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], [k.all_alive]),
        _rule(f"{name}-alive", "egress", ["liveliness_token", "reply"], [k.all_alive]),
        _rule(f"{name}-sub", "ingress", ["declare_subscriber"], full(g.subscribe) + [k.control]),
        _rule(f"{name}-hear", "egress", ["put", "delete"], full(g.subscribe) + [k.control]),
    ]
    if g.query:
        rules += [
            _rule(f"{name}-query", "ingress", ["query"], full(g.query)),
            _rule(f"{name}-answers", "egress", ["reply"], full(g.query)),
        ]
    if g.serve:
        rules += [
            _rule(f"{name}-serve", "ingress", ["declare_queryable", "reply"], full(g.serve)),
            _rule(f"{name}-asked", "egress", ["query"], full(g.serve)),
        ]
    return rules


def access_control(run: str, grants: dict[str, Grant], subjects: dict[str, str], by: str) -> dict:
    """The router's ``access_control`` section: deny by default, each principal allowed its grant.

    ``subjects`` maps a principal to its user name (``by="usernames"``) or its certificate's
    common name (``by="cert_common_names"``)."""
    if by not in ("usernames", "cert_common_names"):
        raise ValueError(f"principals are told apart by usernames or cert_common_names, not {by!r}")
    k = Keys(run)
    rules, subs, policies = [], [], []
    for name, g in grants.items():
        own = _rules(name, g, k)
        rules += own
        subs.append({"id": name, by: [subjects[name]]})
        policies.append({"rules": [r["id"] for r in own], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subs, "policies": policies}


def json5_text(obj: dict, comment: str) -> str:
    """``obj`` as a json5 file with a ``//`` comment header (JSON is valid json5)."""
    head = "".join(f"// {line}\n".replace("// \n", "//\n") for line in comment.splitlines())
    return head + json.dumps(obj, indent=2) + "\n"


ROUTER_PREFIX = "router-"
ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "declare_queryable",
    "query",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)


def router_rules(run: str, name: str) -> list[dict]:
    """The rules of a neighbour router (principal ``router-<host>`` of a deployment on several
    hosts): every message, both ways, on the run's keys. A router forwards what its own clients
    may send, and its own router enforces their grants; so between routers everything of the run
    passes (docs/security.md, "Several hosts")."""
    keys = [f"{Keys(run).root}/**"]
    return [
        _rule(f"{name}-in", "ingress", list(ALL_MESSAGES), keys),
        _rule(f"{name}-out", "egress", list(ALL_MESSAGES), keys),
    ]
