"""serve_process (services/kit/process.py): what every service's process does, in its order,
with its exit codes, on the in-memory bus (each service's own plan: tests/test_topology.py;
the processes on a real router: tests/test_system.py and the others)."""

from __future__ import annotations

import logging
import threading
from contextlib import nullcontext

import pytest
from taskpref.schemas.keys import alive_key
from taskpref.services.kit.bus import GONE, MemoryBus
from taskpref.services.kit.process import Plan, Watch, serve_process
from taskpref.services.kit.signals import StopSignal

ROBOT = "proc"


class Worker:
    """A service that notes its messages and stops the process after `stop_after` of them."""

    def __init__(self, stop_after: int = 1):
        self.messages: list[tuple[str, bytes]] = []
        self.stop_after = stop_after

    def on_message(self, key: str, payload: bytes) -> None:
        self.messages.append((key, payload))

    def tick(self, now_s: float) -> None:
        pass

    @property
    def done(self) -> bool:
        return len(self.messages) >= self.stop_after


def test_a_process_listens_before_it_announces_itself_then_runs_and_exits_with_its_code():
    bus, worker, order = MemoryBus(), Worker(stop_after=2), []
    learner = alive_key(ROBOT, "learner")

    def start() -> None:
        order.append(("start", sorted(bus.tokens)))
        bus.alive(learner)  # a learner comes: a message to the worker on its key
        bus.publish(f"taskpref/{ROBOT}/s1/question", b"q")

    plan = Plan(worker, [f"taskpref/{ROBOT}/s1/question"],
                prepare=lambda: order.append(("prepare", sorted(bus.tokens))),
                peers=[], watches=[Watch(f"{learner}/**")], start=start,
                until=lambda: worker.done, finish=lambda stop: 7)
    assert serve_process("capture", ROBOT, nullcontext(bus), lambda b, s, r: plan) == 7
    assert order == [("prepare", []), ("start", [alive_key(ROBOT, "capture")])]
    assert worker.messages == [(learner, b""), (f"taskpref/{ROBOT}/s1/question", b"q")]


def test_a_watch_without_a_handler_tells_the_worker_of_a_token_that_goes():
    bus, worker = MemoryBus(), Worker(stop_after=2)
    learner = alive_key(ROBOT, "learner")
    bus.alive(learner)

    def start() -> None:
        bus.withdraw(learner)
        bus.alive(learner)

    plan = Plan(worker, watches=[Watch(learner)], start=start, until=lambda: worker.done)
    assert serve_process("dialogue", ROBOT, nullcontext(bus), lambda b, s, r: plan) == 0
    assert worker.messages == [(learner, GONE), (learner, b"")]  # no history: not the first


def test_the_role_says_which_tokens_it_holds_and_whom_it_waits_for(caplog):
    bus = MemoryBus()
    plan = Plan(Worker(), peer_timeout_s=0.2)  # the page waits for the learner (topology)
    with caplog.at_level(logging.ERROR):
        assert serve_process("ui", ROBOT, nullcontext(bus), lambda b, s, r: plan) == 1
    assert bus.tokens == {alive_key(ROBOT, "ui"), alive_key(ROBOT, "dialogue")}
    assert caplog.messages == [
        f"ui: not starting: no liveliness token after 0.2 s on: {alive_key(ROBOT, 'learner')}"]


def test_a_refusal_starts_nothing_and_holds_no_token(caplog):
    bus, started = MemoryBus(), []
    plan = Plan(Worker(), prepare=lambda: "another dialogue runs", start=lambda: started.append(1))
    with caplog.at_level(logging.ERROR):
        assert serve_process("dialogue", ROBOT, nullcontext(bus), lambda b, s, r: plan) == 1
    assert bus.tokens == set() and started == []
    assert caplog.messages == ["dialogue: not starting: another dialogue runs"]


def test_a_stop_while_it_waits_for_its_peers_is_a_clean_exit():
    bus, started = MemoryBus(), []
    stop = StopSignal()
    threading.Timer(0.2, stop.set).start()
    plan = Plan(Worker(), peers=[alive_key(ROBOT, "learner")], start=lambda: started.append(1))
    assert serve_process("capture", ROBOT, nullcontext(bus), lambda b, s, r: plan,
                         stop=stop) == 0
    assert started == []


def test_resources_close_after_the_run_and_before_the_bus():
    closed = []

    class Bus(MemoryBus):
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            closed.append("bus")

    class Resource:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            closed.append("resource")

    stop = StopSignal()
    threading.Timer(0.1, stop.set).start()

    def run(stop_event):
        stop_event.wait(5.0)
        closed.append("run")

    def planner(bus, stop_event, resources):
        resources.enter_context(Resource())
        return Plan(run=run)

    assert serve_process("recorder", ROBOT, Bus(), planner, stop=stop) == 0
    assert closed == ["run", "resource", "bus"]


def test_a_plan_has_a_worker_or_a_run():
    with pytest.raises(ValueError, match="a worker or a run"):
        Plan()
    with pytest.raises(ValueError, match="a worker or a run"):
        Plan(Worker(), run=lambda stop: None)
