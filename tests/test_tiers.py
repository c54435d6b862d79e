"""The test tiers (tests/tiers.py): markers read from what a test's code reaches, the guard
that fails an unmarked test which starts a process, and the check of what a tier needs.

The inner test sessions run in this process (pytester's in-process runs, with tiers.py as
their plugin): nothing here starts a process, so this runs in the fast tier, under the guard.
"""

from __future__ import annotations

import inspect
import textwrap
from pathlib import Path

import conftest
import netns
import pytest
import system_support
import tiers

TESTS = {Path(__file__).resolve().parent}
# An inner session: tiers.py its plugin (hypothesis's would import hypothesis each time).
PLUGINS = ("-p", "tiers", "-p", "no:hypothesispytest")

INNER = textwrap.dedent("""
    import subprocess

    import pytest


    def start_something():
        subprocess.run(["true"], check=True)


    class Rig:
        def start(self):
            start_something()


    @pytest.fixture
    def rig():
        return Rig()


    @pytest.fixture
    def started(rig):
        rig.start()


    def test_pure():
        assert sorted([2, 1]) == [1, 2]


    def test_through_a_helper():
        start_something()


    def test_through_a_lambda():
        assert (lambda: Rig())() is not None


    def test_through_fixtures(started):
        pass


    @pytest.mark.browser
    def test_marked_by_hand():
        pass
""")


def _selected(pytester: pytest.Pytester, expression: str) -> set[str]:
    result = pytester.runpytest_inprocess(*PLUGINS, "--collect-only", "-q", "-m",
                                          expression)
    return {line.split("::")[1] for line in result.outlines if "::" in line}


def test_markers_come_from_the_helpers_classes_and_fixtures_a_test_reaches(pytester):
    pytester.makepyfile(test_inner=INNER)
    assert _selected(pytester, "processes") == {
        "test_through_a_helper", "test_through_a_lambda", "test_through_fixtures",
        "test_marked_by_hand"}
    assert _selected(pytester, "not processes") == {"test_pure"}
    assert _selected(pytester, "browser") == {"test_marked_by_hand"}


def test_the_suites_helpers_reach_their_tiers():
    # Looked up by strings: named here, they would give this test their tiers.
    def reached(module, name: str) -> set[str]:
        return tiers.markers_reached([inspect.unwrap(vars(module)[name])], TESTS)

    assert reached(conftest, "system") == {"processes"}
    assert reached(system_support, "check_mcap") == {"node", "processes"}
    assert reached(netns, "Network") == {"netns", "processes"}
    assert reached(system_support, "in_process_session") == set()
    assert reached(system_support, "Collector") == set()


def test_an_unmarked_test_that_starts_a_process_fails_naming_the_marker(pytester):
    # __import__: the tiers read names, so these tests reach nothing and stay unmarked.
    pytester.makepyfile(test_inner="""
        def test_runs_true():
            __import__("subprocess").run(["true"])


        def test_catches_the_guard():
            try:
                __import__("os").system("true")
            except AssertionError:
                pass
    """)
    result = pytester.runpytest_inprocess(*PLUGINS)
    result.assert_outcomes(failed=2)
    out = result.stdout.str()
    assert ("test_inner.py::test_runs_true starts a process (subprocess.Popen(['true'])) but"
            " has no tier marker, so it would run in the fast tier: mark it"
            " @pytest.mark.processes") in out
    assert "test_inner.py::test_catches_the_guard starts a process (os.system('true'))" in out


def test_only_unmarked_tests_are_guarded(pytester):
    pytester.makepyfile(test_inner="""
        import pytest

        POPEN = __import__("subprocess").Popen
        AS_IMPORTED = POPEN.__init__


        @pytest.mark.processes
        def test_marked():
            assert POPEN.__init__ is AS_IMPORTED


        def test_unmarked():
            assert POPEN.__init__ is not AS_IMPORTED
    """)
    pytester.runpytest_inprocess(*PLUGINS).assert_outcomes(passed=2)


class Item:
    def __init__(self, *markers: str):
        self.markers = markers

    def get_closest_marker(self, name: str):
        return name if name in self.markers else None


def test_a_missing_requirement_is_one_line_naming_the_package_and_the_way_out():
    requirements = {"browser": lambda: "no Chromium at /nowhere (Debian: apt-get install"
                                       " chromium)",
                    "node": lambda: None}
    items = [Item("processes", "browser"), Item("processes", "browser"), Item("node"),
             Item()]
    assert tiers.missing_requirements(items, requirements) == [
        "2 test(s) marked browser cannot run here: no Chromium at /nowhere (Debian: apt-get"
        " install chromium) (or leave them out: -m 'not browser')"]
    assert tiers.missing_requirements([Item("node"), Item()], requirements) == []
    assert tiers.missing_requirements([Item()], {"netns": lambda: "never asked"}) == []


def test_a_session_that_needs_what_is_missing_stops_before_any_test(pytester, monkeypatch):
    monkeypatch.setitem(tiers.REQUIREMENTS, "browser",
                        lambda: "no Chromium at /nowhere (Debian: apt-get install chromium)")
    pytester.makepyfile(test_inner="""
        import pytest


        def test_fast():
            pass


        @pytest.mark.browser
        def test_page():
            pass
    """)
    stopped = pytester.runpytest_inprocess(*PLUGINS)
    assert stopped.ret == pytest.ExitCode.USAGE_ERROR
    stopped.stdout.fnmatch_lines(["*1 test(s) marked browser cannot run here: no Chromium at"
                                  " /nowhere (Debian: apt-get install chromium)*"])
    stopped.assert_outcomes()
    pytester.runpytest_inprocess(*PLUGINS, "-m", "not browser").assert_outcomes(passed=1)
