"""Dialogue and capture services: their logic on the in-memory bus, with a small fake learner.

The fake learner runs the real core Learner (strategy A, exact engine) and publishes what
the learner service publishes: ModelUpdated then QuestionAsked, or NoQuestion and TurnEnded,
after each action; ModelUpdated(cause="answer") and TurnEnded after each answer but "I don't
know", which gets TurnEnded only.
"""

from __future__ import annotations

import io
import threading
from pathlib import Path

import msgspec
import numpy as np
import pytest
from taskpref.schemas.files import default_task_path, default_user_paths, load_task
from taskpref.schemas.keys import (
    SessionKeys,
    alive_key,
    channel_key,
    decoder_for,
    parse_channel_key,
    rpc_key,
)
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    AnswerOption,
    DemoEnded,
    DemoStarted,
    ErrorReported,
    Message,
    ModelUpdated,
    NoQuestion,
    QuestionAsked,
    QuestionExpired,
    SessionEnded,
    TurnEnded,
    encode,
    now_ns,
)
from taskpref.schemas.questions import question_fields, read_question
from taskpref.services.capture import main as capture_main
from taskpref.services.capture.service import (
    CaptureConfig,
    CaptureService,
    Signal,
    TerminalActions,
    VirtualActions,
    demonstrations,
)
from taskpref.services.core.exact_engine import ExactEngine
from taskpref.services.core.learner import Learner
from taskpref.services.core.questions import DONT_KNOW, Kind, Question, question_pool
from taskpref.services.core.wording import (
    APOLOGY_LINE,
    EXPECTED_LINES,
    NO_QUESTION_LINES,
    SURPRISED_LINES,
    answer_options,
    word_question,
)
from taskpref.services.dialogue import speech
from taskpref.services.dialogue.answerers import (
    Answer,
    LineReader,
    Prompt,
    TerminalAnswerer,
    VirtualTeacher,
    parse_choice,
    seed_streams,
)
from taskpref.services.dialogue.service import (
    DialogueConfig,
    DialogueService,
)
from taskpref.services.dialogue.voice import AtOnce
from taskpref.services.kit.bus import MemoryBus, MessageWriter
from taskpref.services.kit.liveliness import wait_for_peers
from taskpref.services.kit.worker import Inbox
from taskpref.services.sim import experiment
from taskpref.services.sim.experiment import TeacherConfig, ground_truth
from taskpref.services.sim.teachers import DeterministicTeacher

ROBOT = "r1"
SESSION = "s1"
KEYS = SessionKeys(ROBOT, SESSION)


# -- fixtures and helpers ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def teacher(task, user):
    return VirtualTeacher(task, user, seed=0)


class RecordingSpeaker:
    def __init__(self):
        self.said: list[str] = []
        self.names: list[str] = []

    def say(self, text: str, name: str) -> bool:
        self.said.append(text)
        self.names.append(name)
        return False

    def close(self) -> None:
        pass


def decoded(bus: MemoryBus, channel: str, session: str = "*") -> list[Message]:
    return [
        decoder_for(channel).decode(p)
        for _, p in bus.messages(channel_key(ROBOT, session, channel))
    ]


def attach(bus: MemoryBus, service) -> Inbox:
    inbox = Inbox()
    for key_expr in service.subscriptions():
        bus.subscribe(key_expr, inbox.put)
    return inbox


def settle(*parts: tuple[Inbox, object], rounds: int = 10_000) -> None:
    """Drain every inbox until none has anything left (what the workers would do)."""
    for _ in range(rounds):
        if sum(inbox.drain(service) for inbox, service in parts) == 0:
            return
    raise AssertionError("the services never went quiet")


def asked_message(task, q: Question, qid: str, *, expected=None, session=SESSION, demo=0,
                  step=0) -> QuestionAsked:
    return QuestionAsked(
        session=session, seq=0, stamp_ns=now_ns(), question_id=qid, demo=demo, step=step,
        text=word_question(task, q),
        options=[AnswerOption(answer=a, text=t) for a, t in answer_options(task, q)],
        **question_fields(task, q), expected=expected,
    )


def model_fields(task, learner: Learner) -> dict:
    m = learner.model
    return dict(
        actions=list(task.ids), start_alpha=m.start.tolist(),
        transition_alpha=m.transitions.tolist(), start_mean=m.start_mean.tolist(),
        transition_mean=m.transition_mean.tolist(), start_entropy=0.0,
        row_entropy=[0.0] * task.k, total_entropy=0.0, questions_asked=learner.questions_asked,
    )


