"""The dashboard: a real session into an .rrd, read back with Rerun's own reader; its modes.

The session is the real learner, dialogue (virtual teacher) and capture (virtual user)
services on the in-memory bus, with the dashboard service beside them saving to a file.
"""

from __future__ import annotations

import logging
import re
import socket
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import psutil
import pyarrow as pa
import pytest
import rerun as rr
from helpers import free_port
from rerun.chunk import RrdReader
from taskpref.schemas.files import default_task_path, default_user_paths, load_task, load_user
from taskpref.schemas.keys import channel_key, decoder_for
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    AnswerOption,
    DemoEnded,
    ModelUpdated,
    NoQuestion,
    QuestionAsked,
    Utterance,
    encode,
    now_ns,
)
from taskpref.services.capture.service import CaptureConfig, CaptureService
from taskpref.services.dashboard import main as dashboard_main
from taskpref.services.dashboard.chain import likeliest_path, untangled
from taskpref.services.dashboard.offline import write_rrd
from taskpref.services.dashboard.panels import (
    NO_EXPLANATION,
    labelled,
)
from taskpref.services.dashboard.service import Dashboard, DashboardService, TruthSource
from taskpref.services.dashboard.viewers import (
    Viewer,
    ViewerOptions,
    ViewerUnavailable,
    check_url,
    open_viewer,
)
from taskpref.services.dialogue.answerers import VirtualTeacher
from taskpref.services.dialogue.service import DialogueConfig, DialogueService
from taskpref.services.dialogue.speech import SpeechConfig
from taskpref.services.dialogue.voice import AtOnce
from taskpref.services.kit.bus import MemoryBus
from taskpref.services.kit.worker import Inbox
from taskpref.services.learner.service import LearnerConfig, LearnerService

ROBOT = "r1"
SESSION = "s1"
TASK = load_task(default_task_path())
USER_FILE = default_user_paths()[0]
USER = load_user(USER_FILE, TASK)


class Silent:
    def say(self, text: str, name: str) -> bool:
        return False

    def close(self) -> None:
        pass


def attach(bus: MemoryBus, service, subscriptions) -> tuple[Inbox, object]:
    inbox = Inbox()
    for key_expr in subscriptions:
        bus.subscribe(key_expr, inbox.put)
    return inbox, service


def settle(*parts) -> None:
    for _ in range(10_000):
        if sum(inbox.drain(service) for inbox, service in parts) == 0:
            return
    raise AssertionError("the services never went quiet")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """Two demonstrations of learner A through every service; the dashboard saves them."""
    out = tmp_path_factory.mktemp("dashboards")
    bus = MemoryBus()
    # with the question phase: its questions are shown too
    learner = LearnerService(bus, TASK, LearnerConfig(robot=ROBOT, strategy="A",
                                                      learner_options="review"))
    capture = CaptureService(CaptureConfig(robot=ROBOT, session=SESSION, task=TASK, user=USER,
                                           demonstrations=2, seed=0), bus, clock=lambda: 0.0)
    dialogue_config = DialogueConfig(robot=ROBOT, task=TASK, user=USER, speech=SpeechConfig("none"))
    dialogue = DialogueService(dialogue_config, bus, VirtualTeacher(TASK, USER, 0),
                               AtOnce(Silent()))
    with Viewer(ViewerOptions(mode="save", out=out)) as viewer:
        dashboard = DashboardService(ROBOT, Dashboard(viewer.recording, TruthSource(USER_FILE)))
        parts = [attach(bus, learner, learner.subscriptions),
                 attach(bus, capture, capture.subscriptions()),
                 attach(bus, dialogue, dialogue.subscriptions()),
                 attach(bus, dashboard, dashboard.subscriptions())]
        capture.start()
        settle(*parts)
        assert capture.finished
    models = [decoder_for("model").decode(p)
              for _, p in bus.messages(channel_key(ROBOT, SESSION, "model"))]
    return {"rrd": out / f"{SESSION}.rrd", "bus": bus, "learner": learner, "models": models}


