"""taskpref installed from its wheel, run outside the repository.

The wheel is built from this clone (without a warning, and without tools/dev) and installed
into a new virtual environment; `taskpref demo` then runs in an empty directory: it must find
its task, users and configurations in the installed package, and write its recording there.

The new environment's dependencies (numpy, scipy, zenoh, rerun, ...) are this environment's,
through a .pth file: installing them again takes a minute and proves nothing about taskpref.
taskpref itself comes from the wheel only (checked: where it is imported from).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from dataclasses import dataclass
from pathlib import Path

import pytest
from helpers import free_endpoint
from mcap.reader import make_reader
from taskpref.schemas.keys import parse_channel_key

ROOT = Path(__file__).resolve().parent.parent
DEMO_TIMEOUT_S = 180.0
NOT_SOURCES = (".git", ".venv", "build", "*.egg-info", "out", "node_modules", "__pycache__",
               ".pytest_cache", ".ruff_cache", ".hypothesis")


def _run(args: list[str], cwd: Path, timeout_s: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=timeout_s,
                          stdin=subprocess.DEVNULL, env=dict(os.environ, PYTHONUNBUFFERED="1"))


@dataclass(frozen=True)
class Built:
    wheel: Path
    output: str  # what pip and the build backend printed (pip -v shows the backend's lines)


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Built:
    """The wheel, built from a copy of the clone: a build leaves build/ behind, whose stale
    files a later build of the clone would ship."""
    source = tmp_path_factory.mktemp("source") / "taskpref"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(*NOT_SOURCES))
    out = tmp_path_factory.mktemp("wheel")
    # The build backend is this environment's (the test extra): no isolated build environment.
    # PYTHONDONTWRITEBYTECODE makes setuptools warn that it compiles nothing (a wheel holds
    # no bytecode anyway): that says nothing of the package, so the build runs without it.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    done = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                           "--no-build-isolation", "--disable-pip-version-check", "-v",
                           "-w", str(out), str(source)], cwd=out, capture_output=True,
                          text=True, timeout=300, stdin=subprocess.DEVNULL, env=env)
    assert done.returncode == 0, done.stdout + done.stderr
    (found,) = out.glob("taskpref-*.whl")
    return Built(found, done.stdout + done.stderr)


@pytest.fixture(scope="module")
def wheel(built) -> Path:
    return built.wheel


def test_the_wheel_builds_without_a_warning(built):
    assert "Building wheel for taskpref" in built.output, built.output
    warned = [line for line in built.output.splitlines()
              if re.search(r"warn|would be ignored", line, re.IGNORECASE)]
    assert warned == [], "\n".join(warned)


@pytest.fixture(scope="module")
def venv(tmp_path_factory, wheel) -> Path:
    """A new virtual environment with the wheel installed; its bin/ directory."""
    root = tmp_path_factory.mktemp("venv") / "env"
    done = _run([sys.executable, "-m", "venv", "--without-pip", str(root)], cwd=root.parent)
    assert done.returncode == 0, done.stderr
    python = root / "bin" / "python"
    site = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                     cwd=root).stdout.strip())
    ours = {sysconfig.get_path("purelib"), sysconfig.get_path("platlib")}
    (site / "dependencies.pth").write_text("".join(f"{p}\n" for p in sorted(ours)))
    done = _run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps",
                 "--quiet", str(wheel)], cwd=root)
    assert done.returncode == 0, done.stderr
    return root / "bin"


def test_the_wheel_holds_every_shipped_file_and_the_licence(wheel):
    data = ("deploy", "schemas/json", "services/ui/static")
    tracked = _run(["git", "ls-files", *data], cwd=ROOT).stdout.split()
    shipped = [p for p in tracked if not p.endswith(".md")]
    assert {p.split("/")[0] for p in shipped} == {"deploy", "schemas", "services"}, shipped
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        licence = next(n for n in names if n.endswith(".dist-info/licenses/LICENSE"))
        assert z.read(licence) == (ROOT / "LICENSE").read_bytes()
    missing = [p for p in shipped if f"taskpref/{p}" not in names]
    assert missing == [], f"not in the wheel: {missing}"
    assert "Apache License" in (ROOT / "LICENSE").read_text()


def test_the_development_scripts_are_not_in_the_wheel(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
    assert "taskpref/tools/cli.py" in names and "taskpref/tools/run/up.py" in names
    assert [n for n in names if n.startswith("taskpref/tools/dev")] == []
    assert (ROOT / "tools" / "dev" / "screenshot_ui.py").is_file()


def test_the_installed_demo_runs_in_an_empty_directory(tmp_path, venv):
    where = _run([str(venv / "python"), "-c",
                  "import taskpref.schemas.shipped as s; print(s.__file__); print(s.DEPLOY_DIR)"],
                 cwd=tmp_path)
    module, deploy = where.stdout.split()
    assert module.startswith(str(venv.parent)) and deploy.startswith(str(venv.parent)), (
        where.stdout + where.stderr)

    empty = tmp_path / "empty"
    empty.mkdir()
    done = _run([str(venv / "taskpref"), "demo", "--endpoint", free_endpoint(),
                 "--robot", "installed", "--session", "wheel", "--user", "deli"], cwd=empty,
                timeout_s=DEMO_TIMEOUT_S)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "What I have learned:" in done.stdout, done.stdout + done.stderr
    (recording,) = (empty / "out" / "demos" / "wheel").glob("*.mcap")  # the run's own folder
    with open(recording, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 0
    channels = {parse_channel_key(c.topic)[2] for c in summary.channels.values()
                if c.topic.startswith("taskpref/installed/wheel/")}
    assert {"action", "question", "answer", "model"} <= channels, channels
    assert (empty / "out" / "demos" / "wheel" / "wheel.rrd").is_file()


def test_the_installed_services_refuse_a_missing_file_in_one_line(tmp_path, venv):
    done = _run([str(venv / "taskpref"), "learner", "--task", "nosuch", "--robot", "installed"],
                cwd=tmp_path, timeout_s=60.0)
    assert done.returncode == 2, done.stderr
    assert done.stderr == ("taskpref learner: error: nosuch: $: cannot read: No such file or"
                           " directory\n")
