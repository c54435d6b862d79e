"""The import rules of the layers (docs/development.md, "Layers"), read from the sources.

Layers, innermost first; a module may import its own layer and the layers inside it:

    core      services/core      the learning core: numpy, scipy, numba, threadpoolctl only
    sim       services/sim       virtual users, teachers, experiments: as pure as the core
    schemas   schemas/           the wire messages, keys, file formats, JSON Schemas
    kit       services/kit       the Bus protocol, boundary, ordering, worker, liveliness
    runtime   services/runtime   the Zenoh bus: the only room that imports zenoh
    service   services/<name>    learner, dialogue, capture, recorder, dashboard, ui, ros2
    tools     tools/             the command line, orchestration, experiments, recordings

A service uses another service only through that package's public face (the names its
`__init__` exports), never its modules, and builds no class on another service's classes
(that service would call back into it: the way between two services goes one way); nothing
in services/ or schemas/ imports tools/, and nothing installed imports tools/dev/
(development scripts, not in the wheel).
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
SERVICES = ("learner", "dialogue", "capture", "recorder", "dashboard", "ui", "ros2")
LAYERS = ("core", "sim", "schemas", "kit", "runtime", "service", "tools")
PURE = {"numpy", "scipy", "numba", "threadpoolctl"}  # what core and sim may import beside stdlib
ROS = {"rclpy", "std_msgs", "rosidl_runtime_py"}  # ROS 2's Python: services/ros2 alone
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
        if top in ROS and room != "ros2":
            problems.append(f"{imp.where} imports {top}: only services/ros2 may (rclpy is the"
                            " optional group ros2)")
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


def callbacks(module: str, source: str, where: str) -> list[str]:
    """A service's classes built on another service's classes: that service would call back
    into this one through the methods it overrides."""
    own = layer_of(module)
    if own is None or own[0] != "service":
        return []
    tree = ast.parse(source, where)
    taken: dict[str, str] = {}  # name -> the service it was taken from
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            target = layer_of(node.module)
            if target is not None and target[0] == "service" and target[1] != own[1]:
                taken.update({a.asname or a.name: target[1] for a in node.names})
    return [f"{where}:{node.lineno} class {node.name} is built on {taken[base.id]}'s"
            f" {base.id}: {taken[base.id]} would call back into {own[1]} (hand it what it"
            " needs instead)"
            for node in ast.walk(tree) if isinstance(node, ast.ClassDef)
            for base in node.bases if isinstance(base, ast.Name) and base.id in taken]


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
            source, where = path.read_text(), str(path.relative_to(root))
            found = imports_of(source, module, path.name == "__init__.py", where)
            problems += violations(module, found, public)
            problems += callbacks(module, source, where)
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


def test_only_the_ros2_node_imports_rclpy():
    assert _problems_of("taskpref.services.ros2.node", "import rclpy") == []
    (problem,) = _problems_of("taskpref.tools.recordings.export",
                              "from std_msgs.msg import String")
    assert "only services/ros2 may" in problem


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


def test_no_service_builds_on_another_services_classes():
    """The page's sources were the ui's subclasses of the capture's, so the capture called
    back into the ui; now the capture and the dialogue own them and the ui feeds them."""
    source = textwrap.dedent("""
        from taskpref.services.capture import PersonActions, Signal
        class WebActions(PersonActions):
            pass
        class Local:
            pass
    """)
    (problem,) = callbacks("taskpref.services.ui.sources", source, "ui/sources.py")
    assert problem.startswith("ui/sources.py:3 class WebActions is built on capture's")
    assert callbacks("taskpref.services.capture.web", source.replace("taskpref.services.capture",
                                                                     "taskpref.services.kit"),
                     "capture/web.py") == []
    assert callbacks("taskpref.tools.run.up", source, "tools/run/up.py") == []  # tools may