def columns(rrd: Path, entity: str, component: str) -> list[tuple[int, object]]:
    """(step, value) of every row of `component` logged on `entity`, in logged order."""
    rows = []
    for chunk in RrdReader(rrd).stream():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        match = [n for n in names if n.endswith(component)]
        if not match:
            continue
        steps = batch.column("step").to_pylist()
        rows += list(zip(steps, batch.column(match[0]).to_pylist(), strict=True))
    return rows


def logged_times(rrd: Path, entity: str) -> list[int]:
    """The "time" timeline (ns since the epoch) of every row logged on `entity`."""
    times = []
    for chunk in RrdReader(rrd).stream():
        if chunk.entity_path == entity and not chunk.is_static:
            column = chunk.to_record_batch().column("time")
            times += column.cast(pa.int64()).to_pylist()
    return sorted(times)


def tensor_at_last_step(rrd: Path) -> np.ndarray:
    rows = columns(rrd, "/model/transition/matrix", "Tensor:data")
    last = max(step for step, _ in rows)
    [*_, (_, cell)] = [r for r in rows if r[0] == last]
    data = cell[0]
    shape = [d for d in data["shape"]]
    return np.asarray(data["buffer"], dtype=np.float64).reshape(shape)


def test_the_recording_holds_every_panel(session):
    entities = {chunk.entity_path for chunk in RrdReader(session["rrd"]).stream()}
    actions = TASK.ids
    expected = {
        "/model/transition/matrix", "/model/transition/heatmap/cells",
        "/model/transition/heatmap/values", "/model/transition/heatmap/rows",
        "/model/transition/heatmap/columns", "/model/transition/heatmap/unseen",
        "/model/transition/heatmap/scale/bar", "/model/transition/heatmap/ticks",
        "/markov/chain", "/uncertainty/start", "/questions/tau", "/questions/chosen",
        "/questions/asked", "/questions/top", "/session/log", "/session/learned",
        "/session/demo", "/kl/truth", "/prediction/hit_rate", "/prediction/hits",
        "/prediction/log_loss/observed", "/prediction/log_loss/uniform",
        *(f"/model/start/{a}" for a in actions),
        *(f"/uncertainty/rows/{a}" for a in actions if a != TASK.end_action),
        "/entropy/start", "/entropy/total",
        *(f"/entropy/rows/{a}" for a in actions if a != TASK.end_action),
    }
    assert expected <= entities, sorted(expected - entities)
    assert any(e.startswith("/questions/pool/") for e in entities)
    [recording] = RrdReader(session["rrd"]).recordings()
    assert RrdReader(session["rrd"]).blueprints(), "the blueprint is in the file"


def test_the_matrix_at_the_last_step_is_the_learners_final_posterior_mean(session):
    final = session["learner"].model(SESSION).transition_mean
    logged = tensor_at_last_step(session["rrd"])
    assert logged.shape == (TASK.k, TASK.k)
    np.testing.assert_array_equal(logged, np.asarray(session["models"][-1].transition_mean))
    assert np.allclose(logged, final, rtol=0, atol=1e-12)


def test_the_steps_count_the_sessions_actions_and_kl_falls(session):
    rows = columns(session["rrd"], "/kl/truth", "Scalars:scalars")
    steps = [s for s, _ in rows]
    models = session["models"]
    actions = [m for m in models if m.cause == "action"]
    assert max(steps) == len(actions) - 1 and steps == sorted(steps)
    kl = [v[0] for _, v in rows]
    assert kl[-1] < kl[0]


def test_the_entropy_panel_is_what_the_selector_sees_per_row_and_in_total(session):
    """The learner's own entropies, as published (ModelUpdated): per row, pi's and the
    total, at each model's step; once rows are learned they are below 0 (differential
    entropies), which the panel's title says."""
    models = session["models"]
    total = [v[0] for _, v in columns(session["rrd"], "/entropy/total", "Scalars:scalars")]
    assert total == [m.total_entropy for m in models]
    start = [v[0] for _, v in columns(session["rrd"], "/entropy/start", "Scalars:scalars")]
    assert start == [m.start_entropy for m in models]
    bread = TASK.index("bread")
    rows = [v[0] for _, v in columns(session["rrd"], "/entropy/rows/bread", "Scalars:scalars")]
    assert rows == [m.row_entropy[bread] for m in models]
    assert min(total) < 0 and total[-1] < total[0]
    from taskpref.services.dashboard.layout import blueprint

    def names(part) -> list[str]:
        below = [n for c in getattr(part, "contents", []) for n in names(c)]
        return [*([part.name] if getattr(part, "name", None) else []), *below]

    views = names(blueprint(k=TASK.k).root_container)
    assert "entropy per row, as the question selector sees it: nats, below 0 once sure" in views
    assert views.index("uncertainty and entropy") + 1 == views.index(
        "uncertainty: expected KL of each row from its mean, bits (0 = learned)")


