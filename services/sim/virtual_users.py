"""Virtual users: stochastic recipe generators that stand in for a person demonstrating.

A recipe is a list of steps, each step one of
- Do(action):                   always performed;
- Maybe(action, p):             performed with probability p;
- OneOf(actions, weights, p):   with probability p, one of the alternatives;
- AnyOrder(actions, p):         each action included with its probability, in random order.
A demonstration ends with the task's end action, appended if the recipe does not end with it.

A RecordedUser stands for a population of real people instead: each demonstration is one
person's recorded order, drawn at random.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from taskpref.services.core.task import Task

__all__ = ["Do", "Maybe", "OneOf", "AnyOrder", "Step", "VirtualUser", "RecordedUser", "User"]


@dataclass(frozen=True)
class Do:
    action: str


@dataclass(frozen=True)
class Maybe:
    action: str
    p: float


@dataclass(frozen=True)
class OneOf:
    actions: tuple[str, ...]
    weights: tuple[float, ...] | None = None
    p: float = 1.0


@dataclass(frozen=True)
class AnyOrder:
    actions: tuple[str, ...]
    p: tuple[float, ...] | None = None


Step = Do | Maybe | OneOf | AnyOrder


def _step_actions(step: Step) -> tuple[str, ...]:
    return (step.action,) if isinstance(step, Do | Maybe) else step.actions


@dataclass(frozen=True)
class VirtualUser:
    """A person's preferences as a generator of demonstrations."""

    name: str
    steps: tuple[Step, ...]
    description: str = ""

    def check(self, task: Task) -> None:
        """Raise ValueError naming the step whose content does not fit the task."""
        for n, step in enumerate(self.steps):
            where = f"user {self.name!r}, step {n + 1}"
            for a in _step_actions(step):
                if a not in task.ids:
                    raise ValueError(f"{where}: unknown action {a!r}; known: {', '.join(task.ids)}")
            if isinstance(step, Maybe | OneOf) and not 0.0 <= step.p <= 1.0:
                raise ValueError(f"{where}: p must be in [0, 1], got {step.p}")
            if isinstance(step, OneOf):
                if not step.actions:
                    raise ValueError(f"{where}: one_of needs at least one action")
                if step.weights is not None and (
                    len(step.weights) != len(step.actions)
                    or any(w < 0 for w in step.weights)
                    or sum(step.weights) <= 0
                ):
                    raise ValueError(
                        f"{where}: weights must be {len(step.actions)} non-negative numbers"
                        " with a positive sum"
                    )
            if isinstance(step, AnyOrder) and step.p is not None and (
                len(step.p) != len(step.actions) or any(not 0.0 <= p <= 1.0 for p in step.p)
            ):
                raise ValueError(
                    f"{where}: p must be {len(step.actions)} probabilities in [0, 1]"
                )

    def demonstrate(self, task: Task, rng: np.random.Generator) -> list[int]:
        """One demonstration as action indices, ending with the end action if the task has one."""
        ids: list[str] = []
        for step in self.steps:
            match step:
                case Do(action=a):
                    ids.append(a)
                case Maybe(action=a, p=p):
                    if rng.random() < p:
                        ids.append(a)
                case OneOf(actions=acts, weights=w, p=p):
                    if rng.random() < p:
                        probs = None if w is None else np.asarray(w, float) / sum(w)
                        ids.append(acts[rng.choice(len(acts), p=probs)])
                case AnyOrder(actions=acts, p=ps):
                    chosen = [
                        a for i, a in enumerate(acts) if ps is None or rng.random() < ps[i]
                    ]
                    ids.extend(chosen[i] for i in rng.permutation(len(chosen)))
        if task.end_action is not None and (not ids or ids[-1] != task.end_action):
            ids.append(task.end_action)
        return [task.index(a) for a in ids]


@dataclass(frozen=True)
class RecordedUser:
    """Recorded orders of real people, one per person; a demonstration is one of them.

    people:     (N,) person identifiers.
    orders:     (N,) each person's actions in order, as action ids, without the end action.
    provenance: where the orders come from (repository, commit, citation, ...), as given.
    """

    name: str
    people: tuple[str, ...]
    orders: tuple[tuple[str, ...], ...]
    description: str = ""
    provenance: tuple[tuple[str, str], ...] = ()

    def __post_init__(self):
        if len(self.people) != len(self.orders) or not self.orders:
            raise ValueError(f"user {self.name!r}: need one order per person, at least one")

    def check(self, task: Task) -> None:
        """Raise ValueError naming the person whose order does not fit the task."""
        for person, order in zip(self.people, self.orders, strict=True):
            if not order:
                raise ValueError(f"user {self.name!r}, person {person!r}: empty order")
            for a in order:
                if a not in task.ids:
                    raise ValueError(f"user {self.name!r}, person {person!r}: unknown action"
                                     f" {a!r}; known: {', '.join(task.ids)}")
                if a == task.end_action:
                    raise ValueError(f"user {self.name!r}, person {person!r}: the end action"
                                     f" {a!r} is appended, it must not be recorded")

    def recorded(self, task: Task, person: int) -> list[int]:
        """One person's order as action indices, with the task's end action appended."""
        ids = list(self.orders[person])
        if task.end_action is not None:
            ids.append(task.end_action)
        return [task.index(a) for a in ids]

    def demonstrate(self, task: Task, rng: np.random.Generator) -> list[int]:
        """A randomly drawn person's recorded order."""
        return self.recorded(task, int(rng.integers(len(self.orders))))

    def subset(self, indices) -> RecordedUser:
        """The same population restricted to the people at `indices`."""
        idx = [int(i) for i in indices]
        return RecordedUser(self.name, tuple(self.people[i] for i in idx),
                            tuple(self.orders[i] for i in idx), self.description,
                            self.provenance)


User = VirtualUser | RecordedUser
