"""The topology is declared once (schemas/topology.py); what is made from it agrees with it:
the start order of `up` and of the systemd units, the services' subscriptions, queryables
and tokens. (The docs' role table: tests/test_secure.py; the ACL made from it: there too.)"""

from __future__ import annotations

import re
from contextlib import nullcontext
from pathlib import Path

import pytest
from helpers import NotingBus
from taskpref.schemas.shipped import DEPLOY_DIR
from taskpref.schemas.topology import (
    ROLES,
    ROUTER,
    START_ORDER,
    Role,
    start_order,
)


def test_a_role_is_checked_and_two_make_one():
    with pytest.raises(ValueError, match="role publishes \\['speach'\\]"):
        Role(publishes=("speach",))
    both = ROLES["capture"] | ROLES["dialogue"]
    assert both.publishes == ("demo", "action", "error", "answer", "speech")
    assert both.waits_for == ("learner", "dialogue")
    assert (both | Role(tokens=("dialogue",))).waits_for == ("learner",)  # it is the dialogue
    assert ROLES["ui"].waits_for == ("learner",) and ROLES["ui"].tokens == ("dialogue",)
    assert ROLES["recorder"].subscription_keys("r1") == ["taskpref/r1/**"]
    assert ROLES["capture"].subscription_keys("r1", "s1") == ["taskpref/r1/s1/question"]


def test_the_start_order_starts_everyone_once_after_whom_they_wait_for():
    for page in (False, True):
        stages = start_order(page=page)
        started = [r for stage in stages for r in stage]
        assert len(started) == len(set(started)) and started[0] == ROUTER
        for n, stage in enumerate(stages):
            for role in stage:
                if role == ROUTER:
                    continue
                before = {r for s in stages[:n + 1] for r in s}
                assert set(ROLES[role].waits_for) <= before, (role, page)
    assert start_order(page=True) == (("router",), ("recorder",), ("dashboard", "learner", "ui"))
    assert start_order() == START_ORDER


def _after(unit: str) -> set[str]:
    """The taskpref units a systemd unit is ordered after, by role."""
    text = (DEPLOY_DIR / "systemd" / f"taskpref-{unit}@.service").read_text()
    return {m for line in text.splitlines() if line.startswith("After=")
            for m in re.findall(r"taskpref-([a-z]+)@%i\.service", line)}


def test_the_systemd_units_start_in_the_declared_order():
    """A unit is ordered after the router's and the recorder's (the first stages of
    START_ORDER: nothing is published before a recorder listens) and after those of whom
    its role waits for."""
    first = [r for stage in START_ORDER[:2] for r in stage]
    units = {p.name.removeprefix("taskpref-").partition("@")[0]
             for p in (DEPLOY_DIR / "systemd").glob("taskpref-*@.service")}
    assert set(first) <= units and {"learner", "dialogue", "capture", "ui"} <= units
    for role in sorted(units):
        before = first[:first.index(role)] if role in first else first
        waits_for = ROLES[role].waits_for if role in ROLES else ()  # the router has no row
        assert _after(role) == {*before, *waits_for}, role


# -- each service's process does what its role says ------------------------------------------


ROBOT, SESSION = "topo", "s1"


class _QuietNode:
    """The ROS side of `taskpref ros2`, with no topics (tests/test_ros2.py has the bridge's)."""

    name = "taskpref_topo"

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass

    def listen(self, **callbacks):
        pass

    def publish(self, topic: str, text: str) -> None:
        pass

    def wait_for_listener(self, topic: str, timeout_s: float) -> bool:
        return True  # the robot's voice is there at once


