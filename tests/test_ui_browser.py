"""The person's page in a real headless Chromium against a real system.

A router, the learner, the recorder and `taskpref ui` (the capture and the dialogue, fed by
the page) run as processes on free loopback ports, with a robot name of the test's own.
The browser clicks through two demonstrations of the sandwich task, answers every question
(the first with "I don't know"), opens "What have you learned?"; midway through the second
demonstration the ui process is killed with SIGKILL and started again with the same
command, and the open page must reconnect by itself and show where the session stands.
Then every action pressed and every answer given is looked up in the MCAP recording, read
back with the mcap library, and in the tables `taskpref export` makes of it.

Chromium is Debian's /usr/bin/chromium, driven by Playwright (tools/dev/screenshot_ui.py).
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import json
import os
import re
import signal
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from helpers import decoded_messages, free_endpoint, free_port, robot_name, taken_port, wait_until
from system_support import TASK_PATH, Proc, System
from taskpref.schemas.keys import decoder_for, rpc_key
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    DemoEnded,
    DemoStarted,
    QuestionAsked,
    SessionEnded,
    Utterance,
)
from taskpref.tools.dev.screenshot_ui import PageDriver, browser, first_answer
from taskpref.tools.recordings.recording import open_recording
from taskpref.tools.recordings.relearn import group_sessions, relearn_session

SESSION = "page-1"
DEMOS = [["bread", "butter", "ham", "cheese", "serve"],
         ["bread", "mayo", "salami", "lettuce", "serve"]]
KILL_AFTER = (1, 2)  # the ui process is killed once the page stands at demo 1, step 2


def test_two_demonstrations_taught_on_the_page_are_in_the_recording(tmp_path, request):
    robot = robot_name(request)
    recording = tmp_path / "page.mcap"
    port = free_port()
    with System(free_endpoint(), robot, tmp_path) as s:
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
        messages = decoded_messages(recording)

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


def test_the_question_phase_on_the_page_is_recorded_and_relearns_exactly(tmp_path, request):
    """The learner asks about each demonstration after it ends (`--learner-options review`):
    the page shows those questions with no action to press, says which demonstration they
    are about, and starts the next demonstration only after them; every phase question and
    its answer from the page is in the recording, which relearns exactly."""
    robot = robot_name(request)
    recording = tmp_path / "page.mcap"
    port = free_port()
    with System(free_endpoint(), robot, tmp_path) as s:
        s.start_router()
        recorder = s.start("recorder", ["record", *s.connect_args(), "--out", str(recording)])
        s.wait_alive("recorder", recorder)
        s.start_learner(tmp_path / "snapshots", 0, "--learner-options", "review")
        ui = s.start("ui", ["ui", *s.connect_args(), "--task", str(TASK_PATH), "--session",
                            SESSION, "--demos", str(len(DEMOS)), "--no-speech", "--ui-port",
                            str(port)])
        s.wait_alive("ui", ui)
        with browser() as chromium:
            page = chromium.new_page(viewport={"width": 1024, "height": 768})
            driver = PageDriver(page)
            driver.open(f"http://127.0.0.1:{port}/")
            in_phase: list[tuple[int, str]] = []
            for demo, actions in enumerate(DEMOS):
                driver.start()
                for action in actions[:-1]:
                    driver.act_and_answer(action, first_answer)
                state = driver.act(actions[-1])  # the end action: the phase follows
                while state["phase"] == "question":
                    assert state["reviewing"] and state["performed"] == []
                    assert driver.too_small_to_touch() == []  # eleven grades too
                    in_phase.append((demo, page.inner_text("#progress")))
                    state = driver.answer(first_answer)
                assert driver.wait_phase("ready", "finished")["demo"] == demo + 1
        assert in_phase, "the learner asked nothing after a demonstration"
        assert all(text.startswith(f"Demonstration {demo + 1} of {len(DEMOS)} done")
                   for demo, text in in_phase)
        assert recorder.stop() == 0, recorder.tail()
        messages = decoded_messages(recording)

    asked = [m for _, m in messages if isinstance(m, QuestionAsked) and m.phase == "review"]
    given = {m.question_id: m.answer for _, m in messages if isinstance(m, AnswerGiven)}
    assert len(asked) == len(in_phase)
    assert all(given.get(q.question_id) for q in asked)
    # each phase is about its demonstration, its turns numbered on from its actions
    for q in asked:
        assert q.step >= len(DEMOS[q.demo])
    with open_recording(recording) as rec:
        comparison = relearn_session(SESSION, group_sessions(rec.messages())[SESSION])
    assert comparison.identical, comparison.first_difference
    # `taskpref export`: a row per action and one per phase question, with its answer
    tables = tmp_path / "tables"
    export = Proc("export", ["export", str(recording), "--out", str(tables)],
                  tmp_path / "export.log")
    assert export.wait(120) == 0, export.tail()
    with open(tables / "turns.csv", newline="") as f:
        rows = [row for row in csv.DictReader(f) if row["session"] == SESSION]
    assert [r["action"] for r in rows if r["phase"] == "watching"] == [
        a for demo in DEMOS for a in demo]
    review = [r for r in rows if r["phase"] == "review"]
    assert [(r["question_id"], r["answer"]) for r in review] == [
        (q.question_id, given[q.question_id]) for q in asked]
    assert all(r["action"] == "" and r["outcome"] == "answered" for r in review)


def assert_the_page_says_the_part_is_done(driver: PageDriver) -> None:
    """The system has stopped: the page shows the last state it was sent before the stop
    (and acknowledged), not a lost connection."""
    driver.wait_for("document.body.dataset.connected === 'false'")
    assert driver.phase() == "done"
    assert driver.page.is_visible("text=Thank you, this part is done.")
    assert not driver.page.is_visible("#offline")  # "Connecting to the robot..."


def test_up_with_the_page_runs_it_in_place_of_the_dialogue_and_restarts_it(tmp_path):
    """`taskpref up --ui`: no dialogue or capture process, the page's process instead; killed,
    it is started again, and the page goes on with the session; Ctrl-C stops everything,
    and the page then says the part is done."""
    port = free_port()
    up = Proc("up", ["up", "--ui", "--ui-port", str(port), "--endpoint",
                     free_endpoint(), "--robot", "up-page", "--session",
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
            assert_the_page_says_the_part_is_done(driver)
        assert "ui: the done state shown on 1 open pages" in up.output()
    finally:
        up.stop()
        for _, pid in re.findall(r"started (\w+) \(pid (\d+)\)", up.output()):
            with contextlib.suppress(ProcessLookupError):  # only what this `up` started
                os.kill(int(pid), signal.SIGKILL)


def test_beyond_loopback_the_page_opens_at_the_address_up_prints(tmp_path):
    """`taskpref up --ui --ui-bind 0.0.0.0`: the page needs the token of the address up
    prints; without it the browser is told how to open it. The page's process, killed and
    started again by up, keeps the token, and the open page reconnects by itself."""
    port = free_port()
    up = Proc("up", ["up", "--ui", "--ui-bind", "0.0.0.0", "--ui-port", str(port),
                     "--endpoint", free_endpoint(), "--robot", "up-token", "--session",
                     "up-token", "--demos", "1", "--no-record", "--dashboard", "none",
                     "--snapshot-dir", str(tmp_path / "snapshots")], tmp_path / "up.log")
    try:
        printed = wait_until(lambda: re.search(rf"the page of session up-token: http://\S+:{port}"
                                               r"/\?token=(\S+)", up.output()), 60.0,
                             lambda: f"no address with a token in up's log:\n{up.tail()}")
        token = printed[1]
        with browser() as chromium:
            page = chromium.new_page(viewport={"width": 1024, "height": 768})
            wait_until(lambda: _answers(page, f"http://127.0.0.1:{port}/"), 60.0,
                       "the page's server")
            assert "the page needs its token: open the address" in page.content()
            driver = PageDriver(page)
            driver.open(f"http://127.0.0.1:{port}/?token={token}")
            driver.start()
            driver.act_and_answer("bread", first_answer)
            started = re.findall(r"started (\w+) \(pid (\d+)\)", up.output())
            os.kill(int(dict(started)["ui"]), signal.SIGKILL)
            driver.wait_for("document.body.dataset.connected === 'false'")
            driver.wait_for("document.body.dataset.connected === 'true'")  # the same token
            assert driver.wait_phase("demonstrating")["step"] == 1
            driver.act_and_answer("butter", first_answer)
        up.signal(signal.SIGINT)
        assert up.wait(30) == 0, up.tail()
    finally:
        up.stop()
        for _, pid in re.findall(r"started (\w+) \(pid (\d+)\)", up.output()):
            with contextlib.suppress(ProcessLookupError):  # only what this `up` started
                os.kill(int(pid), signal.SIGKILL)
    assert "ui exited with code -9; starting it again" in up.output()


def _answers(page, url: str) -> bool:
    try:
        page.goto(url)
    except Exception:  # not listening yet
        return False
    return True


def test_the_page_refuses_to_start_on_a_taken_port(tmp_path):
    """A port the page cannot have is one line naming the option, and exit code 2."""
    with taken_port() as port, System(free_endpoint(), "ui-taken-port", tmp_path) as s:
        s.start_router()
        ui = s.start("ui", ["ui", *s.connect_args(), "--ui-port", str(port)])
        assert ui.wait(60) == 2, ui.tail()
    assert f"--ui-bind 127.0.0.1 --ui-port {port}: cannot serve the page there" in ui.output()


def test_the_page_does_not_start_beside_another_dialogue(tmp_path):
    """Two dialogues would both ask every question: the page's process refuses to be the
    second, in one line, once the other's token has stayed past the router's lease."""
    with System(free_endpoint(), "ui-beside-dialogue", tmp_path) as s:
        s.start_router()
        s.start_dialogue(0)
        ui = s.start("ui", ["ui", *s.connect_args(), "--ui-port", str(free_port()),
                            "--no-speech"])
        assert ui.wait(60) == 1, ui.tail()
    assert "ui: not starting: another dialogue runs for this robot" in ui.output()


def _hostile_commands(rng: np.random.Generator, n: int) -> list[str | bytes]:
    """Messages the page's websocket must refuse, each with one reply: not JSON, cut off,
    nested deep, over a command's size, fields of the wrong type or out of range, unknown
    types and fields, binary frames."""
    valid = ['{"type": "start", "demo": 0, "step": 0}',
             '{"type": "action", "demo": 0, "step": 0, "action": "bread"}',
             '{"type": "answer", "question_id": "q1", "answer": "yes"}']
    wrong = ['{"type": "start", "demo": "0", "step": 0}',
             '{"type": "start", "demo": -1, "step": 0}',
             '{"type": "end", "demo": 0, "step": 4294967296}',
             '{"type": "action", "demo": 0, "step": 0, "action": 5}',
             '{"type": "action", "demo": 0, "step": 0, "action": ""}',
             '{"type": "answer", "question_id": "q1", "answer": null}',
             '{"type": "launch"}', '{"kind": "start"}', '{"type": "explain", "now": true}',
             "[]", "null", "1e400", '"start"']
    out: list[str | bytes] = []
    for i in range(n):
        kind = i % 6
        if kind == 0:
            out.append(bytes(rng.integers(0, 256, int(rng.integers(1, 200)), dtype=np.uint8)
                             ).decode("latin-1"))
        elif kind == 1:
            v = valid[i % len(valid)]
            out.append(v[: int(rng.integers(1, len(v)))])
        elif kind == 2:
            out.append("[" * int(rng.integers(100, 4000)))
        elif kind == 3:
            out.append('{"type": "explain", "pad": "' + "x" * int(rng.integers(4100, 60000))
                       + '"}')
        elif kind == 4:
            out.append(wrong[i % len(wrong)])
        else:
            out.append(bytes(rng.integers(0, 256, 64, dtype=np.uint8)))
    return out


async def _flood(url: str, messages: list[str | bytes], timeout_s: float) -> dict[str, int]:
    """Send every message on one websocket; count the replies by type until each message
    has had its refusal (or timeout_s has passed)."""
    import aiohttp

    counts = {"refused": 0, "state": 0, "closed": 0}
    async with aiohttp.ClientSession() as http, http.ws_connect(url) as ws:
        for m in messages:
            await (ws.send_bytes(m) if isinstance(m, bytes) else ws.send_str(m))
        async with asyncio.timeout(timeout_s):
            while counts["refused"] < len(messages):
                reply = await ws.receive()
                if reply.type != aiohttp.WSMsgType.TEXT:
                    counts["closed"] = ws.close_code or -1
                    break
                counts[json.loads(reply.data)["type"]] += 1
    return counts


def _refusal_lines(ui: Proc, timeout_s: float = 30.0) -> list[str]:
    """The ui's log lines about refused messages, once the flood's summary line is there
    (written when its second is over)."""
    def lines() -> list[str] | None:
        lines = [line for line in ui.output().splitlines()
                 if "ui: refused" in line or "more refused in 1 s" in line]
        return lines if any("more refused in 1 s" in line for line in lines) else None

    return wait_until(lines, timeout_s,
                      lambda: f"no summary of the refusals in the ui's log:\n{ui.tail()}")


def test_hostile_messages_on_the_pages_websocket_are_refused_and_change_nothing(tmp_path):
    """2000 hostile messages on the page's websocket: each refused with one reply, nothing
    published, the ui goes on, a frame over 64 KiB closes only its own connection, and a
    person's page works as before."""
    port = free_port()
    with System(free_endpoint(), "ui-hostile", tmp_path) as s:
        s.start_router()
        s.start_learner(tmp_path / "snapshots", 0)
        published = [s.collect("fuzz", channel) for channel in ("demo", "action", "answer")]
        ui = s.start("ui", ["ui", *s.connect_args(), "--session", "fuzz", "--demos", "1",
                            "--no-speech", "--ui-port", str(port)])
        s.wait_alive("ui", ui)
        url = f"http://127.0.0.1:{port}/ws"
        messages = _hostile_commands(np.random.default_rng(7), 2000)
        counts = asyncio.run(_flood(url, messages, 120.0))
        assert counts["refused"] == len(messages), counts
        oversized = asyncio.run(_flood(url, ["x" * 70_000, "{}"], 30.0))
        # Closed by the server: 1009 (message too big), or 1006 when the connection went
        # before the client read the close frame.
        assert oversized["closed"] in (1009, 1006) and oversized["refused"] == 0, oversized
        assert ui.running, ui.tail()
        assert all(c.messages == [] for c in published)
        refused_lines = _refusal_lines(ui)
        assert len(refused_lines) < 200  # a flood is a line a second, not a line a message

        with browser() as chromium:
            driver = PageDriver(chromium.new_page(viewport={"width": 1024, "height": 768}))
            driver.open(f"http://127.0.0.1:{port}/")
            driver.start()
            driver.act_and_answer("bread", first_answer)
        published[1].wait_until(lambda ms: len(ms) == 1, 20.0, "the action pressed")
        assert [m.action for m in published[1].messages] == ["bread"]


