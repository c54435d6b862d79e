"""Who may do what on a robot's keys: the role table, and the routers' access control from it.

Under `--secure DIR` (docs/operations.md, "The secure profile") every process shows the router a
certificate whose common name is its role, and each router lets a role do on
taskpref/<robot>/... exactly what its row below grants; anything else is denied
(deny by default), and anything of another robot or outside taskpref.

    ROLES["ui"] = ROLES["capture"] | ROLES["dialogue"]   # a role with both rights: one line

What a grant means on the wire (schemas/keys.py for the keys):
- publishes C:  put on taskpref/<robot>/*/C; the AdvancedPublisher's heartbeat (a put), its
                cache (a queryable and its replies) and its liveliness token, all under
                taskpref/<robot>/*/C/@adv/**. A publisher's cache replies on the data key.
- subscribes C: a subscriber on taskpref/<robot>/*/C, the AdvancedSubscriber's heartbeat
                subscriber, history and recovery queries and publisher watch under .../@adv/**;
                ALL is every key of the robot (taskpref/<robot>/**).
- serves Q:     a queryable on taskpref/<robot>/rpc/Q and its replies.
- queries Q:    queries on taskpref/<robot>/rpc/Q.
- tokens:       the liveliness token taskpref/<robot>/alive/<name> (and below it) for each
                name, by default the role's own; every role may watch and query the tokens.
What the router sends a role (egress) is not limited beyond the robot's keys: what a role
can read is what it may subscribe to or query.
"""

from __future__ import annotations

from dataclasses import dataclass

from taskpref.schemas.keys import CHANNELS, INPUTS, ROOT, RPCS, check_name

__all__ = ["ALL", "ASKED", "ROLES", "ROUTER", "Role", "access_control", "role_names"]

ALL = "**"  # subscribes: every key of the robot
# The queries a tool may ask ("every rpc"): rpc/replica tells a learner a session's state,
# which only learners do.
ASKED = tuple(q for q in RPCS if q != "replica")
ROUTER = "router"  # the routers' own role: each other's links carry everything of the robot

_PUBLISH = ("put", "declare_queryable", "reply", "liveliness_token")
_SUBSCRIBE = ("declare_subscriber", "query", "declare_liveliness_subscriber",
              "liveliness_query")
_EVERY = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
          "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")


@dataclass(frozen=True)
class Role:
    """The keys one kind of process uses (channel and rpc names of schemas/keys.py)."""

    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    serves: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()  # liveliness token names besides the role's own

    def __post_init__(self):
        for what, names, known in (("publishes", self.publishes, (*CHANNELS, *INPUTS)),
                                   ("subscribes", self.subscribes, (*CHANNELS, *INPUTS, ALL)),
                                   ("serves", self.serves, RPCS),
                                   ("queries", self.queries, RPCS)):
            unknown = [n for n in names if n not in known]
            if unknown:
                raise ValueError(f"role {what} {unknown}: known: {', '.join(known)}")
        for name in self.tokens:
            check_name("service", name)

    def __or__(self, other: Role) -> Role:
        """Both roles' rights (a process doing both jobs)."""
        def union(a: tuple[str, ...], b: tuple[str, ...]) -> tuple[str, ...]:
            return tuple(dict.fromkeys((*a, *b)))
        return Role(union(self.publishes, other.publishes),
                    union(self.subscribes, other.subscribes),
                    union(self.serves, other.serves), union(self.queries, other.queries),
                    union(self.tokens, other.tokens))


# Read off the services: services/*/service.py and main.py (what each publishes, subscribes
# to, serves and asks), services/runtime/zenoh_bus.py (how).
ROLES: dict[str, Role] = {
    "capture": Role(publishes=("demo", "action", "error"), subscribes=("question", "observed"),
                    queries=("session", "recorded")),
    "dialogue": Role(publishes=("answer", "speech", "error"), subscribes=("question", "replied"),
                     serves=("status",), queries=("status", "session")),
    # A learner tells the others its sessions' replicas, and asks them, as it starts, which
    # sessions they hold (services/learner/replicas.py, service.py: join).
    "learner": Role(publishes=("question", "model", "config", "error"),
                    subscribes=("demo", "action", "answer"),
                    serves=("model", "explain", "status", "session", "replica"),
                    queries=("status", "replica")),
    "recorder": Role(subscribes=(ALL,), serves=("recorded",)),
    "dashboard": Role(subscribes=("model", "question", "config", "action", "demo", "answer",
                                  "speech", "error")),
    # `taskpref replay`: a recording's messages, of any channel, back on the bus.
    "replay": Role(publishes=CHANNELS, queries=ASKED),
    # `taskpref study`: a session's SessionMeta; it follows the session and asks the
    # recorder what it holds and the learner what it has learned.
    "study": Role(publishes=("meta",), subscribes=(ALL,),
                  queries=("session", "explain", "recorded")),
    # `taskpref up`'s own client and an operator's tools: they watch and ask, never publish.
    "monitor": Role(subscribes=(ALL,), queries=ASKED),
    # A robot's own programs (docs/robots.md): a perception program puts the action ids it
    # sees on `observed`, a microphone's or a GUI's the answers on `replied`; they may follow
    # the questions and the robot's lines.
    "perception": Role(publishes=INPUTS, subscribes=("question", "speech")),
}
# The person's page (`taskpref ui`) runs a capture and a dialogue in one process, shows the
# robot's lines and asks "what have you learned?"; it holds the dialogue's token too.
ROLES["ui"] = ROLES["capture"] | ROLES["dialogue"] | Role(
    subscribes=("speech",), queries=("explain",), tokens=("dialogue",))
# The ROS 2 node (`taskpref ros2`, docs/robots.md) runs a capture and a dialogue in one
# process, fed by the robot's topics; it holds the dialogue's token too.
ROLES["ros2"] = ROLES["capture"] | ROLES["dialogue"] | Role(tokens=("dialogue",))


def role_names() -> tuple[str, ...]:
    """Every role a certificate may be made for, the routers' first."""
    return (ROUTER, *ROLES)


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
    def channel_keys(channels: tuple[str, ...]) -> list[str]:
        keys = []
        for c in channels:
            key = f"{base}/**" if c == ALL else f"{base}/*/{c}"
            keys += [key, f"{key}/@adv/**"]
        return keys

    tokens = [name, *role.tokens]
    return [
        _rule("publish", "ingress", _PUBLISH, channel_keys(role.publishes)),
        _rule("subscribe", "ingress", _SUBSCRIBE, channel_keys(role.subscribes)),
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
