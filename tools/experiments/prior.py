"""Fit a population prior to earlier people and write it into a task file, or measure what
it is worth on held-out people.

    taskpref prior fit DATASET-or-RECORDING... -o TASK.toml [--task TASK.toml] [--force]
    taskpref prior measure DATASET... [--seeds 20] [--demos 1,2,5]

`fit` reads recorded orders (a dataset file of `[[people]]`, as deploy/datasets/, one
demonstration per person) or MCAP recordings made by the system (a person is a session: its
ActionObserved messages by demonstration, an action taken back left out, demonstrations that
ended only), checks every action against the task, fits each row's strength by the
held-out (leave one person out) likelihood (services/core/population.py) and writes the task
file with its `[population]` section (schemas/task_file.py; docs/learning.md). The task is
--task, else the recordings' own (their first session's SessionConfigured), else the shipped
task the dataset names. A folder stands for its *.mcap and *.toml files (a dataset of another
task skipped). `measure` compares a passive learner from the task's prior and from one
fitted to other people, on people held out (docs/learning.md, "A prior fitted to earlier
people").
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

from taskpref.schemas.shipped import USERS, resolve, task_file

if TYPE_CHECKING:
    from taskpref.services.core.population import PopulationPrior
    from taskpref.services.core.task import Task

__all__ = ["add_arguments", "run", "read_people", "render_population", "strip_population",
           "People"]

_MAGIC = b"\x89MCAP0\r\n"  # tools/recordings/recording.py's MAGIC, without importing mcap
COMMENT = ("# A prior fitted to earlier people by `taskpref prior fit` (docs/learning.md):\n"
           "# a row's alpha is its [priors] plus strength times frequencies. Fit again rather\n"
           "# than edit it.\n")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    fit = sub.add_parser("fit", help="fit a prior to recorded people; write the task file",
                         description=__doc__.split("\n\n")[0])
    fit.add_argument("inputs", nargs="+", metavar="DATASET-or-RECORDING",
                     help="dataset files (a path or a shipped name: breakfast/tea), MCAP"
                          " recordings, or folders of them")
    fit.add_argument("-o", "--out", type=Path, required=True, metavar="TASK.toml",
                     help="the task file to write, with its [population] section")
    fit.add_argument("--task", type=task_file, metavar="TASK",
                     help="the task (a path or a shipped name; default: the recordings' own,"
                          " else the shipped task the dataset names)")
    fit.add_argument("--force", action="store_true", help="overwrite an existing --out")
    fit.add_argument("--quiet", action="store_true", help="no progress on stderr")
    measure = sub.add_parser("measure", help="KL and held-out log-loss with and without it",
                             description=__doc__.split("\n\n")[0])
    measure.add_argument("inputs", nargs="+", metavar="DATASET",
                         help="dataset files (a path or a shipped name: breakfast/tea)")
    measure.add_argument("--task", type=task_file, metavar="TASK",
                         help="the task (default: the shipped task each dataset names)")
    measure.add_argument("--seeds", type=int, default=20, help="splits per dataset (20)")
    measure.add_argument("--demos", default="1,2,5", metavar="N,...",
                         help="demonstrations the learner has seen (1,2,5)")
    measure.add_argument("--held-out", type=float, default=0.2,
                         help="fraction of the people held out (0.2)")


def run(args: argparse.Namespace) -> int:
    return _fit(args) if args.action == "fit" else _measure(args)


# -- reading people ---------------------------------------------------------------------------


@dataclass
class People:
    """Demonstrations (action indices) by person, and what was read."""

    names: list[str] = field(default_factory=list)
    demos: list[list[list[int]]] = field(default_factory=list)
    sources: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # said on stderr

    @property
    def demonstrations(self) -> int:
        return sum(len(d) for d in self.demos)


def _is_recording(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(_MAGIC)) == _MAGIC
    except OSError:
        return False


def _expand(inputs: list[str]) -> list[tuple[Path, bool]]:
    """(file, named explicitly) of each input; a folder's *.mcap and *.toml files."""
    out: list[tuple[Path, bool]] = []
    for text in inputs:
        path = resolve(USERS, text)
        if path.is_dir():
            found = sorted([*path.glob("*.mcap"), *path.glob("*.toml")])
            if not found:
                raise ValueError(f"{path}: a folder without *.mcap or *.toml files")
            out += [(p, False) for p in found]
        else:
            out.append((path, True))
    return out


def _source(path: Path) -> str:
    """How the file is named in `fitted_from`: a shipped one as deploy/..., else as given."""
    from taskpref.schemas.shipped import DEPLOY_DIR, is_shipped

    if is_shipped(path):
        return f"deploy/{Path(path).resolve().relative_to(DEPLOY_DIR.resolve()).as_posix()}"
    return str(path)