def test_up_with_the_page_refuses_a_taken_page_port(tmp_path):
    """Checked before anything starts: one line naming the option, exit code 2."""
    with taken_port() as port:
        for extra, words in ((["--ui-port", str(port)], f"--ui-port {port}: the port is taken"),):
            up = Proc("up", ["up", "--ui", "--endpoint", free_endpoint(),
                             "--snapshot-dir", str(tmp_path / "snapshots"), *extra],
                      tmp_path / "up.log")
            assert up.wait(60) == 2, up.tail()
            up.stop()
            lines = up.output().splitlines()
            assert len(lines) == 1 and lines[0].startswith("taskpref up: error: "), lines
            assert words in lines[0] and "started" not in up.output(), lines


def test_a_study_condition_taught_on_the_page_over_mutual_tls(tmp_path, request):
    """`taskpref study FILE next --ui --secure DIR`: the participant teaches on the page, whose
    process shows the routers its own role's certificate (`ui`); the session is recorded
    with the study's SessionMeta, and the routers refused nothing."""
    from taskpref.tools.recordings.recording import open_recording

    robot = robot_name(request)
    study = tmp_path / "page.toml"
    study.write_text(f'name = "page"\ntask = "{TASK_PATH}"\ndemos = 1\n\n[[conditions]]\n'
                     'id = "active"\nstrategy = "A"\n\n[[participants]]\nid = "p1"\n')
    endpoint, port, out = free_endpoint("tls", "localhost"), free_port(), tmp_path / "out"
    with System(endpoint, robot, tmp_path) as s:
        init = s.start("secure", ["secure", "init", str(tmp_path / "tp"), "--robot", robot,
                                  "--hosts", "localhost"])
        assert init.wait(120) == 0, init.tail()
        runner = s.start("study", [
            "study", str(study), "next", "--consent", "--ui", "--ui-port", str(port),
            "--secure", str(tmp_path / "tp"), "--robot", robot, "--endpoint", endpoint,
            "--dashboard", "none", "--out", str(out)])
        with browser() as chromium:
            driver = PageDriver(chromium.new_page(viewport={"width": 1024, "height": 768}))
            driver.open(f"http://127.0.0.1:{port}/", timeout_s=120.0)
            driver.start()
            for action in DEMOS[0][:-1]:
                driver.act_and_answer(action, first_answer)
            driver.wait_phase("demonstrating")
            driver.page.click("#end")  # the session's end: the study stops its system then
            assert runner.wait(120) == 0, runner.tail()
            assert_the_page_says_the_part_is_done(driver)
        output = runner.output()
        assert "ui: the done state shown on 1 open pages" in output
    assert "the participant teaches on the page" in output
    assert not re.search(r"router: refused", output), output[-4000:]
    assert driver.answers, "the active learner asked nothing"
    with open_recording(out / "recordings" / "page-p1-active.mcap") as rec:
        messages = list(rec.messages())
    decoded = [decoder_for(m.channel).decode(m.payload) for m in messages
               if m.channel in ("meta", "action", "answer")]
    (meta,) = [m for m in decoded if m.__class__.__name__ == "SessionMeta"]
    assert (meta.participant, meta.condition, meta.consent) == ("p1", "active", "given")
    assert [a.action for a in decoded if isinstance(a, ActionObserved)] == DEMOS[0]
    assert [(a.question_id, a.answer, a.source) for a in decoded
            if isinstance(a, AnswerGiven)] == [(q, a, "web") for q, a in driver.answers]