def test_a_heatmap_row_prints_at_most_two_values_never_side_by_side():
    """However many cells of a row qualify, its top value and at most one more."""
    tangled = np.array([0.16, 0.17, 0.15, 0.18, 0.16, 0.18, 0.0, 0.0])
    assert labelled(tangled) == [3, 5]  # the two 0.18s, two apart; six cells qualified
    assert labelled(np.array([0.2, 0.3, 0.25, 0.25])) == [1, 3]
    assert labelled(np.array([0.1, 0.8, 0.1])) == [1]
    assert labelled(np.full(5, 0.2)) == []  # a uniform row: nothing learned, nothing printed


def test_the_chain_puts_its_likeliest_path_round_the_circle():
    actions = ["a", "b", "c", "d"]
    start = np.array([0.1, 0.1, 0.7, 0.1])
    matrix = np.array([[0.1, 0.1, 0.1, 0.7], [0.7, 0.1, 0.1, 0.1], [0.1, 0.6, 0.2, 0.1],
                       [0.25, 0.25, 0.25, 0.25]])
    assert likeliest_path(actions, start, matrix) == ["c", "b", "a", "d"]
    assert likeliest_path(actions, start, matrix, end_rows=[1]) == ["c", "b", "a", "d"]
    clear = [(None, 2, 0.7), (0, 3, 0.7), (1, 0, 0.7), (2, 1, 0.6), (2, 2, 0.2)]
    assert untangled(clear, 4) == clear  # K + 1 edges at most: all drawn
    tangled = [(r, j, p) for r in (None, 0, 1, 2) for j, p in ((0, 0.3), (1, 0.25))]
    assert untangled(tangled, 4) == [(r, 0, 0.3) for r in (None, 0, 1, 2)]


def test_offline_writes_the_same_matrix_from_recorded_messages(session, tmp_path):
    records = [(k, p, 1_000 + n) for n, (k, p) in enumerate(session["bus"].published)]
    records.append(("taskpref/r1/rpc/status", b"{}", 10**9))  # not a channel: skipped
    out = tmp_path / "replay.rrd"
    logged = write_rrd(iter(records), out, user=USER_FILE)
    assert logged > len(session["models"])
    np.testing.assert_array_equal(tensor_at_last_step(out), tensor_at_last_step(session["rrd"]))
    # the wall-clock timeline is the records' log times
    model_times = [t for k, _, t in records if k.endswith("/model")]
    assert logged_times(out, "/model/transition/matrix") == model_times


def test_a_bad_message_is_skipped_and_the_next_one_shown(tmp_path, caplog):
    model = ModelUpdated(
        session="x", seq=0, stamp_ns=1, cause="action", demo=0, step=0, actions=["a", "b"],
        start_alpha=[1.0, 2.0], transition_alpha=[[1.0, 1.0], [1.0, 3.0]],
        start_mean=[1 / 3, 2 / 3], transition_mean=[[0.5, 0.5], [0.25, 0.75]],
        start_entropy=0.0, row_entropy=[0.0, 0.0], total_entropy=0.0, questions_asked=0)
    key = channel_key(ROBOT, "x", "model")
    out = tmp_path / "x.rrd"
    ragged = msgspec.structs.replace(model, transition_mean=[[0.5, 0.5], [1.0]])
    other = channel_key(ROBOT, "y", "model")
    with caplog.at_level(logging.WARNING, "taskpref.dashboard"):
        n = write_rrd([(key, b"not json", 1), (key, b"{}", 2), (key, encode(model), 3),
                       (other, encode(ragged), 4)], out)
    assert n == 1
    assert len([r for r in caplog.records if key in r.getMessage()]) == 1
    [ragged_line] = [r.getMessage() for r in caplog.records if other in r.getMessage()]
    assert "ModelUpdated does not fit its panels" in ragged_line
    np.testing.assert_array_equal(tensor_at_last_step(out), [[0.5, 0.5], [0.25, 0.75]])


