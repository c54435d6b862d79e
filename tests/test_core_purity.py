"""The learning core and its simulation are pure libraries: no transport, recording or
file-format packages (tests/test_layers.py holds the other import rules)."""

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

SERVICES = Path(__file__).resolve().parent.parent / "services"
CORE = SERVICES / "core"
SIM = SERVICES / "sim"
FORBIDDEN = ("zenoh", "msgspec", "mcap", "rerun")


def forbidden_imports(source: str, filename: str = "<source>") -> list[str]:
    """`file:line module` for every import of a forbidden top-level module."""
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        modules = []
        if isinstance(node, ast.Import):
            modules = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            modules = [node.module]
        elif (
            isinstance(node, ast.Call)
            and (
                (isinstance(node.func, ast.Name) and node.func.id == "__import__")
                or (isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
            )
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            modules = [node.args[0].value]
        found += [
            f"{filename}:{node.lineno} {m}" for m in modules if m.split(".")[0] in FORBIDDEN
        ]
    return found


def test_importing_the_core_loads_no_forbidden_module():
    code = textwrap.dedent(
        f"""
        import sys
        import taskpref.services.core
        import taskpref.services.sim.experiment
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in {FORBIDDEN!r})
        print(",".join(loaded))
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "", f"the core loaded {done.stdout.strip()}"


def test_core_sources_import_no_forbidden_module():
    files = sorted(CORE.rglob("*.py")) + sorted(SIM.rglob("*.py"))
    assert len(files) >= 10 and CORE / "__init__.py" in files and SIM / "__init__.py" in files
    problems = [p for f in files for p in forbidden_imports(f.read_text(), str(f))]
    assert problems == [], "\n".join(problems)


def test_the_scan_finds_every_import_form():
    for line in (
        "import zenoh",
        "import msgspec.toml",
        "from mcap.writer import Writer",
        "import numpy, rerun as rr",
        "def f():\n    from zenoh import Session",
        "importlib.import_module('msgspec.json')",
        "__import__('rerun')",
        "try:\n    import mcap\nexcept ImportError:\n    pass",
    ):
        assert forbidden_imports(line), line
    for line in ("import numpy", "from .engine import X", "from . import msgspec_free",
                 "import zenohish"):
        assert not forbidden_imports(line), line