EVIL_PAGE = """<!doctype html><title>evil</title><script>
window.result = new Promise((resolve) => {
  const ws = new WebSocket("ws://127.0.0.1:PORT/ws");
  ws.onopen = () => { ws.send(JSON.stringify({type: "action", demo: 0, step: 1,
                                              action: "ham"})); resolve("opened"); };
  ws.onerror = () => resolve("refused");
});
</script>"""


async def _flood_from_outside(port: int, n: int) -> dict[str, int]:
    """n "what have you learned?" on the page's own origin, n handshakes of another site's
    page (each trying to press an action), n malformed HTTP requests."""
    import aiohttp

    url, own = f"http://127.0.0.1:{port}/ws", f"http://127.0.0.1:{port}"
    counts = {"replies": 0, "refused handshakes": 0, "malformed answered": 0}
    async with aiohttp.ClientSession() as http:
        async with http.ws_connect(url, headers={"Origin": own}) as ws:
            for _ in range(n):
                await ws.send_str('{"type": "explain"}')
            with contextlib.suppress(TimeoutError):
                while True:
                    await ws.receive_json(timeout=2.0)
                    counts["replies"] += 1
        for _ in range(n):
            try:
                async with http.ws_connect(url, headers={"Origin": "http://evil.example"}) as ws:
                    await ws.send_str('{"type": "action", "demo": 0, "step": 1, "action": "ham"}')
            except aiohttp.WSServerHandshakeError as exc:
                counts["refused handshakes"] += exc.status == 403
    for _ in range(n):
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: x\r\n\r\n")
        await writer.drain()
        counts["malformed answered"] += b" 400 " in (await reader.read(100))[:20]
        writer.close()
    return counts


