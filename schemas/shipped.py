"""The files taskpref ships, and how a command line names them.

The repository's `deploy/` is installed as the package data of `taskpref.deploy` (see
pyproject.toml), so an installed taskpref finds its tasks, users, recorded users and Zenoh
configurations wherever it runs:

    deploy/tasks/*.toml, deploy/tasks/breakfast/*.toml      tasks
    deploy/users/*.toml, deploy/datasets/breakfast/*.toml   virtual and recorded users
    deploy/zenoh/*.json5                                    Zenoh configurations
    deploy/studies/*.toml                                   studies (`taskpref study paper`)
    deploy/systemd/                                         systemd units (docs/operations.md)

On a command line a file is either a path or the name of a shipped file:

    --task sandwich                  deploy/tasks/sandwich.toml
    --task breakfast/tea             deploy/tasks/breakfast/tea.toml
    --user deli                      deploy/users/deli.toml
    --user breakfast/tea             deploy/datasets/breakfast/tea.toml
    --zenoh-config router            deploy/zenoh/router.json5
    taskpref study paper status      deploy/studies/paper.toml
    --task ./my-task.toml            a file of one's own (an existing file always wins)

A name that is neither an existing file nor a shipped one stays a path: reading it fails with
one error naming it (`missing` lists the shipped names).
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path

__all__ = [
    "DEPLOY_DIR",
    "Shipped",
    "TASKS",
    "USERS",
    "STUDIES",
    "ZENOH_CONFIGS",
    "default_task_path",
    "default_user_paths",
    "missing",
    "resolve",
    "task_file",
    "user_file",
    "study_file",
    "zenoh_config_file",
    "is_shipped",
]


def _deploy_dir() -> Path:
    root = files("taskpref.deploy")
    if not isinstance(root, Path):  # a zip import: subprocesses are given paths, not readers
        raise RuntimeError(f"taskpref's data must be installed as files, found {root!r}")
    return root


DEPLOY_DIR = _deploy_dir()


def default_task_path() -> Path:
    """The shipped sandwich task."""
    return DEPLOY_DIR / "tasks" / "sandwich.toml"


def default_user_paths() -> list[Path]:
    """The shipped virtual users, sorted by file name."""
    return sorted((DEPLOY_DIR / "users").glob("*.toml"))


@dataclass(frozen=True)
class Shipped:
    """One kind of shipped file: what it is called, the folders it lives in, its suffix."""

    what: str
    folders: tuple[str, ...]
    suffix: str

    def names(self) -> list[str]:
        """Every shipped file of this kind by the name a command line gives it, sorted."""
        found = set()
        for folder in self.folders:
            base = DEPLOY_DIR / folder
            found.update(p.relative_to(base).with_suffix("").as_posix()
                         for p in base.rglob(f"*{self.suffix}"))
        return sorted(found)

    def path(self, name: str) -> Path | None:
        """The shipped file called `name` ("sandwich", "breakfast/tea", "router.json5"),
        or None."""
        relative = name if name.endswith(self.suffix) else name + self.suffix
        if Path(relative).is_absolute() or ".." in Path(relative).parts:
            return None
        for folder in self.folders:
            candidate = DEPLOY_DIR / folder / relative
            if candidate.is_file():
                return candidate
        return None


TASKS = Shipped("task", ("tasks",), ".toml")
USERS = Shipped("user", ("users", "datasets"), ".toml")
ZENOH_CONFIGS = Shipped("Zenoh configuration", ("zenoh",), ".json5")
STUDIES = Shipped("study", ("studies",), ".toml")


def resolve(kind: Shipped, text: str) -> Path:
    """The file a command line means by `text`: an existing file, else the shipped file of
    that name, else `text` as a path (whose reader then says it is missing)."""
    given = Path(text)
    if given.exists() or not text:
        return given
    return kind.path(text) or given


def missing(kind: Shipped, path: Path) -> str:
    """Why `path` names no file, with the shipped names one could give instead."""
    return (f"{path}: no such file, nor a shipped {kind.what}"
            f" (shipped: {', '.join(kind.names())})")


def _argument_type(kind: Shipped):
    def convert(text: str) -> Path:
        return resolve(kind, text)

    convert.__name__ = f"{kind.what} file"  # what argparse names in its own messages
    return convert


# argparse `type=`s: a path or a shipped name in, a Path out (checked when it is read).
task_file = _argument_type(TASKS)
user_file = _argument_type(USERS)
zenoh_config_file = _argument_type(ZENOH_CONFIGS)
study_file = _argument_type(STUDIES)


def is_shipped(path: Path) -> bool:
    """Whether `path` lies inside the installed package's data (never written beside)."""
    try:
        Path(path).resolve().relative_to(DEPLOY_DIR.resolve())
    except ValueError:
        return False
    return True
