"""The person's page in a real headless Chromium against a real system.

A router, the learner, the recorder and `taskpref ui` (the capture and the dialogue, fed by
the page) run as processes on free loopback ports, with a robot name of the test's own.
The browser clicks through two demonstrations of the sandwich task, answers every question
(the first with "I don't know"), opens "What have you learned?"; midway through the second
demonstration the ui process is killed with SIGKILL and started again with the same
command, and the open page must reconnect by itself and show where the session stands.
Then every action pressed and every answer given is looked up in the MCAP recording, read
back with the mcap library, and in the tables `taskpref export` makes of it.

Chromium is Debian's /usr/bin/chromium, driven by Playwright (tools/screenshot_ui.py).
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import re
import signal
from pathlib import Path

from mcap.reader import make_reader
from system_support import TASK_PATH, Proc, System, free_port
from taskpref.schemas.keys import decoder_for, parse_channel_key, rpc_key
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    DemoEnded,
    DemoStarted,
    QuestionAsked,
    SessionEnded,
    Utterance,
)
from taskpref.tools.screenshot_ui import PageDriver, browser, first_answer

SESSION = "page-1"
DEMOS = [["bread", "butter", "ham", "cheese", "serve"],
         ["bread", "mayo", "salami", "lettuce", "serve"]]
KILL_AFTER = (1, 2)  # the ui process is killed once the page stands at demo 1, step 2


def _recorded(path: Path) -> list[tuple[str, object]]:
    """(topic, decoded message) of every message of a finished MCAP file, in log order."""
    out = []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            try:
                kind = parse_channel_key(channel.topic)[2]
            except ValueError:
                continue
            out.append((channel.topic, decoder_for(kind).decode(message.data)))
    return out


def test_two_demonstrations_taught_on_the_page_are_in_the_recording(tmp_path, request):
    robot = re.sub(r"[^A-Za-z0-9_.\-]", "-", request.node.name)[:60]
    recording = tmp_path / "page.mcap"
    port = free_port()
    with System(f"tcp/127.0.0.1:{free_port()}", robot, tmp_path) as s:
        s.start_router()
        recorder = s.start("recorder", ["record", *s.connect_args(), "--out", str(recording)])
        s.wait_alive("recorder", recorder)
        s.start_learner(tmp_path / "snapshots", 0)
        ui_args = ["ui", *s.connect_args(), "--task", str(TASK_PATH), "--session", SESSION,
                   "--demos", str(len(DEMOS)), "--no-speech", "--ui-port", str(port)]
        ui = s.start("ui", ui_args)
        s.wait_alive("ui", ui)

        with browser() as chromium:
            page = chromium.new_page(viewport={"width": 1024, "height": 768})
            driver = PageDriver(page)
            driver.open(f"http://127.0.0.1:{port}/")
            dont_know_given = []

            def choose(question):
                assert driver.too_small_to_touch() == []  # the answers, on a tablet
                if not dont_know_given:
                    dont_know_given.append(question["id"])
                    return "dont_know"
                return first_answer(question)

            pressed: list[tuple[int, int, str]] = []
            for demo, actions in enumerate(DEMOS):
                driver.start()
                for step, action in enumerate(actions):
                    if (demo, step) == KILL_AFTER:
                        before = driver.state()
                        ui.kill()  # SIGKILL: no goodbye to the page or the bus
                        driver.wait_for("document.body.dataset.connected === 'false'")
                        ui = s.restart(ui)
                        driver.wait_for("document.body.dataset.connected === 'true'")
                        after = driver.wait_phase("demonstrating")
                        assert (after["demo"], after["step"]) == (before["demo"],
                                                                  before["step"])
                    assert driver.too_small_to_touch() == []  # every action's button
                    state = driver.act_and_answer(action, choose)
                    pressed.append((demo, step, action))
                    if action != "serve":
                        assert state["phase"] == "demonstrating"
                        assert state["performed"][-1] == action
                assert driver.wait_phase("ready", "finished")["demo"] == demo + 1
            assert driver.phase() == "finished"
            lines = driver.explain()
            phases = page.evaluate("window.taskprefPhases")
            refused = page.evaluate("""() => new Promise((resolve) => {
                const ws = new WebSocket(`ws://${location.host}/ws`);
                ws.onopen = () => ws.send('{"type": "action", "demo": 0, "step": 0}');
                ws.onmessage = (e) => { const m = JSON.parse(e.data);
                                        if (m.type === "refused") resolve(m.reason); };
            })""")

        explained = json.loads(s.bus.query(f"{rpc_key(robot, 'explain')}?session={SESSION}",
                                           timeout_s=5.0)[0][1])
        assert lines == explained["lines"] and lines
        assert "thinking" in phases and "question" in phases
        assert "action" in refused  # the field it lacks
        assert len(driver.answers) >= 2, "the robot asked too little to test the answers"
        assert driver.answers[0] == (dont_know_given[0], "dont_know")
        assert ui.running, ui.tail()
        assert recorder.stop() == 0, recorder.tail()  # finishes the file
        messages = _recorded(recording)

    def of(kind):
        return [m for _, m in messages if isinstance(m, kind) and m.session == SESSION]

    assert [(a.demo, a.step, a.action) for a in of(ActionObserved)] == pressed
    assert len({(a.publisher, a.epoch) for a in of(ActionObserved)}) == 2  # the restart
    assert [(a.question_id, a.answer, a.source) for a in of(AnswerGiven)] == [
        (qid, answer, "web") for qid, answer in driver.answers]
    demo = [type(m) for m in of(DemoStarted) + of(DemoEnded) + of(SessionEnded)]
    assert sorted(t.__name__ for t in demo) == sorted(
        ["DemoStarted", "DemoEnded"] * len(DEMOS) + ["SessionEnded"])
    # Each instance of the capture is one stream over its keys: order 0, 1, 2, ... no gap.
    for epoch in {m.epoch for m in of(ActionObserved)}:
        orders = sorted(m.order for m in of(ActionObserved) + of(DemoStarted) + of(DemoEnded)
                        + of(SessionEnded) if m.epoch == epoch)
        assert orders == list(range(len(orders)))
    asked = {m.question_id: m.text for m in of(QuestionAsked)}
    assert [(q["id"], q["text"]) for q in driver.questions] == [
        (qid, asked[qid]) for qid, _ in driver.answers]
    spoken = [(u.role, u.text) for u in of(Utterance)]
    assert all(("question", q["text"]) in spoken for q in driver.questions)
    assert [text for role, text in spoken if role == "summary"] == lines

    # And in the tables `taskpref export` makes of the recording: a row per turn.
    tables = tmp_path / "tables"
    export = Proc("export", ["export", str(recording), "--out", str(tables)],
                  tmp_path / "export.log")
    assert export.wait(120) == 0, export.tail()
    with open(tables / "turns.csv", newline="") as f:
        turns = [row for row in csv.DictReader(f) if row["session"] == SESSION]
    assert [(int(r["demo"]), int(r["step"]), r["action"]) for r in turns] == pressed
    assert [(r["question_id"], r["answer"]) for r in turns if r["question_id"]] == (
        driver.answers)


def test_up_with_the_page_runs_it_in_place_of_the_dialogue_and_restarts_it(tmp_path):
    """`taskpref up --ui`: no dialogue or capture process, the page's process instead; killed,
    it is started again, and the page goes on with the session; Ctrl-C stops everything."""
    port = free_port()
    up = Proc("up", ["up", "--ui", "--ui-port", str(port), "--endpoint",
                     f"tcp/127.0.0.1:{free_port()}", "--robot", "up-page", "--session",
                     "up-page", "--demos", "1", "--no-record", "--dashboard", "none",
                     "--snapshot-dir", str(tmp_path / "snapshots")], tmp_path / "up.log")
    try:
        with browser() as chromium:
            driver = PageDriver(chromium.new_page(viewport={"width": 1024, "height": 768}))
            driver.open(f"http://127.0.0.1:{port}/")
            driver.start()
            driver.act_and_answer("bread", first_answer)
            started = re.findall(r"started (\w+) \(pid (\d+)\)", up.output())
            assert [name for name, _ in started] == ["router", "learner", "ui"], up.tail()
            os.kill(int(started[-1][1]), signal.SIGKILL)
            driver.wait_for("document.body.dataset.connected === 'false'")
            driver.wait_for("document.body.dataset.connected === 'true'")
            assert driver.wait_phase("demonstrating")["step"] == 1
            driver.act_and_answer("butter", first_answer)
            driver.end()
            driver.wait_phase("finished")
        assert "ui exited with code -9; starting it again (1 of at most 5" in up.output()
        up.signal(signal.SIGINT)
        assert up.wait(30) == 0, up.tail()
    finally:
        up.stop()
        for _, pid in re.findall(r"started (\w+) \(pid (\d+)\)", up.output()):
            with contextlib.suppress(ProcessLookupError):  # only what this `up` started
                os.kill(int(pid), signal.SIGKILL)


def test_the_page_refuses_to_start_on_a_taken_port(tmp_path):
    """A port the page cannot have is one line naming the option, and exit code 2."""
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with System(f"tcp/127.0.0.1:{free_port()}", "ui-taken-port", tmp_path) as s:
            s.start_router()
            ui = s.start("ui", ["ui", *s.connect_args(), "--ui-port", str(port)])
            assert ui.wait(60) == 2, ui.tail()
    assert f"--ui-bind 127.0.0.1 --ui-port {port}: cannot serve the page there" in ui.output()


def test_the_page_does_not_start_beside_another_dialogue(tmp_path):
    """Two dialogues would both ask every question: the page's process refuses to be the
    second, in one line, once the other's token has stayed past the router's lease."""
    with System(f"tcp/127.0.0.1:{free_port()}", "ui-beside-dialogue", tmp_path) as s:
        s.start_router()
        s.start_dialogue(0)
        ui = s.start("ui", ["ui", *s.connect_args(), "--ui-port", str(free_port()),
                            "--no-speech"])
        assert ui.wait(60) == 1, ui.tail()
    assert "ui: not starting: another dialogue runs for this robot" in ui.output()