def test_another_site_cannot_drive_the_page_and_a_flood_changes_nothing(tmp_path):
    """In Chromium, a page of another site (http://evil.example, routed by Playwright) opens
    the page's WebSocket to press an action: refused. Then 3,000 requests (explanations on
    the page's own origin, another site's handshakes, malformed HTTP): the session's model
    is unchanged, the robot says a few summaries (not thousands), the ui's log is a few
    lines with no traceback, and the person's page goes on as before."""
    port = free_port()
    with System(free_endpoint(), "ui-origin", tmp_path) as s:
        s.start_router()
        s.start_learner(tmp_path / "snapshots", 0)
        action, model, speech = (s.collect("flood", c) for c in ("action", "model", "speech"))
        ui = s.start("ui", ["ui", *s.connect_args(), "--session", "flood", "--demos", "1",
                            "--no-speech", "--ui-port", str(port)])
        s.wait_alive("ui", ui)
        with browser() as chromium:
            driver = PageDriver(chromium.new_page(viewport={"width": 1024, "height": 768}))
            driver.open(f"http://127.0.0.1:{port}/")
            driver.start()
            driver.act_and_answer("bread", first_answer)
            model.wait_until(lambda ms: len(ms) >= 1, 20.0, "the model after bread")
            before = (len(model.messages), model.messages[-1])

            evil = chromium.new_page()
            evil.route("http://evil.example/", lambda route: route.fulfill(
                content_type="text/html", body=EVIL_PAGE.replace("PORT", str(port))))
            evil.goto("http://evil.example/")
            assert evil.evaluate("window.result") == "refused"

            started = time.monotonic()
            with ThreadPoolExecutor(1) as pool:  # Playwright's loop runs on this thread
                counts = pool.submit(asyncio.run, _flood_from_outside(port, 1000)).result()
            flood_s = time.monotonic() - started
            assert counts["replies"] >= 990, counts  # each explanation answered or refused
            assert counts["refused handshakes"] == 1000, counts
            assert counts["malformed answered"] == 1000, counts
            time.sleep(2.0)  # what the flood set off has happened
            assert (len(model.messages), model.messages[-1]) == before
            assert [a.action for a in action.messages] == ["bread"]
            summaries = [u for u in speech.messages if u.role == "summary"]
            explained = json.loads(s.bus.query(f"{rpc_key('ui-origin', 'explain')}?session="
                                               "flood", timeout_s=5.0)[0][1])["lines"]
            # EXPLAIN_BURST, then 0.5 a second (services/ui/server.py)
            assert len(summaries) <= len(explained) * (2 + 0.5 * flood_s), len(summaries)
            assert len(speech.messages) < 100, len(speech.messages)

            driver.act_and_answer("butter", first_answer)  # the person's page works as before
        action.wait_until(lambda ms: len(ms) == 2, 20.0, "the action after the flood")
        assert [a.action for a in action.messages] == ["bread", "butter"]
        assert ui.running, ui.tail()
        refused_lines = _refusal_lines(ui)
    out = ui.output()
    assert "Traceback" not in out, out[-3000:]
    assert len(out.splitlines()) < 150, len(out.splitlines())
    assert len(refused_lines) < 100, len(refused_lines)