# -- modes ----------------------------------------------------------------------------------


@pytest.mark.parametrize("url", ["http://localhost:9876", "rerun+http://host:99999/proxy",
                                 "rerun+http://host:9876/other", "nonsense"])
def test_a_malformed_viewer_address_is_refused_naming_it(url):
    with pytest.raises(ValueError, match=re.escape(f"viewer address {url!r}: ")):
        check_url(url)


def test_the_command_refuses_a_malformed_address_in_one_line():
    done = subprocess.run([sys.executable, "-m", "taskpref.tools.cli", "dashboard",
                           "--viewer", "connect", "--url", "localhost:9876"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr.splitlines() == [
        "taskpref dashboard: error: viewer address 'localhost:9876': expected"
        " rerun+http://HOST:PORT/proxy (scheme rerun, rerun+http, rerun+https, path /proxy)"]


def test_an_unreachable_viewer_is_one_clear_line_and_the_dashboard_goes_on(caplog):
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    with pytest.raises(ViewerUnavailable, match=re.escape(f"no Rerun viewer at {url}: ")):
        open_viewer(ViewerOptions(mode="connect", url=url))
    with caplog.at_level(logging.ERROR, "taskpref.dashboard"):
        viewer = dashboard_main.open_viewer_or_none(ViewerOptions(mode="connect", url=url))
    [line] = [r.getMessage() for r in caplog.records]
    assert line.startswith(f"dashboard: no Rerun viewer at {url}") and "going on" in line
    with viewer:
        assert viewer.recording(SESSION) is None  # messages are still taken, shown nowhere


def test_spawn_without_a_display_says_so(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux's")
    with pytest.raises(ViewerUnavailable, match="no display"):
        open_viewer(ViewerOptions(mode="spawn"))


@pytest.mark.processes  # the rerun viewer's web server
def test_serve_web_binds_loopback_by_default_and_takes_a_recording(tmp_path):
    grpc_port, web_port = free_port(), free_port()
    options = ViewerOptions(mode="serve-web", grpc_port=grpc_port, web_port=web_port)
    assert options.bind == "127.0.0.1"
    with open_viewer(options) as viewer:
        listening = {(c.laddr.ip, c.laddr.port) for c in psutil.net_connections("tcp")
                     if c.status == psutil.CONN_LISTEN and c.laddr.port in (grpc_port, web_port)}
        assert listening == {("127.0.0.1", grpc_port), ("127.0.0.1", web_port)}
        assert viewer.url == f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        rec = viewer.recording(SESSION)
        rec.log("probe", rr.TextLog("hello"))
        process = viewer.process
    assert process.poll() is not None, "closing the viewer stops the web server"
    for port in (grpc_port, web_port):
        with pytest.raises(ConnectionRefusedError):  # and nothing it started listens on
            socket.create_connection(("127.0.0.1", port), timeout=2.0).close()


def test_the_dashboard_command_line_becomes_options(tmp_path):
    import argparse

    parser = argparse.ArgumentParser()
    dashboard_main.add_arguments(parser)
    args = parser.parse_args(["--viewer", "serve-web", "--web-port", "9100", "--user",
                              str(USER_FILE), "--seed", "3"])
    options = dashboard_main.viewer_options(args)
    assert (options.mode, options.bind, options.web_port) == ("serve-web", "127.0.0.1", 9100)
    truth = dashboard_main.truth_source(args)
    assert (truth.user, truth.seed) == (USER_FILE, 3)
    bad = parser.parse_args(["--user", str(default_task_path())])
    with pytest.raises(ValueError):
        dashboard_main.truth_source(bad)


def test_questions_carry_their_scores_into_the_recording(session):
    asked = [decoder_for("question").decode(p)
             for _, p in session["bus"].messages(channel_key(ROBOT, SESSION, "question"))]
    asked = [m for m in asked if isinstance(m, QuestionAsked)]
    rows = columns(session["rrd"], "/questions/chosen", "Scalars:scalars")
    assert [v[0] for _, v in rows] == [m.score for m in asked]


def test_demonstration_boundaries_sit_between_their_steps(session):
    rows = columns(session["rrd"], "/session/demo", "StateChange:state")
    lengths = [m.actions for m in (decoder_for("demo").decode(p) for _, p in
               session["bus"].messages(channel_key(ROBOT, SESSION, "demo")))
               if isinstance(m, DemoEnded)]
    n0, n1 = lengths
    assert [(step, value[0]) for step, value in rows] == [
        (0, "demo 1"), (n0, ""), (n0, "demo 2"), (n0 + n1, "")]


def test_every_panel_is_on_both_timelines(session):
    for chunk in RrdReader(session["rrd"]).stream():
        if not chunk.is_static and chunk.entity_path.split("/")[1] in (
                "model", "markov", "uncertainty", "questions", "session", "kl", "prediction"):
            assert {"step", "time"} <= set(chunk.timeline_names), chunk.entity_path


def test_a_line_that_overtakes_its_question_is_shown_at_the_questions_step(tmp_path):
    def msg(cls, **fields):
        return cls(session="o", seq=0, stamp_ns=1, **fields)

    key = lambda channel: channel_key(ROBOT, "o", channel)  # noqa: E731
    question = msg(QuestionAsked, question_id="q1", demo=0, step=1, kind="PFQ",
                   text="After taking the bread, do you always spread butter?",
                   options=[AnswerOption(answer="yes", text="Yes")], pre="bread",
                   post="butter", adverb="always")
    records = [
        (key("action"), encode(msg(ActionObserved, demo=0, step=0, action="bread")), 1),
        (key("answer"), encode(msg(AnswerGiven, question_id="q1", answer="yes")), 2),
        (key("speech"), encode(msg(Utterance, text="Never asked", role="feedback",
                                   question_id="q9")), 3),
        (key("question"), encode(question), 4),
        (key("action"), encode(msg(ActionObserved, demo=0, step=1, action="butter")), 5),
        (key("demo"), encode(msg(DemoEnded, demo=0, actions=2)), 6),
    ]
    out = tmp_path / "o.rrd"
    assert write_rrd(records, out) == len(records)
    lines = {text[0]: step for step, text in columns(out, "/session/log", "TextLog:text")}
    assert lines["person answers 'yes' to q1"] == 1
    assert lines["robot says: Never asked"] == 2  # shown when the demonstration ends


def test_the_only_timelines_are_step_and_time(session):
    timelines = set()
    for chunk in RrdReader(session["rrd"]).stream():
        timelines |= set(chunk.timeline_names)
    assert timelines == {"step", "time"}


# -- what the panels say --------------------------------------------------------------------


def _decoded(bus: MemoryBus, channel: str) -> list:
    return [decoder_for(channel).decode(p)
            for _, p in bus.messages(channel_key(ROBOT, SESSION, channel))]


def _last_at_each_step(rows: list[tuple[int, object]]) -> dict[int, object]:
    return {step: value for step, value in rows}  # logged order: the last one wins


def test_the_prediction_panel_is_what_the_recorded_models_foresaw(session):
    """Recomputed here from the recorded models and actions alone: the model published last
    before each action's update foresees it from the previous action of its demonstration."""
    actions = {(a.demo, a.step): TASK.index(a.action)
               for a in _decoded(session["bus"], "action") if isinstance(a, ActionObserved)}
    before = (np.asarray(TASK.start_prior, float), np.asarray(TASK.transition_prior, float))
    losses, hits, rates, in_demo = [], [], [], {}
    for m in session["models"]:
        if m.cause == "action":
            observed = actions[(m.demo, m.step)]
            row = before[0] if m.step == 0 else before[1][actions[(m.demo, m.step - 1)]]
            p = row / row.sum()
            losses.append(-np.log(p[observed]))
            hit = p[observed] == p.max() and np.count_nonzero(p == p.max()) == 1
            hits.append(hit)
            in_demo.setdefault(m.demo, []).append(hit)
            rates.append(np.mean(in_demo[m.demo]))
            assert (m.prediction.hit, m.prediction.observed) == (hit, TASK.ids[observed])
        before = (np.asarray(m.start_alpha), np.asarray(m.transition_alpha))
    rrd = session["rrd"]
    logged = [v[0] for _, v in columns(rrd, "/prediction/log_loss/observed", "Scalars:scalars")]
    np.testing.assert_allclose(logged, losses, rtol=0, atol=1e-12)
    rate = [v[0] for _, v in columns(rrd, "/prediction/hit_rate", "Scalars:scalars")]
    np.testing.assert_allclose(rate, rates, rtol=0, atol=1e-12)
    marks = sorted([(s, True) for s, _ in columns(rrd, "/prediction/hits", "Scalars:scalars")]
                   + [(s, False) for s, _ in columns(rrd, "/prediction/misses",
                                                     "Scalars:scalars")])
    assert [hit for _, hit in marks] == hits
    assert [s for s, _ in marks] == list(range(len(hits)))
    assert not hits[0], "a uniform prior foresees nothing: the first action is no hit"
    assert any(hits), "the classic user's second demonstration is foreseen"


def test_rows_without_evidence_are_greyed_and_marked(session):
    rrd = session["rrd"]
    final = session["models"][-1]
    prior = np.asarray(TASK.transition_prior, float)
    alpha = np.asarray(final.transition_alpha)
    unseen = [i for i in range(TASK.k) if np.array_equal(alpha[i], prior[i])]
    end = TASK.index(TASK.end_action)
    assert end in unseen and len(unseen) >= 2  # the end's row and at least one more
    positions = _last_at_each_step(columns(rrd, "/model/transition/heatmap/unseen",
                                           "Points2D:positions"))
    labels = _last_at_each_step(columns(rrd, "/model/transition/heatmap/unseen",
                                        "Points2D:labels"))
    last = max(positions)
    marked = {round(y - 1.5): text for (_, y), text in zip(positions[last], labels[last],
                                                           strict=True)}
    assert marked == {i: "end: nothing follows" if i == end else "not seen yet"
                      for i in unseen}
    # their cells are grey, the others viridis; no value is printed in them
    [*_, (_, image)] = columns(rrd, "/model/transition/heatmap/cells", "Image:buffer")
    cells = np.asarray(image[0], dtype=np.uint8).reshape(TASK.k + 1, TASK.k, 3)
    assert all((cells[i + 1] == 70).all() for i in unseen)
    assert not any((cells[i + 1] == 70).all() for i in range(TASK.k) if i not in unseen)
    values = _last_at_each_step(columns(rrd, "/model/transition/heatmap/values",
                                        "Points2D:positions"))[last]
    assert {round(y - 1.5) for _, y in values}.isdisjoint(unseen)


_TOP_LINE = re.compile(r"^(\d+)\. (\*\*)?`([-+]\d+\.\d{3})` (.*?)( — asked\*\*)?$")


def test_the_best_questions_are_named_in_english_with_their_recorded_scores(session):
    tops = _last_at_each_step(columns(session["rrd"], "/questions/top", "TextDocument:text"))
    every = [m for m in _decoded(session["bus"], "question") if isinstance(m, QuestionAsked)]
    # a question phase's questions share their demonstration's last step: the panel there
    # shows the last of them; each is in the session's log
    asked = [m for m in every if m.phase == "watching"]
    assert asked and len(asked) < len(every)
    log = " ".join(text for _, (text, *_) in columns(session["rrd"], "/session/log",
                                                      "TextLog:text"))
    assert all(m.text in log for m in every if m.phase == "review")
    for m in asked:
        text = tops[_step_of(session, m)][0]
        ranked = [x for x in map(_TOP_LINE.match, text.splitlines()) if x is not None]
        pool = sorted(s.score for s in m.pool)
        top = [float(x.group(3)) for x in ranked][:5]
        assert top == [round(v, 3) for v in pool[:5]], m.question_id
        [mine] = [x for x in ranked if x.group(5) is not None]
        assert mine.group(4) == m.text  # the learner's own English
        assert float(mine.group(3)) == round(m.score, 3)
        assert int(mine.group(1)) == 1 + sorted(pool).index(m.score)
        others = [x.group(4) for x in ranked if x.group(5) is None]
        assert all(w.endswith("?") and w[0].isupper() for w in others), others


def _step_of(session, m) -> int:
    """The session-wide step of (demo, step): the actions of earlier demonstrations first."""
    ends = [d.actions for d in _decoded(session["bus"], "demo") if isinstance(d, DemoEnded)]
    return sum(ends[:m.demo]) + m.step


def test_demonstrations_and_actions_are_numbered_from_one(session):
    text = [t[0] for _, t in columns(session["rrd"], "/session/log", "TextLog:text")]
    assert "demonstration 1 starts" in text and "demonstration 2 starts" in text
    assert not any("demonstration 0" in t for t in text)
    assert any(t.endswith("(demonstration 1, action 1)") for t in text)
    learned = columns(session["rrd"], "/session/learned", "TextDocument:text")
    assert "*after demonstration 2, action " in learned[-1][1][0]


def test_what_have_you_learned_speaks_as_the_learner_does(session):
    """The panel's lines after the last turn are the learner's rpc/explain lines."""
    rows = columns(session["rrd"], "/session/learned", "TextDocument:text")
    assert len({step for step, _ in rows}) == len([m for m in session["models"]
                                                   if m.cause == "action"])
    bullets = [line[2:] for line in rows[-1][1][0].splitlines() if line.startswith("- ")]
    learner = session["learner"]
    said = msgspec.json.decode(learner.query_explain(
        f"taskpref/{ROBOT}/rpc/explain", f"session={SESSION}"))
    assert bullets == said["lines"]
    assert bullets[0].startswith("You started by taking the bread every time so far (2 of 2)")


def _rewritten(session, change) -> list[tuple[str, bytes, int]]:
    """The session's messages as (key, payload, log time), each changed by change(message)."""
    records = []
    for t, (key, payload) in enumerate(session["bus"].published):
        try:
            channel = key.rsplit("/", 1)[1]
            payload = encode(change(decoder_for(channel).decode(payload)))
        except KeyError:  # not a channel the dashboard reads
            pass
        records.append((key, payload, 1000 + t))
    return records


def test_a_recording_without_predictions_still_says_what_was_learned(session, tmp_path):
    """Recordings made before predictions were published: the summary is the learner's."""
    def no_prediction(m):
        return msgspec.structs.replace(m, prediction=None) if isinstance(m, ModelUpdated) else m

    out = tmp_path / "old.rrd"
    write_rrd(_rewritten(session, no_prediction), out)
    [*_, (_, last)] = columns(out, "/session/learned", "TextDocument:text")
    assert "- You started by taking the bread" in last[0]
    assert columns(out, "/prediction/hit_rate", "Scalars:scalars") == []


def test_a_recording_without_the_learners_words_shows_the_keys_and_says_so(session, tmp_path):
    """Recordings made before summaries and pool questions' words were published: the
    dashboard rebuilds nothing, it shows the pool's keys (the asked question in its words)."""
    def unworded(m):
        if isinstance(m, ModelUpdated):
            return msgspec.structs.replace(m, explanation=[])
        if isinstance(m, QuestionAsked | NoQuestion):
            pool = [msgspec.structs.replace(s, text=None) for s in m.pool]
            return msgspec.structs.replace(m, pool=pool)
        return m

    out = tmp_path / "unworded.rrd"
    write_rrd(_rewritten(session, unworded), out)
    [*_, (_, last)] = columns(out, "/session/learned", "TextDocument:text")
    assert last[0].endswith(f"- {NO_EXPLANATION}")
    tops = _last_at_each_step(columns(out, "/questions/top", "TextDocument:text"))
    asked = [m for m in _decoded(session["bus"], "question") if isinstance(m, QuestionAsked)
             and m.phase == "watching"]  # the phase's share a step (see above)
    for m in asked:
        ranked = [x for x in map(_TOP_LINE.match, tops[_step_of(session, m)][0].splitlines())
                  if x is not None]
        [mine] = [x for x in ranked if x.group(5) is not None]
        assert mine.group(4) == m.text
        others = {x.group(4) for x in ranked if x.group(5) is None}
        assert others and others <= {s.question_id for s in m.pool}


# -- a recording it did not receive whole ---------------------------------------------------


@pytest.mark.slow  # two dashboards' recordings of a whole session, one joined midway
def test_a_session_joined_midway_never_replaces_a_whole_recording(session, tmp_path):
    whole = tmp_path / f"{SESSION}.rrd"
    whole.write_bytes(session["rrd"].read_bytes())
    published = session["bus"].published
    restore = msgspec.structs.replace(session["models"][-1], cause="restore",
                                      seq=session["models"][-1].seq + 1)
    joined = [(k, p) for k, p in published[len(published) // 2:]]
    restored = [(channel_key(ROBOT, SESSION, "model"), encode(restore))]  # a restarted learner
    for messages in (joined, restored):
        with Viewer(ViewerOptions(mode="save", out=tmp_path)) as viewer:
            dashboard = Dashboard(viewer.recording)
            for t, (key, payload) in enumerate(messages):
                dashboard.handle(key, payload, 1000 + t)
        assert whole.read_bytes() == session["rrd"].read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        f"{SESSION}.partial.2.rrd", f"{SESSION}.partial.rrd", f"{SESSION}.rrd"]
    assert RrdReader(tmp_path / f"{SESSION}.partial.2.rrd").recordings()
    # what it learned, from the model: the actions before it joined were not seen here
    [*_, (_, said)] = columns(tmp_path / f"{SESSION}.partial.rrd", "/session/learned",
                              "TextDocument:text")
    assert "- You started by taking the bread every time so far (" in said[0]
    # a session received from its first message is the session's own file
    with Viewer(ViewerOptions(mode="save", out=tmp_path / "again")) as viewer:
        dashboard = Dashboard(viewer.recording)
        for t, (key, payload) in enumerate(published):
            dashboard.handle(key, payload, 1000 + t)
    assert [p.name for p in (tmp_path / "again").iterdir()] == [f"{SESSION}.rrd"]
    # A session stamped before the dashboard started (a publisher's cache handed it) whose
    # whole recording is kept already is joined midway beside it; replayed into a folder
    # without one (`taskpref replay` keeps the recorded stamps), it is the session's own file.
    for folder, names in (("again", [f"{SESSION}.partial.rrd", f"{SESSION}.rrd"]),
                          ("replayed", [f"{SESSION}.rrd"])):
        kept = (tmp_path / folder / f"{SESSION}.rrd").read_bytes() if folder == "again" else None
        with Viewer(ViewerOptions(mode="save", out=tmp_path / folder)) as viewer:
            dashboard = Dashboard(viewer.recording, since_ns=now_ns(), kept=viewer.has_whole)
            for t, (key, payload) in enumerate(published):
                dashboard.handle(key, payload, 1000 + t)
        assert sorted(p.name for p in (tmp_path / folder).iterdir()) == names
        if kept is not None:
            assert (tmp_path / folder / f"{SESSION}.rrd").read_bytes() == kept


def test_a_flood_of_new_session_names_makes_a_bounded_number_of_recordings(caplog):
    """At most NEW_BURST new sessions at once (then NEW_PER_S a second, by log time); the
    rest is counted as dropped and said in one line, and a shown session goes on."""
    from taskpref.schemas.messages import DemoStarted
    from taskpref.services.dashboard import service as dashboard_service

    made = []
    dashboard = Dashboard(lambda session, **_: made.append(session))  # counted, not shown
    first = encode(DemoStarted(session="real", seq=0, stamp_ns=1, demo=0))
    dashboard.handle(channel_key(ROBOT, "real", "demo"), first, 0)
    with caplog.at_level(logging.WARNING, "taskpref.dashboard"):
        for i in range(1000):
            name = f"flood-{i}"
            dashboard.handle(channel_key(ROBOT, name, "demo"),
                             encode(DemoStarted(session=name, seq=0, stamp_ns=1, demo=0)), 0)
    assert len(made) == dashboard_service.NEW_BURST
    assert dashboard.dropped == 1000 - (dashboard_service.NEW_BURST - 1)
    assert len([r for r in caplog.records if "not shown" in r.getMessage()]) == 1
    again = encode(DemoStarted(session="real", seq=1, stamp_ns=2, demo=1))
    dashboard.handle(channel_key(ROBOT, "real", "demo"), again, 0)
    assert dashboard.dropped == 1000 - (dashboard_service.NEW_BURST - 1)
    dashboard.handle(channel_key(ROBOT, "late", "demo"), first.replace(b"real", b"late"),
                     2 * 10**9)  # two seconds on: room for 40 more
    assert made[-1] == "late"
