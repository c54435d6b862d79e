"""`taskpref up` and `taskpref demo` as a user starts them: real processes, each test in its
own directory (out/ goes there), free ports, its own robot names.

1. `taskpref --version`.
2. A bad task, user or Zenoh configuration file, or a bad learner option, is one line naming
   the file and field (or option), exit code 2, and no child is started.
3. A taken port: `up` (and `demo` given that --endpoint) says so and starts nothing; `demo`
   on its default endpoint takes a free port and says which.
4. `up` passes a study's options on: tau, FQ/DQ alternation, question timeout, voice, and a
   session of its own (a capture).
5. Two demos at once on one host stay apart: each completes, each recording holds its own
   session only; a third on the first one's endpoint, or on its snapshot directory, is
   refused.
6. A second demo in the same directory leaves the first one's .rrd and MCAP byte-identical.
7. A child that exits while `up` waits for it ends the start at once, naming it.
8. A demo stopped with Ctrl-C never reaches a later run: the next demo's recording, dashboards
   and export hold only its own session, in a folder of its own or on the same
   --snapshot-dir (the stopped session set aside); `--session NAME` takes it up again. A
   finished demo's transcript is causal (each turn's lines in order), its log has no warning
   or error, it lists what it started and prints the venv's `rerun`.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from helpers import free_endpoint, taken_port, wait_until
from mcap.reader import make_reader
from taskpref.schemas.keys import parse_channel_key, rpc_key
from taskpref.services.runtime import ZenohOptions, open_bus, wait_for_liveliness
from taskpref.tools.run import up

DEMO_TIMEOUT_S = 90.0


class Run:
    """`python -m taskpref.tools.cli <args>` in `cwd`, its output (both streams) in a file."""

    def __init__(self, cwd: Path, name: str, *args: str):
        self.log = cwd / f"{name}.log"
        self._out = open(self.log, "wb")  # noqa: SIM115 (closed in stop())
        self.started = time.monotonic()
        self.popen = subprocess.Popen([sys.executable, "-m", "taskpref.tools.cli", *args],
                                      cwd=cwd, stdin=subprocess.DEVNULL, stdout=self._out,
                                      stderr=subprocess.STDOUT, start_new_session=True,
                                      env=dict(os.environ, PYTHONUNBUFFERED="1"))

    def wait(self, timeout_s: float) -> int:
        try:
            return self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"still running after {timeout_s:g} s:\n{self.output()}"
                                 ) from None

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
            try:
                self.popen.wait(timeout=15.0)
            except subprocess.TimeoutExpired:
                os.killpg(self.popen.pid, signal.SIGKILL)
                self.popen.wait()
        self._out.close()


@contextmanager
def running(cwd: Path, name: str, *args: str) -> Iterator[Run]:
    run = Run(cwd, name, *args)
    try:
        yield run
    finally:
        run.stop()


# -- 1. --version -------------------------------------------------------------------------


def test_version(tmp_path):
    done = subprocess.run([sys.executable, "-m", "taskpref.tools.cli", "--version"],
                          capture_output=True, text=True, cwd=tmp_path)
    from importlib.metadata import version

    assert done.returncode == 0 and done.stdout == f"taskpref {version('taskpref')}\n"


# -- 2. bad files before any child ----------------------------------------------------------

BAD_TASK = 'name = "x"\n[[actions]]\nid = "bread"\n'
BAD_JSON5 = '{\n  mode: "client",\n  connect: { endpoints: [ }\n}\n'


@pytest.mark.parametrize("command, option, text, words", [
    ("up", "--task", BAD_TASK, "bad.toml: $.actions: "),
    ("demo", "--task", BAD_TASK, "bad.toml: $.actions: "),
    ("demo", "--user", 'name = "u"\nsteps = 3\n', "bad.toml: $"),
    ("up", "--zenoh-config", BAD_JSON5, "--zenoh-config bad.json5: line 3"),
    ("up", "--tau", None, "learner options: tau must be a finite number, got nan"),
    ("demo", "--question-timeout", None, "learner options: question_timeout_s must be"),
    ("up", "--learners", None, "--learners 0: must be at least 1"),
])
def test_a_bad_file_or_option_is_one_line_and_starts_nothing(tmp_path, command, option, text,
                                                             words):
    if text is None:
        value = {"--tau": "nan", "--question-timeout": "-1", "--learners": "0"}[option]
    else:
        value = "bad.json5" if option == "--zenoh-config" else "bad.toml"
        (tmp_path / value).write_text(text)
    run = Run(tmp_path, command, command, option, value, "--endpoint", free_endpoint(),
              "--robot", "bad-file")
    code = run.wait(30.0)
    elapsed = time.monotonic() - run.started
    run.stop()
    lines = run.output().splitlines()
    print(f"{command} {option}: exit {code} after {elapsed:.2f} s"
          f" (load average {os.getloadavg()[0]:.2f})")
    assert code == 2, run.output()
    assert len(lines) == 1 and lines[0].startswith(f"taskpref {command}: error: "), lines
    assert words in lines[0], lines
    assert "started" not in run.output()


# -- 3. a taken port -------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["up", "demo"])
def test_a_taken_port_is_a_clear_error(tmp_path, command):
    with taken_port() as port:
        endpoint = f"tcp/127.0.0.1:{port}"
        run = Run(tmp_path, command, command, "--endpoint", endpoint, "--robot", "taken")
        code = run.wait(30.0)
        run.stop()
    assert code == 2, run.output()
    assert run.output() == (
        f"taskpref {command}: error: --endpoint {endpoint}: the port is taken (address already"
        " in use): another router or `taskpref up` may run there; give another --endpoint,"
        " or --no-router to use the router that is there\n")


def test_demo_on_a_taken_default_endpoint_takes_a_free_port(monkeypatch, capsys):
    import argparse

    with taken_port() as port:
        endpoint = f"tcp/127.0.0.1:{port}"
        monkeypatch.setattr(up, "DEFAULT_ENDPOINT", endpoint)
        args = argparse.Namespace(endpoint=None, no_router=False)
        up._choose_endpoint(args, demo=True)
        assert args.endpoint != endpoint and up._port_taken(args.endpoint) is None
        assert capsys.readouterr().err == (
            f"demo: {endpoint} is taken (address already in use); using {args.endpoint}\n")
        with pytest.raises(ValueError, match="the port is taken"):  # `up` does not
            up._choose_endpoint(argparse.Namespace(endpoint=None, no_router=False), demo=False)


# -- 4. a study's options ---------------------------------------------------------------------


def test_up_passes_a_studys_options_on(tmp_path):
    endpoint, robot = free_endpoint(), "study"
    with running(tmp_path, "up", "up", "--endpoint", endpoint, "--robot", robot,
                 "--answerer", "virtual", "--no-record", "--dashboard", "none",
                 "--tau", "-0.25", "--alternate", "--question-timeout", "0",
                 "--learner-options", "vocabulary",
                 "--voice", "en-us", "--session", "p01", "--source", "virtual",
                 "--demos", "1") as run:
        options = ZenohOptions(connect=(endpoint,), robot=robot, connect_timeout_s=30.0)
        with open_bus(options) as bus:
            wait_for_liveliness(bus, [f"taskpref/{robot}/alive/learner",
                                      f"taskpref/{robot}/alive/dialogue"], 30.0)
            status = json.loads(_learner_status(bus, robot))
        config = status["config"]
        assert (config["tau"], config["alternate_families"], config["question_timeout_s"]) == (
            -0.25, True, 0.0)
        assert config["learner_options"] == "vocabulary"
        capture = int(re.search(r"started capture \(pid (\d+)\)", run.output())[1])
        deadline = time.monotonic() + DEMO_TIMEOUT_S
        while Path(f"/proc/{capture}").exists() and "Z" not in _state(capture):
            assert run.popen.poll() is None, run.output()  # up goes on after its session
            assert time.monotonic() < deadline, run.output()
            time.sleep(0.2)
        assert "session 'p01' done: 1 demonstrations" in run.output()
        assert "--voice en-us" in next(line for line in run.output().splitlines()
                                       if "started dialogue" in line)
        run.popen.send_signal(signal.SIGINT)
        assert run.wait(20.0) == 0, run.output()
        assert "capture exited with code 0" in run.output()


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "gone"


def _learner_status(bus, robot: str) -> bytes:
    """The learner's rpc/status reply (the dialogue answers rpc/status too)."""
    for _, payload in bus.query(rpc_key(robot, "status"), timeout_s=5.0):
        if json.loads(payload).get("service") == "learner":
            return payload
    raise AssertionError("no status reply from the learner")


