"""The import rules of the layers (docs/development.md, "Layers"), read from the sources.

Layers, innermost first; a module may import its own layer and the layers inside it:

    core      services/core      the learning core: numpy, scipy, numba, threadpoolctl only
    sim       services/sim       virtual users, teachers, experiments: as pure as the core
    schemas   schemas/           the wire messages, keys, file formats, JSON Schemas
    kit       services/kit       the Bus protocol, boundary, ordering, worker, liveliness
    runtime   services/runtime   the Zenoh bus: the only room that imports zenoh
    service   services/<name>    learner, dialogue, capture, recorder, dashboard, ui
    tools     tools/             the command line, orchestration, experiments, recordings

A service uses another service only through that package's public face (the names its
`__init__` exports), never its modules; nothing in services/ or schemas/ imports tools/, and
nothing installed imports tools/dev/ (development scripts, not in the wheel).
"""

from __future__ import annotations

import ast
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TOP = {"services": "taskpref.services", "schemas": "taskpref.schemas", "tools": "taskpref.tools",
       "deploy": "taskpref.deploy"}
SERVICES = ("learner", "dialogue", "capture", "recorder", "dashboard", "ui")
LAYERS = ("core", "sim", "schemas", "kit", "runtime", "service", "tools")
PURE = {"numpy", "scipy", "numba", "threadpoolctl"}  # what core and sim may import beside stdlib
DEV = "taskpref.tools.dev"  # development scripts (not a package: out of the wheel)