def _dataset_task_name(path: Path) -> str | None:
    """The task a dataset file says it is of (`task`, else its `name`)."""
    from taskpref.schemas.file_errors import decode, read

    raw = decode(read(path), dict, path)
    name = raw.get("task", raw.get("name"))
    return name if isinstance(name, str) else None


def read_people(inputs: list[str], task: Task, progress=None) -> People:
    """Every person of the inputs; ValueError naming the file (and session, demonstration,
    step) of an action the task does not have."""
    from taskpref.schemas.files import load_user
    from taskpref.services.sim.virtual_users import RecordedUser

    people = People()
    sessions: dict[tuple[str, str], dict[int, dict[int, str]]] = {}
    ended: dict[tuple[str, str], set[int]] = {}
    for path, explicit in _expand(inputs):
        if _is_recording(path):
            _read_recording(path, task, explicit, sessions, ended, people.skipped)
            people.sources.append(_source(path))
        else:
            if not explicit and _dataset_task_name(path) != task.name:
                people.skipped.append(f"{path}: a dataset of another task")
                continue
            user = load_user(path, task)
            if not isinstance(user, RecordedUser):
                raise ValueError(f"{path}: a virtual user's recipe, not recorded people"
                                 " ([[people]])")
            for i, person in enumerate(user.people):
                people.names.append(f"{path.stem}/{person}")
                people.demos.append([user.recorded(task, i)])
            people.sources.append(_source(path))
        if progress is not None:
            progress(str(path))
    for (robot, session), demos in sessions.items():
        done = [d for d in sorted(demos) if d in ended.get((robot, session), set())
                and demos[d]]
        if len(done) < len(demos):
            people.skipped.append(f"session {session}: {len(demos) - len(done)} unfinished"
                                  " demonstration(s) left out")
        if done:
            people.names.append(f"{robot}/{session}")
            people.demos.append([[task.index(a) for _, a in sorted(demos[d].items())]
                                 for d in done])
    return people


def _read_recording(path: Path, task: Task, explicit: bool, sessions: dict, ended: dict,
                    skipped: list[str]) -> None:
    """Add the recording's sessions of `task`: a session of another task (its learner's
    SessionConfigured says so) is an error in a file named, skipped in a folder."""
    from taskpref.schemas import keys
    from taskpref.schemas.messages import (
        ActionObserved,
        ActionRetracted,
        DemoEnded,
        SessionConfigured,
    )
    from taskpref.schemas.task_file import unknown_action
    from taskpref.tools.recordings.recording import open_recording

    own: dict[tuple[str, str], dict[int, dict[int, str]]] = {}
    own_ended: dict[tuple[str, str], set[int]] = {}
    other: dict[tuple[str, str], str] = {}
    with open_recording(path) as rec:
        for m in rec.messages({"config", "demo", "action"}):
            message = keys.decoder_for(m.channel).decode(m.payload)
            who = (m.robot, m.session)
            if isinstance(message, SessionConfigured) and message.task != task.name:
                other.setdefault(who, message.task)
            elif isinstance(message, DemoEnded):
                own_ended.setdefault(who, set()).add(message.demo)
            elif isinstance(message, ActionObserved):
                steps = own.setdefault(who, {}).setdefault(message.demo, {})
                steps[message.step] = message.action
            elif isinstance(message, ActionRetracted):
                steps = own.get(who, {}).get(message.demo, {})
                if steps.get(message.step) == message.action:
                    del steps[message.step]
    for (robot, session), name in other.items():
        if explicit:
            raise ValueError(f"{path}: session {session}: a session of task {name!r},"
                             f" expected {task.name!r}")
        skipped.append(f"{path}: session {session}: a session of task {name!r}")
        own.pop((robot, session), None)
    for who, demos in own.items():
        for demo, steps in demos.items():
            for step, action in steps.items():
                if action not in task.ids:
                    raise ValueError(f"{path}: session {who[1]}, demonstration {demo}, step"
                                     f" {step}: " + unknown_action(action, task.ids))
        merged = sessions.setdefault(who, {})
        for demo, steps in demos.items():
            merged.setdefault(demo, {}).update(steps)
        ended.setdefault(who, set()).update(own_ended.get(who, set()))


def _recordings_task(inputs: list[str]) -> tuple[str, str] | None:
    """(text, where) of the first recorded session's task file, if any input is a recording."""
    from taskpref.schemas import keys
    from taskpref.tools.recordings.recording import open_recording

    for path, _ in _expand(inputs):
        if _is_recording(path):
            with open_recording(path) as rec:
                for m in rec.messages({"config"}):
                    conf = keys.decoder_for("config").decode(m.payload)
                    if conf.task_toml is not None:
                        return conf.task_toml, f"<task of session {m.session} in {path}>"
    return None


