"""The test tiers (docs/development.md, "Test tiers"): which tests start processes, a
browser, Node.js or network namespaces, read from their code before any runs.

A test's markers are those of the STARTERS it reaches: from the test function and the
fixtures it uses, every name their code uses is looked up in their module, and every function
and class of the test directories (those of the collected test files) so found is read the
same way (a class: all its methods and bases). The project's own code and other libraries are
not read: what of theirs starts something is listed in STARTERS, and a test that starts
processes through the project (a benchmark, a worker pool) carries the marker itself. A test
with a tier marker carries `processes` too, so `-m "not processes"` leaves them all out.

The guard (`forbid_processes`) makes the reading safe: a test without a tier marker that
starts a process anyway fails, saying which marker it needs.

`slow` is given by hand, to a test or to a fixture: a test that uses a fixture made `@slow`
(a whole simulation run for its module, say), itself or through another fixture, is marked
slow when it is collected.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import functools
import importlib.util
import inspect
import multiprocessing.util
import os
import platform
import shutil
import subprocess
import sys
import types
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import netns
import pytest
import system_support
from taskpref.tools.dev import screenshot_ui

TIERS = ("processes", "browser", "node", "netns")

# What starts what. Modules by name (their submodules too), other objects by identity.
STARTER_MODULES = {
    "subprocess": "processes",
    "multiprocessing": "processes",
    "pty": "processes",
    "playwright": "browser",
}
STARTERS: dict[object, str] = {
    os.fork: "processes",
    os.forkpty: "processes",
    os.system: "processes",
    os.popen: "processes",
    os.posix_spawn: "processes",
    os.posix_spawnp: "processes",
    asyncio.create_subprocess_exec: "processes",
    asyncio.create_subprocess_shell: "processes",
    concurrent.futures.ProcessPoolExecutor: "processes",
    screenshot_ui.browser: "browser",
    system_support.check_mcap: "node",
    netns.Network: "netns",
}
_STARTERS = {id(starter): marker for starter, marker in STARTERS.items()}


def slow(fixture_function: Callable) -> Callable:
    """A fixture whose setup alone runs for more than a few seconds (put it under
    `@pytest.fixture`): every test that uses it is marked slow."""
    fixture_function.slow_fixture = True
    return fixture_function


def uses_a_slow_fixture(item: pytest.Item) -> bool:
    fixtures = getattr(item, "_fixtureinfo", None)
    return fixtures is not None and any(
        getattr(d.func, "slow_fixture", False)
        for name in item.fixturenames for d in fixtures.name2fixturedefs.get(name, ()))


# -- reading the tests ---------------------------------------------------------------------


def markers_of(item: pytest.Item, test_dirs: set[Path]) -> set[str]:
    """The tier markers a collected test reaches through its function and fixtures."""
    roots: list[object] = [item.function] if isinstance(item, pytest.Function) else []
    fixtures = getattr(item, "_fixtureinfo", None)
    if fixtures is not None:
        for name in item.fixturenames:
            roots.extend(d.func for d in fixtures.name2fixturedefs.get(name, ()))
    return markers_reached(roots, test_dirs)


def markers_reached(roots: Iterable[object], test_dirs: set[Path]) -> set[str]:
    """The markers of the STARTERS that the objects, read as the module docstring says, reach;
    with `processes` whenever another tier marker is among them."""
    found: set[str] = set()
    seen: set[int] = set()
    todo = list(roots)
    while todo:
        obj = todo.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        marker = _starter(obj)
        if marker is not None:
            found.add(marker)
        if _in_tests(obj, test_dirs):
            todo.extend(_named_by(obj))
    return found | {"processes"} if found else found


def _starter(obj: object) -> str | None:
    if isinstance(obj, types.ModuleType):
        name = obj.__name__
        while name:
            if name in STARTER_MODULES:
                return STARTER_MODULES[name]
            name = name.rpartition(".")[0]
        return None
    return _STARTERS.get(id(obj))


def _in_tests(obj: object, test_dirs: set[Path]) -> bool:
    """Whether obj is a function or class defined in a module of the test directories (but
    this one: its guard starts nothing)."""
    if not isinstance(obj, type | types.FunctionType) or obj.__module__ == __name__:
        return False
    file = getattr(sys.modules.get(obj.__module__ or ""), "__file__", None)
    return file is not None and _directory(file) in test_dirs


@functools.cache
def _directory(file: str) -> Path:
    return Path(file).resolve().parent


def _named_by(obj: type | types.FunctionType) -> Iterator[object]:
    """What a function's code names (its module's globals, and the attributes of modules it
    names that its code names too); for a class, what its methods and bases name."""
    if isinstance(obj, type):
        yield from (base for base in obj.__bases__ if base is not object)
        for member in vars(obj).values():
            if isinstance(member, staticmethod | classmethod):
                yield member.__func__
            elif isinstance(member, property):
                yield from (f for f in (member.fget, member.fset, member.fdel) if f)
            elif isinstance(member, types.FunctionType | type):
                yield member
        return
    function = inspect.unwrap(obj)
    namespace = function.__globals__
    for code in _codes(function.__code__):
        names = set(code.co_names)
        for name in names:
            if name not in namespace:
                continue
            value = namespace[name]
            yield value
            if isinstance(value, types.ModuleType):
                yield from (getattr(value, n) for n in names if n in vars(value))


def _codes(code: types.CodeType) -> Iterator[types.CodeType]:
    """A code object and those nested in it (inner functions, lambdas, comprehensions)."""
    yield code
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            yield from _codes(const)


# -- the guard -----------------------------------------------------------------------------


class UnmarkedProcess(AssertionError):
    """A test without a tier marker started a process."""


# Where every way of starting a process passes (subprocess, os.popen and asyncio through Popen).
CHOKE_POINTS = (
    (subprocess.Popen, "__init__"),
    (os, "fork"),
    (os, "forkpty"),
    (os, "posix_spawn"),
    (os, "posix_spawnp"),
    (os, "system"),
    (multiprocessing.util, "spawnv_passfds"),
)


# Programs a library runs for itself, once, not a service a test starts: matplotlib asks
# fontconfig for the fonts when it builds its font cache (the first plot on a machine).
LIBRARY_HELPERS = {"fc-list"}


def forbid_processes(monkeypatch: pytest.MonkeyPatch, test: str) -> list[str]:
    """Make every way of starting a process raise UnmarkedProcess, naming the test and the
    marker to add, until monkeypatch is undone. Returns the list of the attempts, which
    the caller fails the test on as well (code under test may catch the exception)."""
    attempts: list[str] = []
    popen_init = subprocess.Popen.__init__

    def refuse(what: str) -> Callable:
        def refused(*args, **kwargs):
            if what == "subprocess.Popen":  # (self, args, ...)
                argv = args[1] if len(args) > 1 else kwargs.get("args")
                if isinstance(argv, list | tuple) and argv and argv[0] in LIBRARY_HELPERS:
                    return popen_init(*args, **kwargs)
                what_ = f"subprocess.Popen({argv!r})"
            else:
                what_ = f"{what}({', '.join(map(repr, args))})"
            attempts.append(what_)
            raise UnmarkedProcess(unmarked_message(test, what_))
        return refused

    for owner, name in CHOKE_POINTS:
        if hasattr(owner, name):
            label = "subprocess.Popen" if owner is subprocess.Popen else (
                f"{owner.__name__}.{name}")
            monkeypatch.setattr(owner, name, refuse(label))
    return attempts


def unmarked_message(test: str, what: str) -> str:
    return (f"{test} starts a process ({what}) but has no tier marker, so it would run in"
            " the fast tier: mark it @pytest.mark.processes (or browser, node, netns), or add"
            " what it calls to STARTERS in tests/tiers.py (docs/development.md, Test tiers)")


# -- what each tier needs ------------------------------------------------------------------


def _browser_missing() -> str | None:
    if not Path(screenshot_ui.CHROMIUM).is_file():
        return f"no Chromium at {screenshot_ui.CHROMIUM} (Debian: apt-get install chromium)"
    if importlib.util.find_spec("playwright") is None:
        return "the playwright package is missing: pip install -e '.[test]'"
    return None


def _node_missing() -> str | None:
    if shutil.which("node") is None:
        return "node is not on PATH: Node.js 20 or newer (Debian: apt-get install nodejs npm)"
    if not (system_support.MCAP_JS / "node_modules" / "@mcap" / "core").is_dir():
        return (f"the MCAP reader's packages are missing: run {system_support.MCAP_JS_INSTALL}")
    return None


REQUIREMENTS: dict[str, Callable[[], str | None]] = {
    "browser": _browser_missing,
    "node": _node_missing,
    "netns": netns.netns_unavailable,
}


def missing_requirements(items: Iterable[pytest.Item],
                         requirements: dict[str, Callable[[], str | None]] = REQUIREMENTS
                         ) -> list[str]:
    """One line per tier that selected tests need and this machine lacks, naming what to
    install and how to leave those tests out."""
    counts = {tier: 0 for tier in requirements}
    for item in items:
        for tier in counts:
            counts[tier] += item.get_closest_marker(tier) is not None
    lines = []
    for tier, count in counts.items():
        if count and (missing := requirements[tier]()) is not None:
            lines.append(f"{count} test(s) marked {tier} cannot run here: {missing}"
                         f" (or leave them out: -m 'not {tier}')")
    return lines


# -- the plugin: its hooks and the guard's fixture (tests/conftest.py takes them) ----------

_ATTEMPTS = pytest.StashKey[list[str]]()


def pytest_configure(config: pytest.Config) -> None:
    # The standard library asks `uname -p` once per process, at the first platform.platform()
    # (the benchmarks' reports): asked now, no test depends on whether it came first.
    platform.processor()


@pytest.hookimpl(tryfirst=True)  # before -m deselects by marker
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    test_dirs = {item.path.resolve().parent for item in items}
    for item in items:
        have = {m.name for m in item.iter_markers() if m.name in TIERS}
        for marker in sorted(markers_of(item, test_dirs) | ({"processes"} if have else set())
                             - have):
            item.add_marker(marker)
        if uses_a_slow_fixture(item) and item.get_closest_marker("slow") is None:
            item.add_marker("slow")


def pytest_collection_finish(session: pytest.Session) -> None:
    """Say at once what the selected tests need and this machine lacks."""
    if session.config.option.collectonly:
        return
    missing = missing_requirements(session.items)
    if missing:
        pytest.exit("\n".join(missing), returncode=pytest.ExitCode.USAGE_ERROR)


@pytest.fixture(autouse=True)
def processes_only_in_tiers(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch):
    """A test without a tier marker that starts a process fails."""
    if not any(request.node.get_closest_marker(tier) for tier in TIERS):
        request.node.stash[_ATTEMPTS] = forbid_processes(monkeypatch, request.node.nodeid)
    yield


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    """A test that passed although it tried to start a process (its code caught the
    guard's exception) fails all the same."""
    report = yield
    attempts = item.stash.get(_ATTEMPTS, [])
    if report.when == "call" and report.passed and attempts:
        report.outcome = "failed"
        report.longrepr = unmarked_message(item.nodeid, attempts[0])
    return report