def _planners(tmp_path: Path) -> dict[str, tuple[str, object]]:
    """role -> (the session it is for, or "*"; its planner on a bus), as its main builds them."""
    from taskpref.schemas.files import default_task_path, default_user_paths, load_task, load_user
    from taskpref.services.capture import CaptureConfig
    from taskpref.services.capture import main as capture
    from taskpref.services.dashboard import main as dashboard
    from taskpref.services.dashboard.readings import ChainRule
    from taskpref.services.dashboard.viewers import ViewerOptions
    from taskpref.services.dialogue import DialogueConfig
    from taskpref.services.dialogue import main as dialogue
    from taskpref.services.dialogue.speech import SpeechConfig
    from taskpref.services.learner import main as learner
    from taskpref.services.learner.config import LearnerConfig
    from taskpref.services.recorder import main as recorder
    from taskpref.services.recorder.service import RecordingMetadata
    from taskpref.services.ros2 import main as ros2
    from taskpref.services.ros2.topics import RosQos
    from taskpref.services.ui import main as ui

    task = load_task(default_task_path())
    user = load_user(default_user_paths()[0], task)
    quiet = SpeechConfig(engine="none")
    page = ui.UiConfig(
        capture=CaptureConfig(robot=ROBOT, session=SESSION, task=task, source="web"),
        dialogue=DialogueConfig(robot=ROBOT, task=task, answerer="web", speech=quiet,
                                session=SESSION), port=0)
    node_config = ros2.Ros2Config(
        CaptureConfig(robot=ROBOT, session=SESSION, task=task, source="ros2"),
        DialogueConfig(robot=ROBOT, task=task, answerer="ros2", speech=quiet, session=SESSION),
        "/taskpref", RosQos())
    return {
        "capture": (SESSION, lambda bus, stop, res: capture.plan(
            CaptureConfig(robot=ROBOT, session=SESSION, task=task, user=user), bus, peers=[])),
        "dialogue": ("*", lambda bus, stop, res: dialogue.plan(
            DialogueConfig(robot=ROBOT, task=task, user=user, speech=quiet), bus, res)),
        "learner": ("*", lambda bus, stop, res: learner.plan(
            bus, task, LearnerConfig(robot=ROBOT, snapshot_dir=tmp_path / "snapshots"))),
        "recorder": ("*", lambda bus, stop, res: recorder.plan(
            bus, tmp_path / "r.mcap", RecordingMetadata.collect(ROBOT, task.name), res)),
        "dashboard": ("*", lambda bus, stop, res: dashboard.plan(
            ROBOT, ViewerOptions(mode="none"), None, ChainRule(), default_task_path(), res)),
        "ui": (SESSION, lambda bus, stop, res: ui.plan(page, bus, stop, res)),
        "ros2": (SESSION, lambda bus, stop, res: ros2.plan(node_config, bus, res, _QuietNode)),
    }


@pytest.mark.parametrize("role", ["capture", "dialogue", "learner", "recorder", "dashboard",
                                  "ui", "ros2"])
def test_a_service_subscribes_serves_and_holds_what_its_role_says(tmp_path, role):
    from taskpref.schemas.keys import alive_key, rpc_key
    from taskpref.services.kit.process import serve_process
    from taskpref.services.kit.signals import StopSignal

    session, planner = _planners(tmp_path)[role]
    bus = NotingBus()
    stop = StopSignal()
    stop.set()  # it stops as soon as it has announced itself
    assert serve_process(role, ROBOT, nullcontext(bus), planner, stop=stop) == 0
    declared = {kind: [k for c, k in bus.calls if c == kind]
                for kind in ("subscribe", "serve", "alive")}
    r = ROLES[role]
    assert declared["subscribe"] == r.subscription_keys(ROBOT, session)
    served = {rpc_key(ROBOT, q) for q in r.serves if q != "replica"}  # a learner among others
    assert set(declared["serve"]) == served
    assert set(declared["alive"]) == {alive_key(ROBOT, t) for t in (role, *r.tokens)}
    kinds = [c for c, _ in bus.calls]
    assert kinds == sorted(kinds, key=["subscribe", "serve", "alive"].index), \
        "subscribed before it serves, serving before it holds its tokens"


def test_the_learners_channels_are_its_roles():
    from taskpref.services.learner.outbox import OUTPUT_CHANNELS
    from taskpref.services.learner.service import INPUT_CHANNELS

    assert ROLES["learner"].subscribes == INPUT_CHANNELS
    assert set(OUTPUT_CHANNELS) == set(ROLES["learner"].publishes)
