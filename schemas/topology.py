"""The topology, declared once: which role publishes and subscribes to which channel, serves
and asks which query, holds which liveliness tokens, waits for whom, and the order in which
`taskpref up` starts them. Channel and rpc names are those of schemas/keys.py.

Derived from it (nowhere else is it written):
- each service's subscriptions and channel constants (services/*/service.py);
- the tokens a service's process holds and the peers it waits for (services/kit/process.py);
- the routers' access control under --secure (services/runtime/roles.py);
- `taskpref up`'s start order and the roles it checks certificates of (tools/run/up.py);
- the role table of the docs (tests/test_topology.py compares them).

    ROLES["ui"] = ROLES["capture"] | ROLES["dialogue"]   # a role with both rights: one line
"""

from __future__ import annotations

from dataclasses import dataclass

from .keys import CHANNELS, INPUTS, ROOT, RPCS, channel_key, check_name

__all__ = [
    "ALL", "ASKED", "CAPTURE", "DASHBOARD", "DIALOGUE", "LEARNER", "MONITOR", "PAGE", "PERCEPTION",
    "RECORDER", "REPLAY", "ROLES", "ROS2", "ROUTER", "STUDY", "START_ORDER", "Role",
    "role_names", "start_order",
]

ALL = "**"  # subscribes: every key of the robot
# The queries a tool may ask ("every rpc"): rpc/replica tells a learner a session's state,
# which only learners do.
ASKED = tuple(q for q in RPCS if q != "replica")
ROUTER = "router"  # the routers' own role: each other's links carry everything of the robot
# The services' roles (each is also its liveliness token's name, alive/<role>, and the
# service's own name in its package: SERVICE).
CAPTURE, DIALOGUE, LEARNER, RECORDER, DASHBOARD = (
    "capture", "dialogue", "learner", "recorder", "dashboard")
PAGE = "ui"  # the role of the person's page: the session's capture and the dialogue
ROS2 = "ros2"  # the ROS 2 node: a capture and a dialogue fed by a robot's topics
# The tools' roles and a robot's own programs'.
REPLAY, STUDY, MONITOR, PERCEPTION = "replay", "study", "monitor", "perception"


@dataclass(frozen=True)
class Role:
    """The keys one kind of process uses (channel and rpc names of schemas/keys.py)."""

    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    serves: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()  # liveliness token names besides the role's own
    waits_for: tuple[str, ...] = ()  # whose tokens it waits for before its first message

    def __post_init__(self):
        for what, names, known in (("publishes", self.publishes, (*CHANNELS, *INPUTS)),
                                   ("subscribes", self.subscribes, (*CHANNELS, *INPUTS, ALL)),
                                   ("serves", self.serves, RPCS),
                                   ("queries", self.queries, RPCS)):
            unknown = [n for n in names if n not in known]
            if unknown:
                raise ValueError(f"role {what} {unknown}: known: {', '.join(known)}")
        for name in (*self.tokens, *self.waits_for):
            check_name("service", name)

    def __or__(self, other: Role) -> Role:
        """Both roles' rights (a process doing both jobs); it waits for no token it holds."""
        def union(a: tuple[str, ...], b: tuple[str, ...]) -> tuple[str, ...]:
            return tuple(dict.fromkeys((*a, *b)))
        tokens = union(self.tokens, other.tokens)
        return Role(union(self.publishes, other.publishes),
                    union(self.subscribes, other.subscribes),
                    union(self.serves, other.serves), union(self.queries, other.queries),
                    tokens, tuple(w for w in union(self.waits_for, other.waits_for)
                                  if w not in tokens))

    def subscription_keys(self, robot: str, session: str = "*") -> list[str]:
        """The key expressions of the channels it subscribes to (ALL: every key of the
        robot), for one session or ("*") all. The INPUTS it may subscribe to are not among
        them: they are its sources', when it is given one (docs/robots.md)."""
        return [f"{ROOT}/{check_name('robot', robot)}/**" if c == ALL
                else channel_key(robot, session, c) for c in self.subscribes
                if c not in INPUTS]


