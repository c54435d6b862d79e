"""A study's progress: which participant has done which condition, kept in a JSON file in
the study's output folder (`--out`), so the experimenter can stop and go on.

    {"study": "paper",
     "participants": {"p01": {"order": ["passive", "active", "threshold"],
                              "consent": "given",
                              "sessions": {"passive": {"session": "paper-p01-passive",
                                                       "state": "done", ...}}}}}

A condition is "started" when its session began and "done" when it ended and the recorder
held all of it; a started condition is taken up again (the same session: the learner
resumes it from its snapshot, the capture from where the learner stands). Each change is
written atomically: a stop at any moment leaves the file whole.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from taskpref.tools.report.output import write_json
from taskpref.tools.study.counterbalance import orders

if TYPE_CHECKING:
    from taskpref.schemas.study import Study

__all__ = ["Progress", "Step", "default_progress_path", "participant_orders"]


def default_progress_path(study: Study, out: Path, *, virtual: bool) -> Path:
    """<out>/<study>.progress.json (<study>.virtual.progress.json for a run of virtual
    people, which must never mark a real participant done). A progress file beside the
    study file, where it was kept before, is used as long as it is there; never one beside
    a study shipped inside the package."""
    from taskpref.schemas.shipped import is_shipped

    suffix = ".virtual.progress.json" if virtual else ".progress.json"
    beside = study.path.with_name(study.path.stem + suffix)
    if beside.is_file() and not is_shipped(study.path):
        return beside
    return out / (study.name + suffix)


def participant_orders(study: Study) -> dict[str, list[str]]:
    """Each participant's order of condition ids: participant i takes row i of the design
    (modulo its rows)."""
    rows = orders(study.counterbalance, len(study.conditions))
    ids = [c.id for c in study.conditions]
    return {p.id: [ids[c] for c in rows[n % len(rows)]]
            for n, p in enumerate(study.participants)}


@dataclass(frozen=True)
class Step:
    """One session of the study: a participant's condition at its place in their order."""

    participant: str
    condition: str
    position: int
    order: tuple[str, ...]
    session: str


@dataclass
class Progress:
    path: Path
    study: Study
    data: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path, study: Study) -> Progress:
        """The progress file (a fresh one if there is none), checked against the study: the
        order of a participant who has begun must still be the study's (ValueError
        otherwise); those who have not begun take the study's order as it is now."""
        design = participant_orders(study)
        data: dict[str, Any] = {"study": study.name, "participants": {}}
        if path.exists():
            try:
                data = json.loads(path.read_text())
                recorded = data["participants"]
                assert isinstance(recorded, dict) and data["study"] == study.name
            except (OSError, ValueError, KeyError, TypeError, AssertionError):
                raise ValueError(f"{path}: not the progress file of study {study.name!r}"
                                 " (give another --progress, or move it away)") from None
            for pid, entry in list(recorded.items()):
                begun = bool(entry.get("sessions"))
                if not begun:  # nothing done yet: the study's order now is theirs
                    del recorded[pid]
                elif pid not in design:
                    raise ValueError(f"{path}: participant {pid!r} has progress but is no"
                                     f" longer in {study.path}")
                elif entry.get("order") != design[pid]:
                    raise ValueError(f"{path}: participant {pid!r} began with the order"
                                     f" {entry.get('order')}, but {study.path} now gives"
                                     f" {design[pid]}: the design changed mid-study")
        progress = cls(path, study, data)
        for pid, order in design.items():
            data["participants"].setdefault(pid, {"order": order, "consent": None,
                                                  "sessions": {}})
        return progress

    def entry(self, participant: str) -> dict[str, Any]:
        return self.data["participants"][participant]

    def state(self, participant: str, condition: str) -> str | None:
        """None (not begun), "started" or "done"."""
        session = self.entry(participant)["sessions"].get(condition)
        return None if session is None else session["state"]

    def steps(self, participant: str) -> list[Step]:
        order = tuple(self.entry(participant)["order"])
        return [Step(participant, c, n, order, self.study.session_name(participant, c))
                for n, c in enumerate(order)]

    def next_step(self, participant: str | None = None) -> Step | None:
        """The first condition not done, of `participant` or of the first participant (in
        the file's order) who has one."""
        who = [participant] if participant is not None else [p.id for p in
                                                             self.study.participants]
        for pid in who:
            for step in self.steps(pid):
                if self.state(pid, step.condition) != "done":
                    return step
        return None

    def counts(self) -> tuple[int, int]:
        """(sessions done, sessions in the study)."""
        done = sum(self.state(p.id, c.id) == "done" for p in self.study.participants
                   for c in self.study.conditions)
        return done, len(self.study.participants) * len(self.study.conditions)

    def consent(self, participant: str) -> str | None:
        return self.entry(participant)["consent"]

    def begin(self, step: Step, *, consent: str, note: str) -> None:
        entry = self.entry(step.participant)
        entry["consent"] = entry["consent"] or consent
        session = entry["sessions"].setdefault(step.condition, {
            "session": step.session, "position": step.position, "notes": [],
            "recordings": [], "started_ns": time.time_ns()})
        session["state"] = "started"
        if note:
            session["notes"].append(note)
        self.save()

    def notes(self, step: Step) -> list[str]:
        return list(self.entry(step.participant)["sessions"].get(step.condition, {})
                    .get("notes", []))

    def finish(self, step: Step, recordings: list[Path]) -> None:
        session = self.entry(step.participant)["sessions"][step.condition]
        session["state"] = "done"
        session["recordings"] = [str(p) for p in recordings]
        session["finished_ns"] = time.time_ns()
        self.save()

    def save(self) -> None:
        write_json(self.path, self.data)
