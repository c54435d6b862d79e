""""That was a mistake" on the page, in a real headless Chromium against a real system.

A router, the learner (strategy A, exact engine), the recorder and `taskpref ui` run as
processes on free loopback ports. One session is taught with three mistakes: an action
taken back on the page while its question is shown, one taken back on the page after its
question was answered, and one taken back from the experimenter's terminal
(`taskpref undo`). A second session on the same system is taught the same demonstration
without the mistakes. The learner's models of the two sessions are equal, number for
number; the recording holds each mistaken action and its retraction, `replay --relearn`
learns the session again identically, and `taskpref export` marks the retracted rows.
"""

from __future__ import annotations

import csv
import json

from helpers import free_port, robot_name
from mcap.reader import make_reader
from system_support import TASK_PATH, System
from taskpref.schemas.keys import decoder_for, parse_channel_key
from taskpref.schemas.messages import ActionObserved, ActionRetracted, ModelUpdated
from taskpref.tools.dev.screenshot_ui import PageDriver, browser, first_answer

CLEAN = ["bread", "butter", "ham", "cheese"]  # then the end button (serve)
# (action, how it is taken back): while its question shows, after its answer, by the
# experimenter's `taskpref undo`
MISTAKES = {1: ("salami", "asked"), 2: ("mayo", "answered"), 3: ("lettuce", "terminal")}


def _teach(s: System, chromium, session: str, port: int, mistakes: dict) -> PageDriver:
    ui = s.start(f"ui-{session}", [
        "ui", *s.connect_args(), "--task", str(TASK_PATH), "--session", session, "--demos",
        "1", "--no-speech", "--ui-port", str(port)])
    page = chromium.new_page(viewport={"width": 1024, "height": 768})
    driver = PageDriver(page)
    driver.open(f"http://127.0.0.1:{port}/")
    driver.start()
    for n, action in enumerate(CLEAN):
        if n in mistakes:
            wrong, how = mistakes[n]
            state = driver.act(wrong)
            if how == "asked":
                assert state["phase"] == "question", "the robot asked nothing to undo during"
                state = driver.undo()
            elif how == "answered":
                while state["phase"] == "question":
                    state = driver.answer(first_answer)
                state = driver.undo()
            else:
                while state["phase"] == "question":
                    state = driver.answer(first_answer)
                before = state["retracted"]
                undo = s.start("undo", ["undo", *s.connect_args(), "--session", session])
                assert undo.wait(60) == 0, undo.tail()
                driver.wait_for("window.taskprefState.retracted > arg"
                                " && window.taskprefState.phase === 'demonstrating'", before)
                state = driver.state()
            assert state["performed"] == CLEAN[:n] and state["step"] == n
        driver.act_and_answer(action, first_answer)
    driver.end()
    driver.wait_phase("finished")
    page.close()
    assert ui.stop() == 0, ui.tail()
    return driver


def _recorded(path):
    out = []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            try:
                kind = parse_channel_key(channel.topic)[2]
            except ValueError:
                continue
            out.append(decoder_for(kind).decode(message.data))
    return out


def test_mistakes_taken_back_leave_the_model_of_a_session_without_them(tmp_path, request):
    robot = robot_name(request)
    recording = tmp_path / "undo.mcap"
    with System(f"tcp/127.0.0.1:{free_port()}", robot, tmp_path) as s, browser() as chromium:
        s.start_router()
        recorder = s.start("recorder", ["record", *s.connect_args(), "--out", str(recording)])
        s.wait_alive("recorder", recorder)
        s.start_learner(tmp_path / "snapshots", 0, "--strategy", "A")
        _teach(s, chromium, "undone", free_port(), MISTAKES)
        _teach(s, chromium, "clean", free_port(), {})
        undone, clean = s.model("undone"), s.model("clean")
        assert recorder.stop() == 0, recorder.tail()

    assert undone.start_alpha == clean.start_alpha
    assert undone.transition_alpha == clean.transition_alpha
    assert undone.questions_asked == clean.questions_asked
    assert undone.explanation == clean.explanation

    messages = [m for m in _recorded(recording) if m.session == "undone"]
    actions = [(m.step, m.action) for m in messages if isinstance(m, ActionObserved)]
    assert actions == [(0, "bread"), (1, "salami"), (1, "butter"), (2, "mayo"), (2, "ham"),
                       (3, "lettuce"), (3, "cheese"), (4, "serve")]
    retracted = [(m.step, m.action, m.by) for m in messages if isinstance(m, ActionRetracted)]
    assert retracted == [(1, "salami", "person"), (2, "mayo", "person"),
                         (3, "lettuce", "experimenter")]
    assert [m.cause for m in messages if isinstance(m, ModelUpdated)].count("retracted") == 3

    with System(f"tcp/127.0.0.1:{free_port()}", robot, tmp_path) as s:  # no router: offline
        relearn = s.start("relearn", ["replay", str(recording), "--relearn", "--quiet",
                                      "--report", str(tmp_path / "relearn.json")])
        assert relearn.wait(300) == 0, relearn.tail()
        export = s.start("export", ["export", str(recording), "--out", str(tmp_path / "t")])
        assert export.wait(120) == 0, export.tail()
    report = json.loads((tmp_path / "relearn.json").read_text())
    assert report["identical"], report
    (undone_report,) = [r for r in report["sessions"] if r["session"] == "undone"]
    assert undone_report["rejected"] == 0, undone_report
    with open(tmp_path / "t" / "turns.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["session"] == "undone"]
    assert [(r["action"], r["retracted"], r["retracted_by"]) for r in rows] == [
        ("bread", "False", ""), ("salami", "True", "person"), ("butter", "False", ""),
        ("mayo", "True", "person"), ("ham", "False", ""), ("lettuce", "True", "experimenter"),
        ("cheese", "False", ""), ("serve", "False", "")]