ROLES: dict[str, Role] = {
    # The capture's and the dialogue's sources may take bare ids from a robot's own programs
    # (`capture --source zenoh`, `dialogue --answerer zenoh`: docs/robots.md).
    CAPTURE: Role(publishes=("demo", "action", "error"), subscribes=("question", "observed"),
                  queries=("session", "recorded"), waits_for=(LEARNER, DIALOGUE)),
    DIALOGUE: Role(publishes=("answer", "speech", "error"), subscribes=("question", "replied"),
                     serves=("status",), queries=("status", "session")),
    # A learner tells the others its sessions' replicas, and asks them, as it starts, which
    # sessions they hold (services/learner/replicas.py, service.py: join). Among several,
    # each also holds its member token alive/learner/<instance> (services/learner/ring.py).
    LEARNER: Role(publishes=("question", "model", "config", "error"),
                    subscribes=("demo", "action", "answer"),
                    serves=("model", "explain", "status", "session", "replica"),
                    queries=("status", "replica")),
    RECORDER: Role(subscribes=(ALL,), serves=("recorded",)),
    DASHBOARD: Role(subscribes=("model", "question", "config", "action", "demo", "answer",
                                  "speech", "error")),
    # `taskpref replay`: a recording's messages, of any channel, back on the bus.
    REPLAY: Role(publishes=CHANNELS, queries=ASKED),
    # `taskpref study`: a session's SessionMeta; it follows the session and asks the
    # recorder what it holds and the learner what it has learned.
    STUDY: Role(publishes=("meta",), subscribes=(ALL,),
                  queries=("session", "explain", "recorded")),
    # `taskpref up`'s own client and an operator's tools: they watch and ask, never publish.
    MONITOR: Role(subscribes=(ALL,), queries=ASKED),
    # A robot's own programs (docs/robots.md): a perception program puts the action ids it
    # sees on `observed`, a microphone's or a GUI's the answers on `replied`; they may follow
    # the session (its demonstrations, actions, questions, answers, the robot's lines, the
    # errors) and
    # ask the learner where it stands. `taskpref ros2 --beside` is one: it reports the input
    # it cannot even relay (a message that is not a String) on `error`.
    PERCEPTION: Role(publishes=(*INPUTS, "error"),
                       subscribes=("demo", "action", "question", "answer", "speech", "error"),
                       queries=("session",)),
}
# The person's page (`taskpref ui`) runs a capture and a dialogue in one process, shows the
# robot's lines and asks "what have you learned?"; it holds the dialogue's token too (so it
# waits for the learner only). It serves rpc/undo: the experimenter's `taskpref undo`, the
# last action of its session taken back.
ROLES[PAGE] = ROLES[CAPTURE] | ROLES[DIALOGUE] | Role(
    subscribes=("speech",), serves=("undo",), queries=("explain",), tokens=(DIALOGUE,))
# The ROS 2 node (`taskpref ros2`, docs/robots.md) runs a capture and a dialogue in one
# process, fed by the robot's topics; it holds the dialogue's token too.
ROLES[ROS2] = ROLES[CAPTURE] | ROLES[DIALOGUE] | Role(tokens=(DIALOGUE,))

# `taskpref up` starts these stage by stage, each once the stage before holds its tokens: the
# router; the recorder before anything is published, so that it misses nothing; the
# dashboard, the learners and the dialogue; a session's capture once the learner and the
# dialogue are up. Each systemd unit (deploy/systemd/) is ordered after the router's and the
# recorder's, and after those of whom its role waits for.
START_ORDER: tuple[tuple[str, ...], ...] = (
    (ROUTER,), (RECORDER,), (DASHBOARD, LEARNER, DIALOGUE), (CAPTURE,),
)


def start_order(*, page: bool = False) -> tuple[tuple[str, ...], ...]:
    """START_ORDER; with the person's page, its process in the place of the dialogue, and no
    capture besides it (the page's process is the session's capture)."""
    if not page:
        return START_ORDER
    stages = []
    for stage in START_ORDER:
        roles = tuple(PAGE if r == DIALOGUE else r for r in stage if r != CAPTURE)
        if roles:
            stages.append(roles)
    return tuple(stages)


def role_names() -> tuple[str, ...]:
    """Every role a certificate may be made for, the routers' first."""
    return (ROUTER, *ROLES)
