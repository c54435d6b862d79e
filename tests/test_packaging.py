"""Packaging: every subpackage is listed in pyproject.toml (deploy/ is the data package), and
the command runs."""

import importlib
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TOP_LEVEL = ("services", "schemas", "tools", "deploy")


def pyproject():
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)


def listed_packages() -> list[str]:
    return pyproject()["tool"]["setuptools"]["packages"]


def packages_on_disk() -> set[str]:
    found = set()
    for top in TOP_LEVEL:
        for init in (ROOT / top).rglob("__init__.py"):
            parts = init.parent.relative_to(ROOT).parts
            if any(p.startswith(".") or p == "__pycache__" for p in parts):
                continue
            found.add(".".join(("taskpref", *parts)))
    return found


def test_every_package_directory_is_listed():
    on_disk = packages_on_disk()
    assert {f"taskpref.{t}" for t in TOP_LEVEL} <= on_disk
    missing = sorted(on_disk - set(listed_packages()))
    assert missing == [], f"add to [tool.setuptools] packages in pyproject.toml: {missing}"


def test_every_listed_package_exists():
    packages = listed_packages()
    assert len(packages) == len(set(packages)), "a package is listed twice"
    package_dir = pyproject()["tool"]["setuptools"]["package-dir"]
    assert package_dir == {f"taskpref.{t}": t for t in TOP_LEVEL}
    for name in packages:
        prefix = max((p for p in package_dir if name == p or name.startswith(p + ".")),
                     key=len, default=None)
        assert prefix is not None, f"{name} is not under a [tool.setuptools.package-dir] entry"
        path = ROOT / package_dir[prefix] / Path(*name[len(prefix):].split(".")[1:])
        assert (path / "__init__.py").is_file(), f"{name}: no {path}/__init__.py"


def test_console_script_is_declared():
    assert pyproject()["project"]["scripts"]["taskpref"] == "taskpref.tools.cli:main"
    module, _, attr = "taskpref.tools.cli:main".partition(":")
    assert callable(getattr(importlib.import_module(module), attr))
    installed = metadata.entry_points(group="console_scripts", name="taskpref")
    assert [e.value for e in installed] == ["taskpref.tools.cli:main"]


def test_cli_help_exits_zero():
    done = subprocess.run(
        [sys.executable, "-m", "taskpref.tools.cli", "--help"],
        capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert "usage" in done.stdout.lower()