class FakeLearner:
    """The learner service's publications, from the real core Learner; asks when `ask` says."""

    def __init__(self, bus: MemoryBus, task, *, ask=lambda demo, step: True, review: int = 0):
        self.task = task
        self.ask = ask
        self.review = review  # questions asked in each question phase
        self.learner = Learner(task, ExactEngine(task.memberships), strategy="A",
                               rng=np.random.default_rng(1))
        self.writer = MessageWriter(bus)
        self.questions: dict[str, Question] = {}
        self.replies = []
        self.actions: list[str] = []
        self.turn = (0, 0)
        self.phase: tuple[int, int, int] | None = None  # demo, step, questions asked
        self.events: list[tuple] = []  # ("phase", demo, step) per turn of a phase

    def subscriptions(self):
        return [KEYS.demo, KEYS.action, KEYS.answer]

    def end_turn(self, outcome, **fields):
        d, s = self.turn
        if self.phase is not None:
            fields["phase"] = "review"
        self.writer.send(KEYS.question, TurnEnded, SESSION, demo=d, step=s, outcome=outcome,
                         **fields)

    def phase_turn(self):
        """The next turn of the question phase: a question, or the end of the phase."""
        d, s, asked = self.phase
        self.turn = (d, s)
        self.events.append(("phase", d, s))
        if asked < self.review:
            self.phase = (d, s + 1, asked + 1)
            self.send_question(self.learner.review().question, d, s, phase="review")
            return
        self.writer.send(KEYS.question, NoQuestion, SESSION, demo=d, step=s, reason="enough",
                         phase="review")
        self.end_turn("no_question")
        self.phase = None
        self.learner.begin_demonstration()

    def send_question(self, q, d, s, **extra):
        qid = f"q{len(self.questions)}"
        self.questions[qid] = q
        e = self.learner.engine.evaluate(self.learner.model.row(q.row).copy(),
                                         [q.row_query()], fit=False, information=False)
        expected = e[0].answers[int(np.argmax(e[0].probability))]
        msg = asked_message(self.task, q, qid, expected=expected, demo=d, step=s)
        fields = {f: getattr(msg, f) for f in msg.__struct_fields__
                  if f not in ("session", "seq", "stamp_ns", "publisher", "epoch", "order")}
        self.writer.send(KEYS.question, QuestionAsked, SESSION, **(fields | extra))

    def tick(self, now_s):
        pass

    def on_message(self, key, payload):
        channel = parse_channel_key(key)[2]
        m = decoder_for(channel).decode(payload)
        match m:
            case DemoStarted():
                self.learner.begin_demonstration()
            case DemoEnded(demo=d, actions=n):
                self.phase = (d, n, 0)
                self.phase_turn()
            case ActionObserved(demo=d, step=s, action=a):
                self.actions.append(a)
                self.turn = (d, s)
                turn = self.learner.observe(self.task.index(a))
                self.writer.send(KEYS.model, ModelUpdated, SESSION, cause="action", demo=d,
                                 step=s, **model_fields(self.task, self.learner))
                q = turn.question
                if q is None or not self.ask(d, s):
                    reason = "end" if q is None else "threshold"
                    line = None if q is None else NO_QUESTION_LINES[0]
                    self.writer.send(KEYS.question, NoQuestion, SESSION, demo=d, step=s,
                                     reason=reason, line=line)
                    self.end_turn("no_question")
                    return
                self.send_question(q, d, s)
            case AnswerGiven(question_id=qid, answer=answer):
                reply = self.learner.answer(self.questions[qid], answer)
                self.replies.append((qid, reply))
                if answer == DONT_KNOW:
                    self.end_turn("dont_know", question_id=qid, answer=answer)
                else:
                    self.writer.send(KEYS.model, ModelUpdated, SESSION, cause="answer",
                                     demo=0, step=0, question_id=qid, answer=answer,
                                     **model_fields(self.task, self.learner))
                    self.end_turn("answered", question_id=qid, answer=answer,
                                  expected=reply.expected)
                if self.phase is not None:
                    self.phase_turn()


def dialogue_for(task, user, bus, *, answerer=None, speaker=None, **config):
    cfg = DialogueConfig(robot=ROBOT, task=task, user=user, **config)
    answerer = answerer or VirtualTeacher(task, user, cfg.seed, cfg.teacher)
    service = DialogueService(cfg, bus, answerer, AtOnce(speaker or RecordingSpeaker()))
    return service, attach(bus, service)


def publish(bus: MemoryBus, key: str, message: Message) -> None:
    bus.publish(key, encode(message))


def a_question(task) -> Question:
    return question_pool(task, task.index("bread"), task.index("butter"))[0]


# -- random streams and the virtual teacher ----------------------------------------------------


def test_seed_streams_are_the_experiments_first_user_streams():
    ours, theirs = seed_streams(7), experiment._streams(7, 0)
    assert ours.truth.generate_state(4).tolist() == theirs["truth"].generate_state(4).tolist()
    assert ours.demos.generate_state(4).tolist() == theirs["demos"].generate_state(4).tolist()
    teacher_ss = theirs["sessions"].spawn(3)[1]
    assert ours.teacher.generate_state(4).tolist() == teacher_ss.generate_state(4).tolist()


def test_virtual_teacher_answers_as_the_deterministic_teacher_on_the_same_truth(task, user):
    teacher = VirtualTeacher(task, user, seed=3)
    truth = ground_truth(task, user, 200, np.random.default_rng(seed_streams(3).truth))
    expert = DeterministicTeacher(truth, task.memberships)
    np.testing.assert_array_equal(teacher.truth.transitions, truth.transitions)
    pool = question_pool(task, None, task.index("bread")) + question_pool(
        task, task.index("bread"), task.index("butter"))
    assert [teacher.answer(q) for q in pool] == [expert.answer(q) for q in pool]


