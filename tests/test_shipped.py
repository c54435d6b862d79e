"""A shipped file by name or a file of one's own by path, on every command line."""

import subprocess
import sys
from pathlib import Path

import pytest
from taskpref.schemas.files import default_task_path, default_user_paths
from taskpref.schemas.shipped import DEPLOY_DIR, TASKS, USERS, ZENOH_CONFIGS, missing, resolve


@pytest.mark.parametrize("kind, name, relative", [
    (TASKS, "sandwich", "tasks/sandwich.toml"),
    (TASKS, "sandwich.toml", "tasks/sandwich.toml"),
    (TASKS, "breakfast/tea", "tasks/breakfast/tea.toml"),
    (USERS, "deli", "users/deli.toml"),
    (USERS, "breakfast/tea", "datasets/breakfast/tea.toml"),
    (ZENOH_CONFIGS, "router", "zenoh/router.json5"),
])
def test_a_shipped_name_is_its_file(tmp_path, monkeypatch, kind, name, relative):
    monkeypatch.chdir(tmp_path)
    assert resolve(kind, name) == DEPLOY_DIR / relative


def test_a_file_of_ones_own_wins_over_a_shipped_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sandwich").write_text("mine")
    assert resolve(TASKS, "sandwich").resolve() == tmp_path / "sandwich"
    assert resolve(TASKS, str(tmp_path / "other.toml")) == tmp_path / "other.toml"  # missing


@pytest.mark.parametrize("name", ["nosuch", "../tasks/sandwich", "/tasks/sandwich", ""])
def test_anything_else_stays_a_path(tmp_path, monkeypatch, name):
    monkeypatch.chdir(tmp_path)
    assert resolve(TASKS, name) == Path(name)


def test_the_defaults_and_names_are_the_shipped_files():
    assert default_task_path() == TASKS.path("sandwich")
    assert [p.stem for p in default_user_paths()] == ["classic", "deli", "garden", "stacked"]
    assert "breakfast/tea" in USERS.names() and "deli" in USERS.names()
    assert missing(USERS, "nosuch") == (
        "nosuch: no such file, nor a shipped user (shipped: " + ", ".join(USERS.names()) + ")")


def test_up_names_a_missing_file_and_the_shipped_ones(tmp_path):
    done = subprocess.run([sys.executable, "-m", "taskpref.tools.cli", "up", "--task", "sandwhich",
                           "--robot", "shipped-names"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert done.returncode == 2
    assert done.stderr == (f"taskpref up: error: --task {missing(TASKS, 'sandwhich')}\n")
    assert "breakfast/tea, sandwich)" in done.stderr