# -- 5. two demos at once ----------------------------------------------------------------------


def _sessions_in(path: Path) -> set[str]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None, path
        return {parse_channel_key(c.topic)[1] for c in reader.get_summary().channels.values()}


def test_two_demos_at_once_on_one_host_stay_apart(tmp_path):
    first, second = free_endpoint(), free_endpoint()
    common = ("--demos", "2", "--dashboard", "none")
    with running(tmp_path, "a", "demo", "--endpoint", first, "--session", "a",
                 "--snapshot-dir", "snap-a", *common) as a, \
            running(tmp_path, "b", "demo", "--endpoint", second, "--session", "b",
                    "--snapshot-dir", "snap-b", *common) as b:
        wait_until(lambda: "started learner" in a.output() and "started learner" in b.output(),
                   30.0, lambda: a.output() + b.output())
        same_port = Run(tmp_path, "c", "demo", "--endpoint", first, "--session", "c",
                        "--snapshot-dir", "snap-c", *common)
        same_dir = Run(tmp_path, "d", "demo", "--endpoint", free_endpoint(), "--session", "d",
                       "--snapshot-dir", "snap-a", *common)
        assert same_port.wait(30.0) == 2 and same_dir.wait(30.0) == 2
        same_port.stop()
        same_dir.stop()
        assert a.wait(DEMO_TIMEOUT_S) == 0, a.output()
        assert b.wait(DEMO_TIMEOUT_S) == 0, b.output()
    assert "the port is taken" in same_port.output()
    assert "--snapshot-dir snap-a: in use by another taskpref up or demo (pid" in (
        same_dir.output())
    for run in (a, b):
        assert "What I have learned:" in run.output()
    recordings = sorted((tmp_path / "out" / "demos").glob("*/*.mcap"))
    assert len(recordings) == 2, recordings  # both robots "nemo", started in the same second
    assert sorted(sorted(_sessions_in(p)) for p in recordings) == [["a"], ["b"]]