def test_demonstrations_are_a_pure_function_of_the_seed(task, user):
    first = demonstrations(task, user, 5, 4)
    assert first == demonstrations(task, user, 5, 4)
    assert all(d[-1] == task.end_index for d in first)
    rng = np.random.default_rng(seed_streams(5).demos)
    assert first == [user.demonstrate(task, rng) for _ in range(4)]


# -- dialogue ---------------------------------------------------------------------------------


def test_dialogue_speaks_the_question_answers_it_and_says_the_expected_line(task, user, teacher):
    bus = MemoryBus()
    speaker = RecordingSpeaker()
    dialogue, inbox = dialogue_for(task, user, bus, speaker=speaker)
    q = a_question(task)
    truth_answer = teacher.answer(q)
    publish(bus, KEYS.question, asked_message(task, q, "q1", expected=truth_answer))
    inbox.drain(dialogue)

    [asked] = decoded(bus, "speech")
    assert (asked.role, asked.text, asked.question_id) == ("question", word_question(task, q), "q1")
    assert speaker.said == [word_question(task, q)]
    [given] = decoded(bus, "answer")
    assert (given.question_id, given.answer, given.source) == ("q1", truth_answer, "virtual")

    publish(bus, KEYS.question, TurnEnded(session=SESSION, seq=1, stamp_ns=1, demo=0, step=1,
                                          outcome="answered", question_id="q1",
                                          answer=truth_answer, expected=True))
    inbox.drain(dialogue)
    feedback = decoded(bus, "speech")[1]
    assert feedback.role == "feedback" and feedback.question_id == "q1"
    assert feedback.text in EXPECTED_LINES
    assert speaker.said[-1] == feedback.text


def test_dialogue_says_a_surprised_line_when_the_answer_was_not_expected(task, user, teacher):
    bus = MemoryBus()
    dialogue, inbox = dialogue_for(task, user, bus)
    q = a_question(task)
    other = next(a for a in q.answers if a not in (teacher.answer(q), DONT_KNOW))
    publish(bus, KEYS.question, asked_message(task, q, "q1", expected=other))
    inbox.drain(dialogue)
    [given] = decoded(bus, "answer")
    publish(bus, KEYS.question, TurnEnded(session=SESSION, seq=1, stamp_ns=1, demo=0, step=1,
                                          outcome="answered", question_id="q1",
                                          answer=given.answer, expected=False))
    inbox.drain(dialogue)
    assert decoded(bus, "speech")[-1].text in SURPRISED_LINES


def test_dont_know_gets_the_apology_at_once(task, user):
    bus = MemoryBus()
    dialogue, inbox = dialogue_for(
        task, user, bus, teacher=TeacherConfig("noisy", dont_know_rate=1.0))
    publish(bus, KEYS.question, asked_message(task, a_question(task), "q1", expected="first"))
    inbox.drain(dialogue)
    assert [a.answer for a in decoded(bus, "answer")] == [DONT_KNOW]
    said = decoded(bus, "speech")
    assert [(u.role, u.text) for u in said][1:] == [("feedback", APOLOGY_LINE)]


def test_no_question_line_is_spoken_and_a_silent_one_is_not(task, user):
    bus = MemoryBus()
    dialogue, inbox = dialogue_for(task, user, bus)
    for step, line in ((0, NO_QUESTION_LINES[1]), (1, None)):
        publish(bus, KEYS.question, NoQuestion(session=SESSION, seq=step, stamp_ns=1, demo=0,
                                               step=step, reason="threshold", line=line))
    inbox.drain(dialogue)
    assert [(u.role, u.text) for u in decoded(bus, "speech")] == [
        ("no_question", NO_QUESTION_LINES[1])]
    assert decoded(bus, "answer") == []


def _bad_inputs(task):
    q = a_question(task)
    good = asked_message(task, q, "q9")
    return {
        "not json": (KEYS.question, b"\xff{garbage"),
        "wrong type on the key": (KEYS.question, encode(AnswerGiven(
            session=SESSION, seq=0, stamp_ns=1, question_id="q1", answer="yes"))),
        "action not in the task": (KEYS.question, encode(msgspec.structs.replace(
            good, choices=["bread", "pickles"]))),
        "one choice": (KEYS.question, encode(msgspec.structs.replace(good, choices=["ham"]))),
        "adverb not in the task": (KEYS.question, encode(asked_message(
            task, Question(Kind.FFQ, pre=0, post=1, adverb="rarely"), "q9"))),
        "option the kind does not take": (KEYS.question, encode(msgspec.structs.replace(
            good, options=[AnswerOption(answer="first", text="Butter")]))),
        "session differs from the key": (KEYS.question, encode(msgspec.structs.replace(
            good, session="s2"))),
        "garbage turn end": (KEYS.question, b'{"type": "turn_ended"}'),
    }


