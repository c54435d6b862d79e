"""The systemd units of deploy/systemd/: one template per service (%i = the robot), a target
for all of them, and the settings file they read.

1. systemd itself accepts every unit (`systemd-analyze verify`, no warning).
2. Each unit's command line, with its defaults and with every setting of the example
   taskpref.env, is one taskpref's own parser accepts.
3. Nothing deployed answers or demonstrates by itself: the dialogue's answers and the
   capture's actions come from the robot's own programs unless a setting says "virtual";
   the page and the ROS 2 node take the capture's and the dialogue's place.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from taskpref.schemas.shipped import DEPLOY_DIR
from taskpref.tools.cli import build_parser

SYSTEMD = DEPLOY_DIR / "systemd"
# unit -> the taskpref command it runs
SERVICES = {"router": "router", "recorder": "record", "learner": "learner",
            "dialogue": "dialogue", "dashboard": "dashboard", "capture": "capture", "ui": "ui",
            "ros2": "ros2"}
INSTEAD = ("ui", "ros2")  # each in the capture's and the dialogue's place: not in the target
INSTALLED = "/opt/taskpref/bin/taskpref"  # where docs/operations.md installs it
ROBOT = "unit-test"


def unit(name: str) -> dict[str, list[str]]:
    """A unit file's settings: key -> values in file order (continuation lines joined)."""
    text = (SYSTEMD / name).read_text().replace("\\\n", " ")
    settings: dict[str, list[str]] = {}
    for line in text.splitlines():
        if line and not line.startswith(("#", "[")):
            key, _, value = line.partition("=")
            settings.setdefault(key, []).append(value)
    return settings


def example_settings() -> dict[str, str]:
    """The commented-out settings of the shipped taskpref.env."""
    found = {}
    for line in (SYSTEMD / "taskpref.env").read_text().splitlines():
        match = re.fullmatch(r"#(TASKPREF_[A-Z_]+)=(.*)", line)
        if match:
            found[match[1]] = match[2]
    return found


def command_line(name: str, env: dict[str, str]) -> list[str]:
    """ExecStart as systemd runs it for ROBOT: %i, ${VAR} (one word) and $VAR (split at
    whitespace; unset: no word)."""
    (exec_start,) = unit(name)["ExecStart"]
    words = []
    for word in shlex.split(exec_start.replace("%i", ROBOT)):
        whole = re.fullmatch(r"\$\{(\w+)\}", word)
        split = re.fullmatch(r"\$(\w+)", word)
        if whole:
            words.append(env[whole[1]])
        elif split:
            words.extend(env.get(split[1], "").split())
        else:
            words.append(word)
    return words


def defaults(name: str) -> dict[str, str]:
    env = {}
    for line in unit(name).get("Environment", []):
        env.update(item.split("=", 1) for item in shlex.split(line))
    return env


def test_every_service_has_a_unit_and_the_target_wants_them_all():
    units = sorted(p.name for p in SYSTEMD.glob("*@.service"))
    assert units == sorted(f"taskpref-{s}@.service" for s in SERVICES)
    wants = " ".join(unit("taskpref@.target")["Wants"]).split()
    assert sorted(wants) == sorted(f"taskpref-{s}@%i.service" for s in SERVICES
                                   if s not in INSTEAD)
    for service in INSTEAD:
        conflicts = " ".join(unit(f"taskpref-{service}@.service")["Conflicts"]).split()
        assert {"taskpref-capture@%i.service", "taskpref-dialogue@%i.service"} <= set(
            conflicts), (service, conflicts)


def test_nothing_deployed_answers_or_demonstrates_by_itself():
    for env in (defaults("taskpref-dialogue@.service"),
                defaults("taskpref-dialogue@.service") | example_settings()):
        argv = command_line("taskpref-dialogue@.service", env)
        args = build_parser("dialogue").parse_args(argv[1:])
        assert args.answerer == "zenoh", argv
    for env in (defaults("taskpref-capture@.service"),
                defaults("taskpref-capture@.service") | example_settings()):
        argv = command_line("taskpref-capture@.service", env)
        args = build_parser("capture").parse_args(argv[1:])
        assert args.source == "zenoh", argv
    # Only an explicit setting makes the dialogue a virtual teacher.
    env = defaults("taskpref-dialogue@.service") | {"TASKPREF_ANSWERER": "virtual"}
    argv = command_line("taskpref-dialogue@.service", env)
    assert build_parser("dialogue").parse_args(argv[1:]).answerer == "virtual"


@pytest.mark.parametrize("service", SERVICES)
def test_the_command_line_is_taskprefs_with_the_defaults_and_the_examples(service):
    name = f"taskpref-{service}@.service"
    for env in (defaults(name), defaults(name) | example_settings()):
        argv = command_line(name, env)
        assert argv[0] == INSTALLED and argv[1] == SERVICES[service], argv
        args = build_parser(argv[1]).parse_args(argv[1:])  # SystemExit (a failure) if not
        assert args.robot == ROBOT


def test_systemd_accepts_every_unit(tmp_path):
    """`systemd-analyze verify` on an instance of each template; it wants the program to
    exist, so ExecStart runs this environment's taskpref instead of /opt/taskpref's."""
    here = str(Path(sys.executable).with_name("taskpref"))
    instances = []
    for template in SYSTEMD.glob("*@.*"):
        instance = tmp_path / template.name.replace("@.", f"@{ROBOT}.")
        instance.write_text(template.read_text().replace(INSTALLED, here))
        instances.append(str(instance))
    done = subprocess.run(["systemd-analyze", "verify", "--man=no", *instances],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stderr == "", done.stderr
