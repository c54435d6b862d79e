"""Packaging: every subpackage and every folder of data files is listed in pyproject.toml,
tools/dev (development scripts) is not, and the command runs."""

import importlib
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TOP_LEVEL = ("services", "schemas", "tools", "deploy")
NOT_SHIPPED = (".py", ".md")  # a folder holding other files is a package of data
DEV = ROOT / "tools" / "dev"


def pyproject():
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)


def listed_packages() -> list[str]:
    return pyproject()["tool"]["setuptools"]["packages"]


def tracked_files() -> list[Path]:
    done = subprocess.run(["git", "ls-files", *TOP_LEVEL], cwd=ROOT, capture_output=True,
                          text=True, check=True)
    return [ROOT / line for line in done.stdout.splitlines()]


def package_name(folder: Path) -> str:
    return ".".join(("taskpref", *folder.relative_to(ROOT).parts))


def code_packages() -> set[str]:
    return {package_name(f.parent) for f in tracked_files() if f.name == "__init__.py"}


def data_packages() -> set[str]:
    return {package_name(f.parent) for f in tracked_files()
            if f.suffix not in NOT_SHIPPED and f.parent != DEV}


def test_every_package_and_data_folder_is_listed():
    on_disk = code_packages() | data_packages()
    assert {f"taskpref.{t}" for t in TOP_LEVEL} <= on_disk
    missing = sorted(on_disk - set(listed_packages()))
    assert missing == [], f"add to [tool.setuptools] packages in pyproject.toml: {missing}"


def test_every_listed_package_exists_and_ships_its_data():
    packages = listed_packages()
    assert len(packages) == len(set(packages)), "a package is listed twice"
    package_dir = pyproject()["tool"]["setuptools"]["package-dir"]
    assert package_dir == {f"taskpref.{t}": t for t in TOP_LEVEL}
    package_data = pyproject()["tool"]["setuptools"]["package-data"]
    code, data = code_packages(), data_packages()
    for name in packages:
        prefix = max((p for p in package_dir if name == p or name.startswith(p + ".")),
                     key=len, default=None)
        assert prefix is not None, f"{name} is not under a [tool.setuptools.package-dir] entry"
        path = ROOT / package_dir[prefix] / Path(*name[len(prefix):].split(".")[1:])
        assert name in code or name in data, f"{name}: {path} holds no __init__.py nor data"
        if name in data:
            files = [f for f in tracked_files() if f.parent == path
                     and f.suffix not in NOT_SHIPPED]
            patterns = package_data.get(name, [])
            unmatched = [f.name for f in files if not any(f.match(p) for p in patterns)]
            assert unmatched == [], f"{name}: [tool.setuptools.package-data] misses {unmatched}"


def test_the_development_scripts_are_no_package():
    assert DEV.is_dir() and any(DEV.glob("*.py"))
    assert not (DEV / "__init__.py").exists()
    assert not any(p.startswith("taskpref.tools.dev") for p in listed_packages())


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