@pytest.mark.parametrize("case", list(_bad_inputs(load_task(default_task_path()))))
def test_each_bad_input_is_one_error_and_the_dialogue_goes_on(task, user, case, caplog):
    bus = MemoryBus()
    dialogue, inbox = dialogue_for(task, user, bus)
    key, payload = _bad_inputs(task)[case]
    bus.publish(key, payload)
    with caplog.at_level("WARNING"):
        inbox.drain(dialogue)
    [error] = decoded(bus, "error")
    assert isinstance(error, ErrorReported)
    assert (error.service, error.key) == ("dialogue", key) and error.reason
    assert len([r for r in caplog.records if r.levelname == "WARNING"]) == 1
    assert decoded(bus, "answer") == [] and decoded(bus, "speech") == []
    publish(bus, KEYS.question, asked_message(task, a_question(task), "q1"))  # goes on
    inbox.drain(dialogue)
    assert [a.question_id for a in decoded(bus, "answer")] == ["q1"]


def test_a_repeated_question_is_answered_once(task, user):
    bus = MemoryBus()
    dialogue, inbox = dialogue_for(task, user, bus)
    message = asked_message(task, a_question(task), "q1")
    for _ in range(2):
        publish(bus, KEYS.question, message)
        inbox.drain(dialogue)
    assert len(decoded(bus, "answer")) == 1 and len(decoded(bus, "speech")) == 1


def test_an_answer_the_question_does_not_offer_is_one_error_and_not_sent(task, user):
    bus = MemoryBus()
    dialogue, inbox = dialogue_for(
        task, user, bus, teacher=TeacherConfig("noisy", dont_know_rate=1.0))
    q = a_question(task)
    message = asked_message(task, q, "q1")
    offered = [o for o in message.options if o.answer != DONT_KNOW]
    publish(bus, KEYS.question, msgspec.structs.replace(message, options=offered))
    inbox.drain(dialogue)
    [error] = decoded(bus, "error")
    assert error.key == KEYS.question and "'dont_know' is not among them" in error.reason
    assert decoded(bus, "answer") == []


def test_question_with_unknown_action_names_it(task):
    msg = msgspec.structs.replace(asked_message(task, a_question(task), "q1"),
                                  choices=["bread", "pickles"])
    with pytest.raises(ValueError, match="pickles"):
        read_question(task, msg)


def test_a_question_read_from_its_message_is_the_question_asked(task):
    pools = [question_pool(task, None, 0), question_pool(task, 0, 1)]
    for q in (q for pool in pools for q in pool):
        assert read_question(task, asked_message(task, q, "q")) == q


class ScriptedLines:
    """A LineReader whose lines the test types when it wants."""

    def __init__(self):
        self.pending: list[str] = []
        self.eof = False

    def get(self):
        return self.pending.pop(0) if self.pending else None


def test_terminal_answer_to_an_expired_question_is_not_sent(task):
    bus = MemoryBus()
    lines, out = ScriptedLines(), io.StringIO()
    cfg = DialogueConfig(robot=ROBOT, task=task, answerer="terminal")
    dialogue = DialogueService(cfg, bus, TerminalAnswerer(lines, out),
                               AtOnce(RecordingSpeaker()))
    inbox = attach(bus, dialogue)
    q = a_question(task)
    publish(bus, KEYS.question, asked_message(task, q, "q1"))
    inbox.drain(dialogue)
    dialogue.tick(0.0)
    assert decoded(bus, "answer") == []  # the person has not typed yet
    publish(bus, KEYS.question, QuestionExpired(session=SESSION, seq=1, stamp_ns=1,
                                                question_id="q1", reason="timeout"))
    inbox.drain(dialogue)
    lines.pending.append("2")  # typed too late
    dialogue.tick(0.1)
    assert decoded(bus, "answer") == []
    assert "withdrawn" in out.getvalue()

    publish(bus, KEYS.question, asked_message(task, q, "q2"))
    inbox.drain(dialogue)
    lines.pending.append("2")
    dialogue.tick(0.2)
    [given] = decoded(bus, "answer")
    assert (given.question_id, given.answer, given.source) == ("q2", q.answers[1], "terminal")


def test_terminal_answerer_reads_numbered_choices_from_a_stream(task):
    q = a_question(task)
    options = tuple(answer_options(task, q))
    reader = LineReader(io.StringIO("maybe\n9\n\n2\n")).start()
    assert reader.wait_eof(2.0)
    out = io.StringIO()
    answerer = TerminalAnswerer(reader, out)
    answerer.ask(Prompt(SESSION, "q1", word_question(task, q), options, q))
    assert answerer.poll() == [Answer(SESSION, "q1", options[1][0])]
    shown = out.getvalue()
    assert word_question(task, q) in shown
    assert all(f"{n}. {label}" in shown for n, (_, label) in enumerate(options, 1))
    assert shown.count(f"please type a number from 1 to {len(options)}") == 2
    assert parse_choice("I don't know", options) == DONT_KNOW
    assert parse_choice("0", options) is None


# -- speech -----------------------------------------------------------------------------------


