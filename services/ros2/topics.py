"""The ROS 2 side of taskpref: its topics, their QoS, and what each message holds.

Every topic is std_msgs/msg/String (nothing to build: `ros2 topic echo` and `ros2 topic pub`
work as they are), under a namespace (default /taskpref). docs/robots.md is the reference;
`TOPICS` is the one table the node, its --help and the rosbag2 export are made from.

    in   action    an action id the robot saw the person do (bare text, as on .../observed)
    in   answer    an answer id to the open question (bare text, as on .../replied)
    out  say       every line the robot says, as it is to be said (its own text-to-speech)
    out  question  the open question as one line of JSON, or that none is open
    out  status    where the session stands, one line of JSON (what the robot may do now)
    out  error     each input refused on the topics above, one line of JSON

The JSON lines (compact, keys in this order, so that `ros2 topic echo` shows them readably):

    question  {"session":"s1","question_id":"q2","open":true,"text":"After taking the bread,
               do you always spread butter?","kind":"PFQ","pre":"bread","post":"butter",
               "adverb":"always","choices":[],"options":[{"answer":"yes","text":"Yes"},...]}
              {"session":"s1","question_id":"q2","open":false}       (answered, expired, ...)
    status    {"session":"s1","phase":"ready","demo":0,"step":3,"demos":3,
               "epoch":1797860175949462406}
    error     {"session":"s1","topic":"/taskpref/action","reason":"'toast' is not an action
               id of task 'sandwich' (...)","code":"unknown_action"}

status phases: connecting (waiting for the learner), ready (the capture takes the action
`step` of demonstration `demo` now), thinking (the learner's turn), question (a question
is open), finished, stopped (the capture gave up: --turn-timeout). `epoch` is the capture
instance's (a restarted node is a new one): a perception program that gives each action
once per (epoch, demo, step) loses none across a restart of the node.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

__all__ = ["MESSAGE_TYPE", "DEFAULT_NAMESPACE", "Topic", "TOPICS", "RosQos", "check_namespace",
           "topic_name", "question_line", "closed_line", "status_line", "error_line",
           "topic_table"]

MESSAGE_TYPE = "std_msgs/msg/String"
DEFAULT_NAMESPACE = "/taskpref"
RELIABILITIES = ("reliable", "best_effort")
DURABILITIES = ("transient_local", "volatile")
_NAMESPACE = re.compile(r"^(/[A-Za-z][A-Za-z0-9_]*)+$")


@dataclass(frozen=True)
class Topic:
    """One topic: its name under the namespace, whether the node takes or gives it, and
    whether a late joiner is given its last message (latched: transient-local, depth 1)."""

    name: str
    direction: str  # "in" | "out"
    latched: bool
    holds: str


TOPICS: dict[str, Topic] = {t.name: t for t in (
    Topic("action", "in", False, "an action id the robot saw the person do"),
    Topic("answer", "in", False, "an answer id to the open question (or 'QUESTION_ID ANSWER')"),
    Topic("say", "out", False, "every line the robot says, for its text-to-speech"),
    Topic("question", "out", True, "the open question and its answer ids (JSON), or none open"),
    Topic("status", "out", True, "where the session stands (JSON): phase, demo, step"),
    Topic("error", "out", False, "each input refused on action or answer (JSON)"),
)}


@dataclass(frozen=True)
class RosQos:
    """The topics' QoS; validated once (the options' names in the errors).

    reliability: of every topic; depth: the history of the topics that are not latched;
    latched_durability: of question and status (transient_local: a late joiner is given the
    current question and status).
    """

    reliability: str = "reliable"
    depth: int = 10
    latched_durability: str = "transient_local"

    def __post_init__(self):
        if self.reliability not in RELIABILITIES:
            raise ValueError(f"--qos-reliability {self.reliability}: one of"
                             f" {', '.join(RELIABILITIES)}")
        if not 1 <= self.depth <= 10_000:
            raise ValueError(f"--qos-depth {self.depth}: must be 1..10000")
        if self.latched_durability not in DURABILITIES:
            raise ValueError(f"--latched-durability {self.latched_durability}: one of"
                             f" {', '.join(DURABILITIES)}")

    def of(self, topic: Topic) -> tuple[str, str, int]:
        """(reliability, durability, depth) of a topic."""
        if topic.latched:
            return self.reliability, self.latched_durability, 1
        return self.reliability, "volatile", self.depth


def check_namespace(namespace: str) -> str:
    if not _NAMESPACE.match(namespace):
        raise ValueError(f"--namespace {namespace!r}: a ROS 2 namespace such as /taskpref or"
                         " /robot1/taskpref (each part a letter, then letters, digits, '_')")
    return namespace


def topic_name(namespace: str, topic: str) -> str:
    return f"{namespace}/{TOPICS[topic].name}"


def _line(fields: dict) -> str:
    return json.dumps(fields, ensure_ascii=False, separators=(",", ":"))


def question_line(session: str, question_id: str, text: str, kind: str,
                  options: list[tuple[str, str]], *, pre: str | None = None,
                  post: str | None = None, adverb: str | None = None,
                  choices: list[str] = ()) -> str:
    """The open question (options: (answer id, button text) in order)."""
    return _line({"session": session, "question_id": question_id, "open": True, "text": text,
                  "kind": kind, "pre": pre, "post": post, "adverb": adverb,
                  "choices": list(choices),
                  "options": [{"answer": a, "text": t} for a, t in options]})


def closed_line(session: str, question_id: str | None) -> str:
    """No question is open (the last one, if any, was closed)."""
    return _line({"session": session, "question_id": question_id, "open": False})


def status_line(session: str, phase: str, demo: int, step: int, demos: int,
                epoch: int) -> str:
    return _line({"session": session, "phase": phase, "demo": demo, "step": step,
                  "demos": demos, "epoch": epoch})


def error_line(session: str, topic: str, reason: str, code: str) -> str:
    return _line({"session": session, "topic": topic, "reason": reason, "code": code})


def topic_table(namespace: str, qos: RosQos) -> str:
    """Every topic, its QoS and what it holds, one line each (the node's --help, its log;
    every one is MESSAGE_TYPE)."""
    rows = []
    width = max(len(topic_name(namespace, t)) for t in TOPICS)
    for t in TOPICS.values():
        reliability, durability, depth = qos.of(t)
        profile = f"{reliability}, {durability}, depth {depth}"
        rows.append(f"  {t.direction:<3} {topic_name(namespace, t.name):<{width}}"
                    f" {profile:<37} {t.holds}")
    return "\n".join(rows)