# -- 6. a second run ---------------------------------------------------------------------------


def _digests(directory: Path) -> dict[str, str]:
    return {str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.rglob("*")) if p.is_file() and p.suffix in (".rrd",
                                                                                   ".mcap")}


def test_a_second_demo_leaves_the_first_ones_files_byte_identical(tmp_path):
    out = tmp_path / "out"
    first = Run(tmp_path, "first", "demo", "--endpoint", free_endpoint(), "--demos", "1")
    assert first.wait(DEMO_TIMEOUT_S) == 0, first.output()
    first.stop()
    before = _digests(out)
    assert len(before) == 2, before  # its .rrd and its MCAP
    second = Run(tmp_path, "second", "demo", "--endpoint", free_endpoint(), "--demos", "1")
    assert second.wait(DEMO_TIMEOUT_S) == 0, second.output()
    second.stop()
    after = _digests(out)
    assert len(after) == 4, after
    assert {name: after[name] for name in before} == before


def test_a_child_that_exits_during_the_start_ends_it_at_once(tmp_path):
    """The recorder cannot create its file: `up` says which child exited and stops the rest,
    instead of waiting for a token that will never come."""
    run = Run(tmp_path, "up", "up", "--endpoint", free_endpoint(), "--robot", "child-exits",
              "--answerer", "virtual", "--record", "/proc/taskpref.mcap",
              "--snapshot-dir", "snapshots", "--startup-timeout", "60")
    code = run.wait(45.0)
    run.stop()
    output = run.output()
    assert code == 1, output
    # the recorder refuses a folder it cannot write in as a user's error: exit code 2
    assert ("up: not started: recorder exited with code 2 before it was up (its error is"
            " above)") in output, output
    assert "started learner" not in output  # nothing after it was started
    assert "router exited with code 0" in output  # and what was started is stopped


# -- 8. a stopped demo, then another ---------------------------------------------------------


def _stopped_demo(cwd: Path, name: str, *args: str) -> str:
    """A demo of three demonstrations, stopped with Ctrl-C after its first action; its
    session's name (the folder it made under out/demos/)."""
    before = set((cwd / "out" / "demos").glob("*"))
    run = Run(cwd, name, "demo", "--endpoint", free_endpoint(), "--demos", "3", *args)
    wait_until(lambda: "  person : (" in run.output(), DEMO_TIMEOUT_S, run.output)
    run.popen.send_signal(signal.SIGINT)
    assert run.wait(30.0) == 130, run.output()
    run.stop()
    assert "What I have learned:" not in run.output()
    made = set((cwd / "out" / "demos").glob("*")) - before
    assert len(made) == 1, made
    return made.pop().name