def _forbid_spawning(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("spawned")
    monkeypatch.setattr(speech.subprocess, "run", boom)
    monkeypatch.setattr(speech.subprocess, "Popen", boom)


def test_speech_off_spawns_nothing(task, user, monkeypatch):
    _forbid_spawning(monkeypatch)
    with speech.make_speaker(speech.SpeechConfig("none")) as speaker:
        assert isinstance(speaker, speech.SilentSpeaker)
        bus = MemoryBus()
        dialogue, inbox = dialogue_for(task, user, bus, speaker=speaker,
                                       speech=speech.SpeechConfig("none"))
        publish(bus, KEYS.question, asked_message(task, a_question(task), "q1"))
        inbox.drain(dialogue)
    assert [u.spoken for u in decoded(bus, "speech")] == [False]


def test_speech_as_text_prints_the_line(monkeypatch):
    _forbid_spawning(monkeypatch)
    out = io.StringIO()
    with speech.make_speaker(speech.SpeechConfig("text"), out=out) as speaker:
        assert isinstance(speaker, speech.TextSpeaker)
        assert speaker.say("Okay!", "s-0001-info") is False
    assert out.getvalue() == "robot: Okay!\n"


@pytest.mark.parametrize("options, words", [
    ({"engine": "loud"}, "--speech loud: must be one of espeak, text, none"),
    ({"voice": " "}, "--voice must not be empty"),
    ({"rate": 79}, "--rate 79: must be 80..450 words per minute"),
    ({"pitch": 100}, "--pitch 100: must be 0..99"),
    ({"engine": "none", "out_dir": Path("wav")}, "--speech-out wav: needs --speech espeak"),
])
def test_speech_options_out_of_range_are_refused(options, words):
    with pytest.raises(ValueError) as refused:
        speech.SpeechConfig(**options)
    assert str(refused.value) == words


def test_without_espeak_speech_espeak_is_refused_at_start(monkeypatch):
    monkeypatch.setattr(speech.shutil, "which", lambda name: None)
    with pytest.raises(ValueError, match="--speech espeak: espeak-ng is not installed"):
        speech.check_speech(speech.SpeechConfig("espeak"))


def test_each_line_gets_a_name_of_its_session_and_role(task, user):
    bus = MemoryBus()
    speaker = RecordingSpeaker()
    dialogue, inbox = dialogue_for(task, user, bus, speaker=speaker)
    publish(bus, KEYS.question, asked_message(task, a_question(task), "q1"))
    inbox.drain(dialogue)
    assert speaker.names == [f"{SESSION}-0001-question"]


# -- capture ----------------------------------------------------------------------------------


def capture_for(task, user, bus, *, clock=lambda: 0.0, **config):
    cfg = CaptureConfig(robot=ROBOT, session=SESSION, task=task, user=user, **config)
    service = CaptureService(cfg, bus, clock=clock)
    return service, attach(bus, service)


def actions_of(bus) -> list[ActionObserved]:
    return decoded(bus, "action")


def test_capture_waits_for_the_learners_turn_between_actions(task, user):
    bus = MemoryBus()
    capture, cap_inbox = capture_for(task, user, bus)
    learner = FakeLearner(bus, task)
    learner_inbox = attach(bus, learner)
    expected = demonstrations(task, user, 0, 3)

    capture.start()
    assert [type(m) for m in decoded(bus, "demo")] == [DemoStarted]
    assert [a.action for a in actions_of(bus)] == [task.ids[expected[0][0]]]
    learner_inbox.drain(learner)  # ModelUpdated + QuestionAsked
    cap_inbox.drain(capture)
    assert len(actions_of(bus)) == 1 and capture.waiting  # the question is not answered yet
    [asked] = [m for m in decoded(bus, "question") if isinstance(m, QuestionAsked)]

    publish(bus, KEYS.answer, AnswerGiven(session=SESSION, seq=0, stamp_ns=1,
                                          question_id=asked.question_id, answer="yes"
                                          if asked.kind.endswith("FQ") else "either"))
    cap_inbox.drain(capture)
    assert len(actions_of(bus)) == 1  # an answer is not the end of the turn: TurnEnded is
    learner_inbox.drain(learner)
    cap_inbox.drain(capture)
    assert [a.action for a in actions_of(bus)] == [task.ids[i] for i in expected[0][:2]]


def test_capture_dialogue_and_learner_play_the_demonstrations_in_order(task, user):
    bus = MemoryBus()
    capture, cap_inbox = capture_for(task, user, bus, demonstrations=3, seed=2)
    dialogue, dia_inbox = dialogue_for(task, user, bus, seed=2)
    learner = FakeLearner(bus, task, ask=lambda demo, step: step % 2 == 0)
    parts = [(cap_inbox, capture), (attach(bus, learner), learner), (dia_inbox, dialogue)]

    capture.start()
    settle(*parts)

    demos = demonstrations(task, user, 2, 3)
    assert capture.finished and not capture.failed
    assert [(a.demo, a.step, a.action) for a in actions_of(bus)] == [
        (d, s, task.ids[a]) for d, demo in enumerate(demos) for s, a in enumerate(demo)]
    assert learner.actions == [task.ids[a] for demo in demos for a in demo]
    *demo_messages, end = decoded(bus, "demo")
    assert [(type(m).__name__, m.demo) for m in demo_messages] == [
        (t, d) for d in range(3) for t in ("DemoStarted", "DemoEnded")]
    assert isinstance(end, SessionEnded) and end.demos == 3
    assert [m.actions for m in decoded(bus, "demo") if isinstance(m, DemoEnded)] == [
        len(d) for d in demos]
    asked = [m for m in decoded(bus, "question") if isinstance(m, QuestionAsked)]
    assert asked and len(learner.replies) == len(asked) == len(decoded(bus, "answer"))
    feedback = [u for u in decoded(bus, "speech") if u.role == "feedback"]
    for (qid, reply), line in zip(learner.replies, feedback, strict=True):
        assert line.question_id == qid
        assert line.text in (EXPECTED_LINES if reply.expected else SURPRISED_LINES)
    assert decoded(bus, "error") == []


def test_the_capture_waits_for_the_question_phase_before_the_next_demonstration(task, user):
    bus = MemoryBus()
    capture, cap_inbox = capture_for(task, user, bus, demonstrations=2, seed=2)
    dialogue, dia_inbox = dialogue_for(task, user, bus, seed=2)
    learner = FakeLearner(bus, task, ask=lambda demo, step: False, review=2)
    parts = [(cap_inbox, capture), (attach(bus, learner), learner), (dia_inbox, dialogue)]
    order: list[tuple] = []
    bus.subscribe(KEYS.demo, lambda key, payload: order.append(
        (type(m := decoder_for("demo").decode(payload)).__name__,
         m.demos if isinstance(m, SessionEnded) else m.demo)))
    bus.subscribe(KEYS.question, lambda key, payload: order.append(
        ("phase", m.demo, m.step, m.outcome) if isinstance(
            m := decoder_for("question").decode(payload), TurnEnded) and m.phase == "review"
        else ()))

    capture.start()
    settle(*parts)

    demos = demonstrations(task, user, 2, 2)
    assert capture.finished and not capture.failed
    phase = lambda d: [("phase", d, len(demos[d]) + n, o) for n, o in  # noqa: E731
                       enumerate(("answered", "answered", "no_question"))]
    assert [e for e in order if e] == [("DemoStarted", 0), ("DemoEnded", 0), *phase(0),
                                       ("DemoStarted", 1), ("DemoEnded", 1), *phase(1),
                                       ("SessionEnded", 2)]
    asked = [m for m in decoded(bus, "question") if isinstance(m, QuestionAsked)]
    assert [m.phase for m in asked] == ["review"] * 4 and len(decoded(bus, "answer")) == 4


def test_capture_turn_ends_on_its_turn_end_and_nothing_else(task, user):
    bus = MemoryBus()
    capture, inbox = capture_for(task, user, bus)
    capture.start()

    def step_published():
        return len(actions_of(bus))

    def turn_end(seq, step, outcome, **fields):
        return TurnEnded(session=SESSION, seq=seq, stamp_ns=1, demo=0, step=step,
                         outcome=outcome, **fields)

    publish(bus, KEYS.question, NoQuestion(session=SESSION, seq=0, stamp_ns=1, demo=0, step=0,
                                           reason="passive"))
    publish(bus, KEYS.question, turn_end(1, 1, "no_question"))  # another step's turn
    inbox.drain(capture)
    assert step_published() == 1
    publish(bus, KEYS.question, turn_end(2, 0, "no_question"))
    inbox.drain(capture)
    assert step_published() == 2
    q = a_question(task)
    publish(bus, KEYS.question, asked_message(task, q, "q5", step=1))
    publish(bus, KEYS.question, QuestionExpired(session=SESSION, seq=3, stamp_ns=1,
                                                question_id="q5", reason="timeout"))
    inbox.drain(capture)
    assert step_published() == 2  # only the turn's end ends it
    publish(bus, KEYS.question, turn_end(4, 1, "expired", question_id="q5", reason="timeout"))
    inbox.drain(capture)
    assert step_published() == 3
    publish(bus, KEYS.question, asked_message(task, q, "q6", step=2))
    publish(bus, KEYS.error, ErrorReported(session=SESSION, seq=0, stamp_ns=1, service="learner",
                                           key=KEYS.answer, reason="not folded in",
                                           code="not_folded_in"))  # errors end nothing
    inbox.drain(capture)
    assert step_published() == 3
    publish(bus, KEYS.question, turn_end(5, 2, "refused", question_id="q6", answer="yes"))
    inbox.drain(capture)
    assert step_published() == 4


def test_with_the_real_learner_service(task, user):
    service = pytest.importorskip("taskpref.services.learner.service")
    bus = MemoryBus()
    learner = service.LearnerService(bus, task, service.LearnerConfig(robot=ROBOT, strategy="A"))
    learner_inbox = Inbox()
    for key_expr in learner.subscriptions:
        bus.subscribe(key_expr, learner_inbox.put)
    capture, cap_inbox = capture_for(task, user, bus, demonstrations=2, seed=1)
    dialogue, dia_inbox = dialogue_for(task, user, bus, seed=1,
                                       teacher=TeacherConfig("noisy", dont_know_rate=0.3))
    capture.start()
    settle((cap_inbox, capture), (learner_inbox, learner), (dia_inbox, dialogue))

    assert capture.finished and decoded(bus, "error") == []
    assert [a.action for a in actions_of(bus)] == [
        task.ids[a] for d in demonstrations(task, user, 1, 2) for a in d]
    answers = decoded(bus, "answer")
    asked = [m for m in decoded(bus, "question") if isinstance(m, QuestionAsked)]
    assert len(answers) == len(asked) > 0
    feedback = [u.text for u in decoded(bus, "speech") if u.role == "feedback"]
    assert len(feedback) == len(answers)
    assert feedback.count(APOLOGY_LINE) == sum(a.answer == DONT_KNOW for a in answers)


def test_capture_reports_a_learner_that_never_takes_its_turn(task, user):
    bus = MemoryBus()
    now = [100.0]
    capture, inbox = capture_for(task, user, bus, clock=lambda: now[0], turn_timeout_s=30.0)
    capture.start()
    capture.tick(129.0)
    assert decoded(bus, "error") == [] and not capture.done
    capture.tick(130.5)
    [error] = decoded(bus, "error")
    assert (error.service, error.key) == ("capture", KEYS.action)
    assert "30 s" in error.reason
    assert capture.done and capture.failed and not capture.finished
    capture.tick(200.0)
    assert len(decoded(bus, "error")) == 1 and len(actions_of(bus)) == 1


def test_capture_without_waiting_publishes_everything_at_once(task, user):
    bus = MemoryBus()
    capture, _ = capture_for(task, user, bus, wait_for_learner=False, demonstrations=2)
    capture.start()
    assert capture.finished
    assert [a.action for a in actions_of(bus)] == [
        task.ids[a] for d in demonstrations(task, user, 0, 2) for a in d]


def test_capture_bad_input_is_one_error(task, user):
    bus = MemoryBus()
    capture, inbox = capture_for(task, user, bus)
    capture.start()
    bus.publish(KEYS.question, b"not json")
    bus.publish(KEYS.question, b"[" * 100_000 + b"]" * 100_000)
    bus.publish(KEYS.question, encode(NoQuestion(session="s2", seq=0, stamp_ns=1, demo=0,
                                                 step=0, reason="passive")))  # wrong session
    inbox.drain(capture)
    errors = decoded(bus, "error")
    assert [e.key for e in errors] == [KEYS.question] * 3
    assert [e.code for e in errors] == ["malformed", "malformed", "session_mismatch"]
    assert capture.waiting and len(actions_of(bus)) == 1


def test_terminal_capture_reads_actions_end_and_quit(task):
    reader = LineReader(io.StringIO("bread\n2\nnonsense\nend\nend\nmayo\nquit\nham\n")).start()
    assert reader.wait_eof(2.0)
    out = io.StringIO()
    bus = MemoryBus()
    cfg = CaptureConfig(robot=ROBOT, session=SESSION, task=task, source="terminal",
                        wait_for_learner=False, demonstrations=5)
    capture = CaptureService(cfg, bus, TerminalActions(task, reader, out))
    capture.start()
    assert capture.finished and capture.demo == 2
    assert [(a.demo, a.action) for a in actions_of(bus)] == [
        (0, "bread"), (0, "butter"), (0, "serve"), (1, "mayo")]
    assert [(type(m).__name__, getattr(m, "demo", None), getattr(m, "actions", None))
            for m in decoded(bus, "demo")] == [
        ("DemoStarted", 0, None), ("DemoEnded", 0, 3), ("DemoStarted", 1, None),
        ("DemoEnded", 1, 1), ("SessionEnded", None, None)]
    shown = out.getvalue()
    assert "1. Bread (bread)" in shown and "'nonsense' is not an action" in shown
    assert "nothing demonstrated yet" in shown  # the second "end" of a row


def test_terminal_capture_waits_for_lines(task):
    lines = ScriptedLines()
    source = TerminalActions(task, lines, io.StringIO())
    assert source.next() is None
    lines.pending += ["serve"]
    assert source.next() == task.end_index and source.next() is Signal.END
    lines.eof = True
    assert source.next() is Signal.QUIT


def test_virtual_actions_end_each_demonstration_then_quit():
    source = VirtualActions([[0, 2], [1]])
    assert [source.next() for _ in range(7)] == [
        0, 2, Signal.END, 1, Signal.END, Signal.QUIT, Signal.QUIT]


# -- configuration and start-up -----------------------------------------------------------------


def test_configs_are_validated_once(task, user):
    with pytest.raises(ValueError, match="virtual user"):
        DialogueConfig(robot=ROBOT, task=task)
    with pytest.raises(ValueError, match="answerer"):
        DialogueConfig(robot=ROBOT, task=task, user=user, answerer="gui")
    with pytest.raises(ValueError, match="slip_rate"):
        DialogueConfig(robot=ROBOT, task=task, user=user,
                       teacher=TeacherConfig("noisy", slip_rate=1.5))
    with pytest.raises(ValueError, match="session"):
        CaptureConfig(robot=ROBOT, session="a/b", task=task, user=user)
    with pytest.raises(ValueError, match="demonstrations"):
        CaptureConfig(robot=ROBOT, session=SESSION, task=task, user=user, demonstrations=0)
    assert "classic" in CaptureConfig(robot=ROBOT, session=SESSION, task=task,
                                      user=user).describe()


def test_dialogue_answers_the_status_query(task, user):
    bus = MemoryBus()
    dialogue, _ = dialogue_for(task, user, bus)
    bus.serve(rpc_key(ROBOT, "status"), dialogue.status)
    [(_, reply)] = bus.query(rpc_key(ROBOT, "status"))
    status = msgspec.json.decode(reply)
    assert (status["service"], status["answerer"], status["open_questions"]) == (
        "dialogue", "virtual", 0)


def test_wait_for_peers_waits_for_every_token_and_hears_the_stop():
    class CountingBus(MemoryBus):  # each slice of the wait noted
        def __init__(self):
            super().__init__()
            self.calls = []

        def wait_for_liveliness(self, keys, timeout_s=10.0):
            self.calls.append(timeout_s)
            super().wait_for_liveliness(keys, timeout_s)

    bus = CountingBus()
    keys = [alive_key(ROBOT, "learner"), alive_key(ROBOT, "dialogue")]
    stop = threading.Event()
    bus.alive(keys[1])
    why = wait_for_peers(bus, keys, stop, 0.2, slice_s=0.05)
    assert why == f"no liveliness token after 0.2 s on: {keys[0]}"
    assert len(bus.calls) >= 2 and all(t <= 0.2 for t in bus.calls)
    stop.set()
    bus.calls.clear()
    assert wait_for_peers(bus, keys, stop, 60.0) is not None and len(bus.calls) == 1
    bus.alive(keys[0])
    assert wait_for_peers(bus, keys, threading.Event(), 1.0) is None
    assert wait_for_peers(bus, [], stop, 1.0) is None
    # a token that comes while it waits, from another thread, ends the wait at once
    bus.withdraw(keys[0])
    threading.Timer(0.1, bus.alive, [keys[0]]).start()
    assert wait_for_peers(bus, keys, threading.Event(), 5.0, slice_s=5.0) is None


def test_mains_build_their_configs_from_arguments(task, user):
    import argparse

    from taskpref.services.dialogue import main as dialogue_main

    args = argparse.Namespace(
        task=default_task_path(), answerer="virtual", user=default_user_paths()[0], seed=4,
        teacher="noisy", slip_rate=0.1, dont_know_rate=0.0, truth_demos=50, speech="none",
        voice="en", rate=175, pitch=50, speech_out=None, audio_player=None,
    )
    config = dialogue_main.config_from_args(args, ROBOT)
    assert (config.user.name, config.teacher.kind, config.truth_demonstrations) == (
        "classic", "noisy", 50)
    args = argparse.Namespace(
        session="s7", task=default_task_path(), source="virtual", user=default_user_paths()[0],
        seed=1, demos=2, wait_for_learner=True, turn_timeout=5.0,
    )
    config = capture_main.config_from_args(args, ROBOT)
    assert (config.session, config.demonstrations, config.turn_timeout_s) == ("s7", 2, 5.0)
    args.turn_timeout = -1.0
    with pytest.raises(ValueError, match="turn_timeout_s"):
        capture_main.config_from_args(args, ROBOT)


def test_a_starting_dialogue_asks_what_is_pending_and_not_the_learners_history(task, user):
    bus = MemoryBus()
    q = a_question(task)
    t0 = now_ns()
    old = msgspec.structs.replace(asked_message(task, q, "q1"), stamp_ns=t0 - 2_000_000_000)
    pending = msgspec.structs.replace(asked_message(task, q, "q2"), stamp_ns=t0 - 1_000_000_000)
    status = {"service": "learner", "now_ns": t0,
              "pending_questions": [{"session": SESSION, "question_id": "q2", "age_s": 1.0}]}
    where = {"session": SESSION, "pending": "q2", "question": msgspec.to_builtins(pending)}
    bus.serve(rpc_key(ROBOT, "status"), lambda *_: msgspec.json.encode(status))
    bus.serve(rpc_key(ROBOT, "session"), lambda *_: msgspec.json.encode(where))
    dialogue, inbox = dialogue_for(task, user, bus)
    dialogue.start()
    assert [a.question_id for a in decoded(bus, "answer")] == ["q2"]
    where["streams"] = {"answer": {"dialogue": {"epoch": dialogue.writer.epoch, "seq": 0}}}
    # What a new subscriber may be handed from the learner's cache: q1 (long over) and q2.
    for m in (old, pending):
        publish(bus, KEYS.question, m)
    inbox.drain(dialogue)
    assert [a.question_id for a in decoded(bus, "answer")] == ["q2"]
    assert [u.question_id for u in decoded(bus, "speech")] == ["q2"]
    fresh = msgspec.structs.replace(asked_message(task, q, "q3"), stamp_ns=t0 + 1)
    publish(bus, KEYS.question, fresh)
    inbox.drain(dialogue)
    assert [a.question_id for a in decoded(bus, "answer")] == ["q2", "q3"]
    # And the lines of NoQuestions of then are not said again; one of now is.
    for stamp, line in ((t0 - 500_000_000, "said before"), (t0 + 2, "said now")):
        publish(bus, KEYS.question, NoQuestion(session=SESSION, seq=0, stamp_ns=stamp, demo=0,
                                               step=3, reason="threshold", line=line))
    inbox.drain(dialogue)
    assert [u.text for u in decoded(bus, "speech") if u.role == "no_question"] == ["said now"]
    assert dialogue.counts["history"] == 2  # q1 and the old line