@dataclass(frozen=True)
class Import:
    where: str  # file:line
    module: str  # the module imported (absolute)
    names: tuple[str, ...]  # the names taken from it (from X import a, b)


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    parts[0] = TOP[parts[0]]
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(source: str, module: str, is_package: bool, where: str) -> list[Import]:
    """Every import in the source, relative ones made absolute; lazy ones included."""
    package = module if is_package else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source, where)):
        if isinstance(node, ast.Import):
            found += [Import(f"{where}:{node.lineno}", a.name, ()) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append(Import(f"{where}:{node.lineno}", name,
                                tuple(a.name for a in node.names)))
    return found


def layer_of(module: str) -> tuple[str, str] | None:
    """(layer, room) of a taskpref module; None for another package."""
    parts = module.split(".")
    if parts[0] != "taskpref" or len(parts) < 2:
        return None
    if parts[1] == "schemas":
        return "schemas", "schemas"
    if parts[1] == "tools":
        return "tools", "tools"
    if parts[1] == "deploy":
        return "schemas", "deploy"  # data only
    if parts[1] == "services":
        if len(parts) == 2:
            return "kit", "services"
        room = parts[2]
        if room in ("core", "sim", "kit", "runtime"):
            return room, room
        if room in SERVICES:
            return "service", room
    return None


def violations(module: str, found: list[Import], public: dict[str, set[str]]) -> list[str]:
    """What breaks the rules among one module's imports; public: service -> exported names."""
    own = layer_of(module)
    if own is None:
        return [f"{module}: not in any layer (tests/test_layers.py, LAYERS)"]
    layer, room = own
    problems = []
    for imp in found:
        top = imp.module.split(".")[0]
        if top == "zenoh" and layer != "runtime":
            problems.append(f"{imp.where} imports zenoh: only services/runtime may")
        if layer in ("core", "sim") and top != "taskpref" and top not in PURE and (
                top not in sys.stdlib_module_names):
            problems.append(f"{imp.where} imports {imp.module}: the {layer} layer is pure "
                            f"(stdlib and {', '.join(sorted(PURE))})")
        target = layer_of(imp.module)
        if top != "taskpref":
            continue
        if target is None:
            problems.append(f"{imp.where} imports {imp.module}: not in any layer")
            continue
        their_layer, their_room = target
        if imp.module.startswith(DEV):
            problems.append(f"{imp.where} imports {imp.module}: tools/dev is not installed")
        if LAYERS.index(their_layer) > LAYERS.index(layer):
            problems.append(f"{imp.where} imports {imp.module}: {layer} may not import "
                            f"{their_layer} (layers import only inward)")
        elif their_layer == "service" and layer == "service" and their_room != room:
            face = f"taskpref.services.{their_room}"
            names = set(imp.names) or {"*"}
            if imp.module != face:
                problems.append(f"{imp.where} imports {imp.module}: another service's "
                                f"internals (use {face}, its public face)")
            elif not names <= public.get(their_room, set()):
                problems.append(f"{imp.where} takes {sorted(names - public[their_room])} from "
                                f"{face}: not in its __all__")
    return problems


def public_faces(root: Path = ROOT) -> dict[str, set[str]]:
    """service -> the names its package's __init__ lists in __all__."""
    faces = {}
    for service in SERVICES:
        init = root / "services" / service / "__init__.py"
        names: set[str] = set()
        if init.exists():
            for node in ast.parse(init.read_text()).body:
                if isinstance(node, ast.Assign) and any(
                        isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets):
                    names = set(ast.literal_eval(node.value))
        faces[service] = names
    return faces


def check_tree(root: Path = ROOT) -> list[str]:
    public = public_faces(root)
    problems = []
    for top in TOP:
        for path in sorted((root / top).rglob("*.py")):
            if "dev" in path.relative_to(root).parts[1:2]:
                continue  # development scripts: not part of the package
            module = module_name(path, root)
            found = imports_of(path.read_text(), module, path.name == "__init__.py",
                               str(path.relative_to(root)))
            problems += violations(module, found, public)
    return problems


def test_the_tree_keeps_the_import_rules_of_its_layers():
    problems = check_tree()
    assert problems == [], "\n".join(problems)


def test_every_room_of_the_services_is_in_a_layer():
    rooms = {p.name for p in (ROOT / "services").iterdir()
             if p.is_dir() and (p / "__init__.py").exists()}
    assert rooms == {"core", "sim", "kit", "runtime", *SERVICES}


def _problems_of(module: str, source: str) -> list[str]:
    found = imports_of(textwrap.dedent(source), module, False, f"{module}.py")
    return violations(module, found, public_faces())


def test_an_outward_import_is_refused():
    (problem,) = _problems_of("taskpref.services.core.model",
                              "from taskpref.services.learner.session import LearnerSession")
    assert "core may not import service" in problem and "model.py:1" in problem
    (problem,) = _problems_of("taskpref.schemas.files", "from taskpref.tools.report import output")
    assert "schemas may not import tools" in problem


def test_nothing_installed_imports_the_development_scripts():
    (problem,) = _problems_of("taskpref.tools.run.up",
                              "from taskpref.tools.dev.screenshot_ui import PageDriver")
    assert "tools/dev is not installed" in problem


def test_the_core_and_the_simulation_stay_pure():
    for module in ("taskpref.services.core.learner", "taskpref.services.sim.experiment"):
        (problem,) = _problems_of(module, "def f():\n    import msgspec\n")
        assert "is pure" in problem and ":2" in problem
    (a, b) = _problems_of("taskpref.services.sim.teachers", "import zenoh")
    assert "only services/runtime may" in a and "is pure" in b


def test_only_the_runtime_imports_zenoh():
    assert _problems_of("taskpref.services.runtime.zenoh_bus", "import zenoh") == []
    (problem,) = _problems_of("taskpref.services.kit.bus", "import zenoh")
    assert "only services/runtime may" in problem


def test_a_service_uses_another_only_through_its_public_face():
    assert _problems_of("taskpref.services.ui.main",
                        "from taskpref.services.capture import CaptureService") == []
    (problem,) = _problems_of("taskpref.services.ui.main",
                              "from taskpref.services.capture.main import drive")
    assert "another service's internals" in problem
    (problem,) = _problems_of("taskpref.services.ui.main",
                              "from taskpref.services.dialogue import VirtualTeacher")
    assert "not in its __all__" in problem
    assert _problems_of("taskpref.services.ui.main", "from .server import PageServer") == []
