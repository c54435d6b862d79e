"""The routers' access control, made from the role table of schemas/topology.py.

Under `--secure DIR` (docs/operations.md, "The secure profile") every process shows the router a
certificate whose common name is its role, and each router lets a role do on
taskpref/<robot>/... exactly what its row of ROLES grants; anything else is denied
(deny by default), and anything of another robot or outside taskpref.

What a grant means on the wire (schemas/keys.py for the keys):
- publishes C:  put on taskpref/<robot>/*/C; the AdvancedPublisher's heartbeat (a put), its
                cache (a queryable and its replies) and its liveliness token, all under
                taskpref/<robot>/*/C/@adv/**. A publisher's cache replies on the data key.
- subscribes C: a subscriber on taskpref/<robot>/*/C, the AdvancedSubscriber's heartbeat
                subscriber, history and recovery queries and publisher watch under .../@adv/**;
                ALL is every key of the robot (taskpref/<robot>/**).
A channel's grant holds no queryable and no query on the channel's key itself, only under
its @adv/**: `*` also matches the `rpc` chunk (taskpref/<robot>/rpc/model is a key of
taskpref/<robot>/*/model), and a query or a queryable there is `serves`' and `queries`' only.
- serves Q:     a queryable on taskpref/<robot>/rpc/Q and its replies.
- queries Q:    queries on taskpref/<robot>/rpc/Q.
- tokens:       the liveliness token taskpref/<robot>/alive/<name> (and below it) for each
                name, by default the role's own; every role may watch and query the tokens.
What the router sends a role (egress) is not limited beyond the robot's keys: what a role
can read is what it may subscribe to or query.
"""

from __future__ import annotations

from taskpref.schemas.keys import ROOT, check_name
from taskpref.schemas.topology import ALL, ASKED, ROLES, ROUTER, Role, role_names

__all__ = ["ALL", "ASKED", "ROLES", "ROUTER", "Role", "access_control", "role_names"]

_PUBLISH = ("put", "declare_queryable", "reply", "liveliness_token")  # under @adv/**
_PUBLISH_KEY = ("put", "reply")  # on the channel's key itself
_SUBSCRIBE = ("declare_subscriber", "query", "declare_liveliness_subscriber",
              "liveliness_query")  # under @adv/**
_SUBSCRIBE_KEY = ("declare_subscriber",)
_EVERY = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
          "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")


def access_control(robot: str, roles: dict[str, Role] | None = None) -> dict:
    """The routers' `access_control` section (zenoh 1.x): deny by default, one subject per
    role (the certificate's common name), its rules from `roles` (default ROLES)."""
    check_name("robot", robot)
    roles = ROLES if roles is None else roles
    base = f"{ROOT}/{robot}"
    everything = [f"{base}/**", f"{base}/**/@adv/**"]
    rules = [
        _rule(f"{ROUTER}", "both", _EVERY, everything),
        _rule("egress", "egress", _EVERY, everything),
    ]
    subjects = [{"id": ROUTER, "cert_common_names": [ROUTER]}]
    policies = [{"id": ROUTER, "rules": [ROUTER], "subjects": [ROUTER]}]
    for name, role in roles.items():
        check_name("role", name)
        own = [r for r in _grants(base, name, role) if r["key_exprs"]]
        ids = [f"{name}/{r['id']}" for r in own]
        for r, rule_id in zip(own, ids, strict=True):
            rules.append({**r, "id": rule_id})
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": name, "rules": [*ids, "egress"], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def _grants(base: str, name: str, role: Role) -> list[dict]:
    def channel_keys(channels: tuple[str, ...], adv: bool) -> list[str]:
        keys = [f"{base}/**" if c == ALL else f"{base}/*/{c}" for c in channels]
        return [f"{k}/@adv/**" for k in keys] if adv else keys

    tokens = [name, *role.tokens]
    return [
        _rule("publish", "ingress", _PUBLISH_KEY, channel_keys(role.publishes, False)),
        _rule("publish-adv", "ingress", _PUBLISH, channel_keys(role.publishes, True)),
        _rule("subscribe", "ingress", _SUBSCRIBE_KEY, channel_keys(role.subscribes, False)),
        _rule("subscribe-adv", "ingress", _SUBSCRIBE, channel_keys(role.subscribes, True)),
        _rule("serve", "ingress", ("declare_queryable", "reply"),
              [f"{base}/rpc/{q}" for q in role.serves]),
        _rule("query", "ingress", ("query",), [f"{base}/rpc/{q}" for q in role.queries]),
        _rule("token", "ingress", ("liveliness_token",),
              [k for t in tokens for k in (f"{base}/alive/{t}", f"{base}/alive/{t}/**")]),
        _rule("watch", "ingress", ("declare_liveliness_subscriber", "liveliness_query"),
              [f"{base}/alive/**"]),
    ]


def _rule(rule_id: str, flows: str, messages: tuple[str, ...], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow",
            "flows": ["ingress", "egress"] if flows == "both" else [flows],
            "messages": list(messages), "key_exprs": key_exprs}