def _shipped_task(name: str | None) -> Path | None:
    from taskpref.schemas.files import load_task
    from taskpref.schemas.shipped import TASKS

    for shipped in TASKS.names():
        path = TASKS.path(shipped)
        if path is not None and load_task(path, population=False).name == name:
            return path
    return None


def _task_text(args: argparse.Namespace) -> tuple[str, str]:
    """(text, path for errors) of the task file."""
    from taskpref.schemas.file_errors import read

    if args.task is not None:
        return read(args.task).decode("utf-8", "replace"), str(args.task)
    found = _recordings_task(args.inputs)
    if found is not None:
        return found
    for path, _ in _expand(args.inputs):
        shipped = None if _is_recording(path) else _shipped_task(_dataset_task_name(path))
        if shipped is not None:
            return shipped.read_text(), str(shipped)
    raise ValueError("no --task, and neither a recorded session's task nor a shipped task of"
                     " the dataset's name: give --task")


# -- the [population] section -------------------------------------------------------------


_SECTION = re.compile(r"\s*\[\s*population\s*[.\]]")
_HEADER = re.compile(r"\s*\[")


def strip_population(text: str) -> str:
    """The task file without its [population] tables (and the comment written above them)."""
    out: list[str] = []
    inside = False
    for line in text.splitlines(keepends=True):
        if _HEADER.match(line):
            inside = bool(_SECTION.match(line))
        if not inside:
            out.append(line)
    kept = "".join(out)
    if kept.rstrip().endswith(COMMENT.rstrip()):
        kept = kept.rstrip()[: -len(COMMENT.rstrip())]
    return kept.rstrip() + "\n"


def _number(x: float) -> str:
    return repr(float(x))  # the shortest text that reads back as the same double


def render_population(prior: PopulationPrior, sources: list[str], at: datetime) -> str:
    """The [population] section of `prior` (its frequencies written in full precision, so
    that the file gives the fitted prior bit for bit)."""
    from taskpref.schemas.file_errors import toml_key

    task = prior.task
    ids = task.ids
    lines = [COMMENT.rstrip(), "[population]",
             "fitted_from = [" + ", ".join(_string(s) for s in sources) + "]",
             f"fitted_at = {at.astimezone(UTC).strftime('%Y-%m-%dT%H:%M:%SZ')}",
             f"people = {prior.people}",
             f"demonstrations = {prior.demonstrations}",
             f"held_out_log_likelihood = {_number(prior.held_out)}",
             f"plain_log_likelihood = {_number(prior.plain)}",
             "strengths = [" + ", ".join(_number(s) for s in prior.strengths) + "]"]
    for row in range(task.k + 1):
        freq = prior.frequencies[row]
        if not freq.any():
            continue  # nobody took the row: it keeps [priors]
        header = "start" if row == 0 else f"transitions.{toml_key(ids[row - 1])}"
        entries = ", ".join(f"{toml_key(ids[j])} = {_number(f)}" for j, f in enumerate(freq)
                            if f > 0)
        lines += ["", f"[population.{header}]", f"strength = {_number(prior.strength[row])}",
                  f"frequencies = {{ {entries} }}"]
    return "\n".join(lines) + "\n"


def _string(s: str) -> str:
    import json

    return json.dumps(s)  # a TOML basic string


# -- fit ------------------------------------------------------------------------------------


class _Progress:
    """A bar on a terminal; a plain line every ~10% otherwise; nothing when quiet."""

    def __init__(self, what: str, total: int, quiet: bool):
        from taskpref.tools.report.progress import TerminalBar

        self.what, self.total, self.quiet, self.done = what, total, quiet, 0
        self.step = max(1, math.ceil(total / 10))
        self.started = time.perf_counter()
        self.terminal = TerminalBar(f"[bold]prior {what}", total, quiet)

    def __enter__(self):
        self.terminal.__enter__()
        return self

    def __exit__(self, *exc):
        self.terminal.__exit__(*exc)

    def __call__(self, _=None) -> None:
        self.done += 1
        if self.terminal.bar is not None:
            self.terminal.bar.update(self.terminal.task, advance=1)
        elif not self.quiet and time.perf_counter() - self.started > 2 and (
                self.done % self.step == 0 or self.done == self.total):  # a long one
            print(f"prior fit: {self.what} {self.done}/{self.total} in"
                  f" {time.perf_counter() - self.started:.0f} s", file=sys.stderr, flush=True)


