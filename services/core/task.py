"""A task: its actions, their English forms, the end action, priors and memberships."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .memberships import Memberships

__all__ = ["Action", "Task"]


@dataclass(frozen=True)
class Action:
    """One action of a task with the words a robot needs for it.

    id:         stable identifier used on the wire and in files ("ham").
    label:      button label or short noun ("Ham").
    imperative: verb phrase after "do you" ("add ham").
    after:      gerund after "After" ("adding ham").
    repeatable: whether a person may do it more than once in a demonstration; the learner
                asks nothing about an action already done unless it is repeatable.
    again:      verb phrase for doing it once more ("take another one"); None says
                "<imperative> again".
    """

    id: str
    label: str
    imperative: str
    after: str
    repeatable: bool = False
    again: str | None = None

    @property
    def again_phrase(self) -> str:
        """"take another one", or "add ham again"."""
        return self.again or f"{self.imperative} again"


@dataclass(frozen=True, eq=False)
class Task:
    """A task of K actions; the model is a Markov chain over them.

    start_prior:      (K,) Dirichlet hyperparameters of pi.
    transition_prior: (K, K) row i holds the hyperparameters of T[i].
    end_action:       id of the terminal action, or None if the task has none.
    """

    name: str
    actions: tuple[Action, ...]
    end_action: str | None = None
    memberships: Memberships = field(default_factory=Memberships.default)
    start_prior: np.ndarray | None = None
    transition_prior: np.ndarray | None = None
    description: str = ""

    def __post_init__(self):
        ids = [a.id for a in self.actions]
        if len(ids) < 2:
            raise ValueError(f"task {self.name!r} needs at least 2 actions, has {len(ids)}")
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            raise ValueError(f"task {self.name!r} repeats action ids {dup}")
        if self.end_action is not None and self.end_action not in ids:
            raise ValueError(f"task {self.name!r}: end action {self.end_action!r} is not an action")
        k = len(ids)
        start = np.ones(k) if self.start_prior is None else np.asarray(self.start_prior, float)
        trans = (
            np.ones((k, k)) if self.transition_prior is None
            else np.asarray(self.transition_prior, float)
        )
        if start.shape != (k,) or trans.shape != (k, k):
            raise ValueError(f"task {self.name!r}: priors must have shapes ({k},) and ({k}, {k})")
        if np.any(start <= 0) or np.any(trans <= 0) or not (
            np.all(np.isfinite(start)) and np.all(np.isfinite(trans))
        ):
            raise ValueError(
                f"task {self.name!r}: Dirichlet hyperparameters must be finite and > 0"
            )
        start.setflags(write=False)
        trans.setflags(write=False)
        object.__setattr__(self, "start_prior", start)
        object.__setattr__(self, "transition_prior", trans)
        object.__setattr__(self, "_index", {a: i for i, a in enumerate(ids)})

    @property
    def k(self) -> int:
        """Number of actions K."""
        return len(self.actions)

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(a.id for a in self.actions)

    @property
    def adverbs(self) -> tuple[str, ...]:
        return self.memberships.adverbs

    @property
    def end_index(self) -> int | None:
        return None if self.end_action is None else self._index[self.end_action]

    def index(self, action_id: str) -> int:
        """Position of an action id; KeyError names the unknown id and the known ones."""
        try:
            return self._index[action_id]
        except KeyError:
            raise KeyError(
                f"unknown action {action_id!r} for task {self.name!r}; known: {', '.join(self.ids)}"
            ) from None

    def is_end(self, index: int) -> bool:
        return self.end_index is not None and index == self.end_index

    @classmethod
    def synthetic(cls, k: int, *, memberships: Memberships | None = None) -> Task:
        """A task of k generic actions, the last one the end action (benchmarks, tests)."""
        actions = tuple(
            Action(f"a{i}", f"A{i}", f"do step {i}", f"doing step {i}") for i in range(k - 1)
        ) + (Action("end", "End", "finish", "finishing"),)
        return cls(
            name=f"synthetic-{k}",
            actions=actions,
            end_action="end",
            memberships=memberships or Memberships.default(),
        )