def _finished_demo(cwd: Path, name: str, *args: str) -> Run:
    run = Run(cwd, name, "demo", "--endpoint", free_endpoint(), "--demos", "1", *args)
    assert run.wait(DEMO_TIMEOUT_S) == 0, run.output()
    run.stop()
    _causal(run.output())
    return run


def _causal(output: str) -> None:
    """The transcript's lines, whole and in each turn's order: an action, the question's
    line, its answer, the feedback (or the line of no question), then the next action."""
    lines = [line for line in output.splitlines()
             if line.startswith(("  person : (", "  robot  : ", "  teacher: "))]
    assert lines and lines[0].startswith("  person : "), lines
    for before, line in zip(lines, lines[1:], strict=False):
        if line.startswith("  teacher: "):  # an answer: right after its question
            assert before.startswith("  robot  : ") and before.endswith("?"), (before, line)
        elif line.startswith("  robot  : ") and line.endswith("?"):  # a question: its action's
            assert before.startswith("  person : "), (before, line)
        elif line.startswith("  robot  : "):  # feedback, or the line of no question
            assert before.startswith(("  teacher: ", "  person : ")), (before, line)
    assert "What I have learned:" in output.split(lines[-1], 1)[1]


def _exported_sessions(cwd: Path, recording: Path) -> tuple[set[str], set[str]]:
    """The sessions of `taskpref export`'s sessions.csv and turns.csv of one recording."""
    import csv

    out = cwd / f"tables-{recording.stem}"
    done = subprocess.run([sys.executable, "-m", "taskpref.tools.cli", "export",
                           str(recording), "--out", str(out)], cwd=cwd, capture_output=True,
                          text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    with open(out / "sessions.csv") as s, open(out / "turns.csv") as t:
        return ({r["session"] for r in csv.DictReader(s)},
                {r["session"] for r in csv.DictReader(t)})


def test_a_stopped_demo_never_reaches_a_later_run(tmp_path):
    demos = tmp_path / "out" / "demos"
    # each demo in a folder of its own (the default)
    stopped = _stopped_demo(tmp_path, "stopped")
    new = _finished_demo(tmp_path, "new")
    session = re.search(r"Dashboard: out/demos/([\w-]+)/", new.output())[1]
    assert session != stopped
    assert not re.findall(r".* (?:WARNING|ERROR) .*", new.output())  # a normal run
    assert re.search(r"demo: running for robot 'nemo' at \S+: router \(pid \d+\), recorder"
                     r" \(pid \d+\), dashboard \(pid \d+\), learner \(pid \d+\), dialogue"
                     r" \(pid \d+\), capture \(pid \d+\); the session in out/demos/"
                     + session, new.output())
    assert f"(view it with: {Path(sys.executable).parent / 'rerun'} out/demos/{session}/" \
        f"{session}.rrd)" in new.output()
    assert sorted(p.name for p in (demos / session).glob("*.rrd")) == [f"{session}.rrd"]
    assert _sessions_in(demos / session / f"{session}.mcap") == {session}
    assert _exported_sessions(tmp_path, demos / session / f"{session}.mcap") == (
        {session}, {session})

    # on one --snapshot-dir: the stopped session is set aside, not resumed
    shared = ("--snapshot-dir", "shared")
    stopped = _stopped_demo(tmp_path, "stopped-shared", *shared, "--session", "left")
    assert (tmp_path / "shared" / "left.json").is_file()  # unfinished: a live snapshot
    new = _finished_demo(tmp_path, "new-shared", *shared)
    session = re.search(r"Dashboard: out/demos/([\w-]+)/", new.output())[1]
    assert "set aside 1 session(s) an earlier run left unfinished in shared, not resumed:" \
        " left" in new.output()
    assert sorted(p.name for p in (demos / session).glob("*.rrd")) == [f"{session}.rrd"]
    assert _sessions_in(demos / session / f"{session}.mcap") == {session}
    assert _exported_sessions(tmp_path, demos / session / f"{session}.mcap") == (
        {session}, {session})
    assert (tmp_path / "shared" / "archive" / "left.json").is_file()

    # --session NAME takes it up again, on purpose
    again = Run(tmp_path, "again", "demo", "--endpoint", free_endpoint(), "--demos", "3",
                *shared, "--session", "left")
    assert again.wait(DEMO_TIMEOUT_S) == 0, again.output()
    again.stop()
    assert "learner: session left resumed from the archive" in again.output()
    assert "capture: session left resumes at demonstration 1" in again.output()
    assert "set aside" not in again.output()
