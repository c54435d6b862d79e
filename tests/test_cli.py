"""The command line answers at once: `taskpref --help` imports no command's module, and
`taskpref X --help` of every command, a tool's or a service's, shows X's options without
importing numpy, scipy, numba, Rerun, Zenoh, Matplotlib, MCAP, rich and the like (a command
imports them when it runs: tools/cli.py; a package's face imports its modules when a name is
first used: services/core/lazy.py). Checked in a fresh interpreter, by what is in sys.modules
afterwards: the guard does not depend on how busy the machine is.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from taskpref.tools.cli import COMMANDS

HEAVY = ("numpy", "scipy", "numba", "threadpoolctl", "rerun", "zenoh", "matplotlib", "mcap",
         "zstandard", "aiohttp", "cryptography", "rich", "pandas", "playwright", "rclpy")

HELP = """
import json, sys
from taskpref.tools.cli import main
try:
    main(sys.argv[2:])
except SystemExit as exit:
    code = exit.code
loaded = sorted({m.split(".")[0] for m in sys.modules} & set(json.loads(sys.argv[1])))
ours = sorted(m for m in sys.modules if m.startswith("taskpref."))
print(json.dumps({"code": code, "loaded": loaded, "ours": ours}))
"""


def help_of(*argv: str) -> tuple[str, dict]:
    """`taskpref ARGV` (a --help) in a new interpreter: its help text, and what it loaded."""
    done = subprocess.run([sys.executable, "-c", HELP, json.dumps(HEAVY), *argv],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    text, _, last = done.stdout.rstrip().rpartition("\n")
    return text, json.loads(last)


def test_the_top_level_help_imports_no_command():
    text, seen = help_of("--help")
    assert seen["code"] == 0
    assert all(name in text for name in COMMANDS), text
    assert seen["loaded"] == []
    assert seen["ours"] == ["taskpref.tools", "taskpref.tools.cli"]


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_a_command_shows_its_options_without_the_heavy_libraries(command):
    text, seen = help_of(command, "--help")
    assert seen["code"] == 0
    assert text.startswith(f"usage: taskpref {command}"), text
    own = [line for line in text.splitlines() if line.startswith("  ") and "--help" not in line]
    assert own, text  # its own options (or actions), not just --help
    assert seen["loaded"] == [], f"taskpref {command} --help imports {seen['loaded']}"


def test_every_command_module_is_importable_alone_without_the_heavy_libraries():
    """Importing a command module (as the help does) loads only what its options need."""
    modules = [module for module, _ in COMMANDS.values()]
    code = ("import importlib, json, sys\n"
            f"for m in {modules!r}: importlib.import_module(m)\n"
            f"print(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r}))))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) == []


def test_the_options_spell_the_core_s_criteria():
    from taskpref.services.core import Criterion
    from taskpref.tools.bench import selection
    from taskpref.tools.experiments import simulate

    assert set(selection.CRITERIA) == {c.value for c in Criterion}
    assert set(simulate.CRITERIA) == {c.value for c in Criterion} | {"both"}
