"""What defines a learner service (`LearnerConfig`), and the core learner it gives a session.

The configuration is data: each field with its default and its rule, checked once when the
config is made; a bad value is one ValueError naming the field, what it must be and what it
got ("samples must be an integer >= 2, got 1"). Nothing else in the service checks it again.

A session's core learner (`new_learner`) is the configuration's strategy, criterion, engine
and options, with random streams that depend only on the seed and the session's name
(`session_seed_sequence`): the same session learns the same, whatever else runs beside it.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from taskpref.schemas import keys
from taskpref.schemas.topology import LEARNER
from taskpref.services.core import DEFAULT_CRITERION, PAPER_TAU, Criterion, Strategy, check_tau
from taskpref.services.kit.defaults import DEFAULT_ROBOT

from .ring import DEFAULT_INSTANCE

if TYPE_CHECKING:
    import numpy as np
    from taskpref.services.core import ExactEngine, Learner, Task

__all__ = [
    "ENGINES",
    "LEARNER_OPTIONS",
    "LearnerConfig",
    "session_seed_sequence",
    "session_generators",
    "new_learner",
]

ENGINES = ("exact", "montecarlo")

# The service asks at most one question per action and none after a demonstration (a turn
# begins with an action), so its default learner is the core's without the question phases
# (LearnerOptions.watching(), docs/learning.md); recordings made with "default" relearn as
# they were made.
# (the names of core LearnerOptions' constructors: the core is imported when a learner is made)
# "vocabulary" is LearnerOptions.live(): the "how often?" question and the rules of sensible
# questions, one question per action. A session records the name in its SessionConfigured.
LEARNER_OPTIONS = {"default": "watching", "paper": "paper", "vocabulary": "live",
                   "review": "reviewing"}

# What shapes a learner's behaviour is its config less these (where and how long it runs).
_NOT_BEHAVIOUR = ("robot", "service", "snapshot_dir", "question_timeout_s", "max_live_sessions",
                  "new_sessions_per_s", "idle_archive_s", "finished_archive_s", "instance")

# -- the rules: each takes (field name, value) and gives the value kept, or raises ---------------

Rule = Callable[[str, Any], Any]


def _key_chunk(name: str, value: Any) -> str:
    return keys.check_name(name, value)


def _one_of(kind: type, words: str) -> Rule:
    """A value of the enum `kind`, kept as its plain value; words: the values, in English."""

    def rule(name: str, value: Any) -> str:
        try:
            return kind(value).value
        except ValueError:
            raise ValueError(f"{name} must be {words}, got {value!r}") from None

    return rule


def _among(choices: Any) -> Rule:
    def rule(name: str, value: Any) -> str:
        if value not in choices:
            raise ValueError(f"{name} must be one of {', '.join(choices)}, got {value!r}")
        return value

    return rule


def _finite(name: str, value: Any) -> float:
    if not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def _rate(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
            math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0 (a second), got {value!r}")
    return float(value)


def _integer(at_least: int) -> Rule:
    def rule(name: str, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < at_least:
            raise ValueError(f"{name} must be an integer >= {at_least}, got {value!r}")
        return value

    return rule


def _seconds(*, never: bool, as_float: bool = False) -> Rule:
    """A finite number of seconds >= 0; never: 0 means never (said in the error)."""
    zero = " (0 = never)" if never else ""

    def rule(name: str, value: Any) -> float:
        if not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
            raise ValueError(f"{name} must be a finite number of seconds >= 0{zero},"
                             f" got {value!r}")
        return float(value) if as_float else value

    return rule


def _flag(name: str, value: Any) -> bool:
    return bool(value)


def _folder(name: str, value: Any) -> Path | None:
    return None if value is None else Path(value)


def _setting(default: Any, rule: Rule):
    return field(default=default, metadata={"rule": rule})


@dataclass(frozen=True)
class LearnerConfig:
    """Everything that defines a learner service, validated once at construction.

    strategy:           P (passive), A (always ask q*), R (random question), T (threshold).
    criterion:          "entropy" (the paper's Delta H) or "mutual_information".
    tau:                T's threshold on the score (lower is better; paper -0.29).
    alternate_families: alternate FQ and DQ questions (the paper's user study).
    learner_options:    "default" (core LearnerOptions.watching(): the paper's questions, one
                        per action, none after a demonstration) or "paper"
                        (LearnerOptions.paper(), the learner of recordings made before the
                        options existed) or "vocabulary" (LearnerOptions.live(): the "how
                        often?" question and the rules of sensible questions, docs/learning.md)
                        or "review" (LearnerOptions.reviewing(): "vocabulary" and the question
                        phase after each demonstration, docs/architecture.md).
    engine:             "exact" (quadrature) or "montecarlo" (`samples` draws per row).
    question_timeout_s: a question unanswered this long expires; 0 (the default) means never.
    snapshot_dir:       one <session>.json per session, rewritten after every change; None: off.
    max_live_sessions:  sessions held in memory; the least recently active goes to the archive.
    new_sessions_per_s: new sessions opened at most this often from one publisher, in bursts
                        of 4 s of it (admission.py).
    idle_archive_s:     a session without input this long goes to the archive (with a snapshot
                        directory); 0 means never.
    finished_archive_s: a finished session goes to the archive (and its publishers, with
                        their caches, are closed) this long after its end; with a snapshot
                        directory only.
    seed:               root of every session's random streams (see session_seed_sequence).
    robot, service:     key chunks: taskpref/<robot>/..., taskpref/<robot>/alive/<service>.
    instance:           this learner among several (services/learner/ring.py), a key chunk.
    """

    robot: str = _setting(DEFAULT_ROBOT, _key_chunk)  # the process passes --robot
    strategy: str = _setting("T", _one_of(Strategy, "P, A, R or T"))
    criterion: str = _setting(DEFAULT_CRITERION.value,
                              _one_of(Criterion, "entropy or mutual_information"))
    tau: float = _setting(PAPER_TAU, _finite)
    alternate_families: bool = _setting(False, _flag)
    learner_options: str = _setting("default", _among(LEARNER_OPTIONS))
    engine: str = _setting("exact", _among(ENGINES))
    samples: int = _setting(100_000, _integer(2))
    question_timeout_s: float = _setting(0.0, _seconds(never=True, as_float=True))
    snapshot_dir: Path | None = _setting(None, _folder)
    max_live_sessions: int = _setting(1000, _integer(1))
    new_sessions_per_s: float = _setting(5.0, _rate)
    idle_archive_s: float = _setting(3600.0, _seconds(never=True))
    finished_archive_s: float = _setting(10.0, _seconds(never=False))
    seed: int = _setting(0, _integer(0))
    service: str = _setting(LEARNER, _key_chunk)
    instance: str = _setting(DEFAULT_INSTANCE, _key_chunk)

    def __post_init__(self):
        for f in fields(self):
            object.__setattr__(self, f.name, f.metadata["rule"](f.name, getattr(self, f.name)))
        if self.strategy == Strategy.THRESHOLD:
            try:
                check_tau(self.tau, self.criterion)
            except ValueError as exc:
                raise ValueError(f"tau: {exc}") from None

    def describe(self) -> dict[str, Any]:
        """The configuration as JSON values (status replies, snapshots, the start-up log)."""
        return {
            "robot": self.robot,
            "service": self.service,
            "strategy": self.strategy,
            "criterion": self.criterion,
            "tau": self.tau,
            "alternate_families": self.alternate_families,
            "learner_options": self.learner_options,
            "engine": self.engine,
            "samples": self.samples,
            "question_timeout_s": self.question_timeout_s,
            "snapshot_dir": None if self.snapshot_dir is None else str(self.snapshot_dir),
            "max_live_sessions": self.max_live_sessions,
            "new_sessions_per_s": self.new_sessions_per_s,
            "idle_archive_s": self.idle_archive_s,
            "finished_archive_s": self.finished_archive_s,
            "seed": self.seed,
            "instance": self.instance,
        }

    def fingerprint(self) -> str:
        """A short hash of what shapes the learner's behaviour (not where it runs)."""
        behaviour = {k: v for k, v in self.describe().items() if k not in _NOT_BEHAVIOUR}
        return hashlib.sha256(json.dumps(behaviour, sort_keys=True).encode()).hexdigest()[:16]


# -- per-session randomness and learners -----------------------------------------------------


def session_seed_sequence(seed: int, session: str) -> np.random.SeedSequence:
    """The root of a session's random streams: SeedSequence(seed, spawn_key=session's bytes).

    The same seed and session name always give the same streams, whatever other sessions
    exist or in which order they started. Names are made of key-chunk characters (byte
    values 45..122), and only children 0 and 1 are spawned, so no session's root is another
    session's child.
    """
    import numpy as np

    keys.check_name("session", session)
    return np.random.SeedSequence(seed, spawn_key=tuple(session.encode("ascii")))


def session_generators(seed: int, session: str) -> tuple[np.random.Generator, np.random.Generator]:
    """(learner rng, engine rng) of a session: the root's children 0 and 1."""
    import numpy as np

    learner_seq, engine_seq = session_seed_sequence(seed, session).spawn(2)
    return np.random.default_rng(learner_seq), np.random.default_rng(engine_seq)


def new_learner(
    task: Task, config: LearnerConfig, session: str, *, engine: ExactEngine | None = None
) -> Learner:
    """The core learner a service starts a session with (tests build the same one in-process).

    engine: an ExactEngine to share between sessions (it has no state); built if None.
    """
    from taskpref.services.core import ExactEngine, Learner, LearnerOptions, MonteCarloEngine

    learner_rng, engine_rng = session_generators(config.seed, session)
    if config.engine == "exact":
        posterior = engine or ExactEngine(task.memberships)
    else:
        posterior = MonteCarloEngine(task.memberships, n_samples=config.samples, rng=engine_rng)
    return Learner(
        task,
        posterior,
        strategy=config.strategy,
        criterion=config.criterion,
        tau=config.tau,
        alternate_families=config.alternate_families,
        options=getattr(LearnerOptions, LEARNER_OPTIONS[config.learner_options])(),
        rng=learner_rng,
    )