def _fit(args: argparse.Namespace) -> int:
    import numpy as np
    from taskpref.schemas.files import parse_task
    from taskpref.services.core.population import fit_population_prior

    out: Path = args.out
    if out.exists() and not args.force:
        raise ValueError(f"{out}: exists; give --force to overwrite it")
    text, where = _task_text(args)
    task = parse_task(text, path=where, population=False)
    with _Progress("reading", len(_expand(args.inputs)), args.quiet) as progress:
        people = read_people(args.inputs, task, progress)
    for note in people.skipped:
        print(f"prior fit: {note}", file=sys.stderr)
    if len(people.demos) < 2:
        raise ValueError(f"{', '.join(args.inputs)}: {len(people.demos)} person(s) of task"
                         f" {task.name!r}; a prior held out person by person needs at least 2")
    with _Progress("holding out people", len(people.demos), args.quiet) as progress:
        prior = fit_population_prior(task, people.demos, progress=progress)
    body = strip_population(text) + "\n" + render_population(
        prior, people.sources, datetime.now(UTC))
    written = parse_task(body, path=out)  # what the learner will read: the fitted prior exactly
    if not (np.array_equal(written.start_prior, prior.task.start_prior)
            and np.array_equal(written.transition_prior, prior.task.transition_prior)):
        raise RuntimeError("the written [population] does not read back as the fitted prior")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(body)
    tmp.replace(out)
    print(report(prior, people, task))
    print(f"prior fit: wrote {out}")
    return 0


def report(prior: PopulationPrior, people: People, task: Task) -> str:
    """What was fitted, in a few lines."""
    d = prior.demonstrations
    held, plain = prior.held_out / d, prior.plain / d
    rows = ["start", *task.ids]
    taken = [f"{rows[r]} {prior.strength[r]:g}" for r in range(task.k + 1)
             if prior.frequencies[r].any()]
    return "\n".join([
        f"prior fit: task {task.name!r}: {prior.people} people, {d} demonstrations"
        f" ({', '.join(people.sources)})",
        f"  held-out log-likelihood per demonstration (leave one person out): {held:.3f}"
        f" fitted, {plain:.3f} under the task's plain prior ({held - plain:+.3f} nats)",
        f"  strengths by row (from {', '.join(f'{s:g}' for s in prior.strengths)}):"
        f" {', '.join(taken)}; rows nobody took keep the task's prior",
    ])


# -- measure --------------------------------------------------------------------------------


def _measure(args: argparse.Namespace) -> int:
    import numpy as np
    from taskpref.schemas.files import load_task, load_user
    from taskpref.services.core.model import TaskModel
    from taskpref.services.core.population import fit_population_prior
    from taskpref.services.sim.experiment import held_out_log_loss

    demos = [int(n) for n in args.demos.split(",")]
    if not demos or min(demos) < 0:
        raise ValueError(f"--demos: expected numbers >= 0, got {args.demos!r}")
    rows: dict[tuple[str, int], list[list[float]]] = {}
    for text in args.inputs:
        path = resolve(USERS, text)
        task_path = args.task or _shipped_task(_dataset_task_name(path))
        if task_path is None:
            raise ValueError(f"{path}: no shipped task of its name; give --task")
        task = load_task(task_path, population=False)
        user = load_user(path, task)
        n = len(user.people)
        for seed in range(args.seeds):
            order = np.random.default_rng(seed).permutation(n)
            n_held = max(1, round(args.held_out * n))
            held, rest = order[:n_held], order[n_held:]
            truth = TaskModel(np.ones(task.k), np.ones((task.k, task.k)))
            for i in rest:
                truth.observe_demonstration(user.recorded(task, i))
            held_demos = [user.recorded(task, i) for i in held]
            for m in demos:
                shown, earlier = rest[:m], rest[m:]
                fitted = fit_population_prior(
                    task, [[user.recorded(task, i)] for i in earlier]).task
                for name, start in (("plain", task), ("fitted", fitted)):
                    model = TaskModel.from_prior(start)
                    for i in shown:
                        model.observe_demonstration(user.recorded(task, i))
                    rows.setdefault((name, m), []).append(
                        [model.kl_from(truth), held_out_log_loss(model, held_demos)])
    print(f"prior measure: {', '.join(args.inputs)}; {args.seeds} splits each, "
          f"{args.held_out:.0%} of the people held out; mean over splits")
    print("| demonstrations | KL, task's prior | KL, fitted | log-loss, task's prior |"
          " log-loss, fitted |")
    print("|---|---|---|---|---|")
    for m in demos:
        plain, fitted = np.mean(rows[("plain", m)], 0), np.mean(rows[("fitted", m)], 0)
        print(f"| {m} | {plain[0]:.3f} | {fitted[0]:.3f} | {plain[1]:.3f} | {fitted[1]:.3f} |")
    return 0
