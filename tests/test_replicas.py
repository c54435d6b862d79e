"""Learners that share no storage take over each other's sessions from the replicas they
tell each other (services/learner/replicas.py): logic tests on the in-memory bus, two
LearnerServices with their own rings and no common folder (tests/test_scale.py runs the
processes, tests/test_takeover_hosts.py on two hosts)."""

from __future__ import annotations

import json
import logging

import msgspec
import numpy as np
from taskpref.schemas.messages import ModelUpdated, QuestionAsked, encode
from taskpref.schemas.questions import read_question
from taskpref.services.kit.bus import MemoryBus, MessageWriter
from taskpref.services.kit.worker import Inbox
from taskpref.services.learner import service as service_module
from taskpref.services.learner import store as store_module
from taskpref.services.learner.replicas import Replicas, parse_replica, replica_selector
from taskpref.services.learner.ring import Membership, member_key, owner
from taskpref.services.learner.service import LearnerService
from taskpref.services.learner.shared import SharedSnapshots, hold_instance, instance_dir
from taskpref.services.sim import DeterministicTeacher
from test_learner_service import ROBOT, TASK, Rig, decode, of, truth_and_demos

SESSION_OF_B = next(f"r{i}" for i in range(100) if owner(f"r{i}", {"main", "b"}) == "b")


class Plug:
    """One learner's view of the shared in-memory bus: pulled out (a SIGKILL), it hears and
    says nothing more."""

    def __init__(self, bus: MemoryBus):
        self.shared = bus
        self.payload_limit = bus.payload_limit
        self.dead = False

    @property
    def published(self):
        return self.shared.published

    def publish(self, key, payload):
        if not self.dead:
            self.shared.publish(key, payload)

    def subscribe(self, key_expr, handler):
        self.shared.subscribe(key_expr, lambda k, p: None if self.dead else handler(k, p))

    def serve(self, key_expr, handler):
        self.shared.serve(key_expr, lambda *a: None if self.dead else handler(*a))

    def query(self, selector, payload=None, timeout_s=2.0):
        return [] if self.dead else self.shared.query(selector, payload, timeout_s)

    def tell(self, selector, payload):
        if not self.dead:
            self.shared.tell(selector, payload)

    def alive(self, key):
        pass

    def forget(self, keys):
        pass

    def close(self):
        self.dead = True


class RingRig(Rig):
    """A learner instance among several on a shared MemoryBus (its capture and dialogue
    writers those of the whole robot: given)."""

    def __init__(self, shared: MemoryBus, instance: str, peers: tuple[str, ...] = (),
                 root: SharedSnapshots | None = None, **config):
        self.root = root  # a snapshot root shared with other learners
        self.ring = Membership(ROBOT, instance)
        for peer in peers:  # the live learners it finds as it starts
            self.ring.changed(member_key(ROBOT, peer), True)
        self.plug = Plug(shared)
        super().__init__(bus=self.plug, instance=instance, strategy="A", seed=4, **config)

    def start_service(self) -> LearnerService:
        self.service = LearnerService(self.bus, self.task, self.config, clock=self.clock,
                                      ring=self.ring, shared=self.root)
        self.inbox = Inbox()
        for key_expr in self.service.subscriptions:
            self.bus.subscribe(key_expr, self.inbox.put)
        self.service.join()  # as the process does (main.run_on_bus)
        self.service.serve()
        self.service.start()
        self._mark = len(self.bus.published)
        return self.service


def two_learners(tmp_path=None):
    """Learners main and b on one bus (each its own folder under tmp_path, or none), the
    robot's capture writer and its dialogue."""
    shared = MemoryBus()
    dirs = {} if tmp_path is None else {i: tmp_path / i for i in ("main", "b")}
    a = RingRig(shared, "main", snapshot_dir=dirs.get("main"))
    b = RingRig(shared, "b", snapshot_dir=dirs.get("b"))
    for rig, other in ((a, "b"), (b, "main")):
        rig.ring.changed(member_key(ROBOT, other), True)
    for rig in (a, b):
        rig.service.tick(0.0)
    capture = MessageWriter(shared, publisher="capture")
    dialogue = Dialogue(shared, MessageWriter(shared, publisher="dialogue"))
    return shared, a, b, capture, dialogue


def drain(*rigs) -> None:
    while sum(r.inbox.drain(r.service) for r in rigs if not r.plug.dead):
        pass


def kill(rig: RingRig, *survivors: RingRig) -> None:
    rig.plug.close()
    for other in survivors:
        other.ring.changed(member_key(ROBOT, rig.ring.me), False)


def reference(demos, truth) -> Rig:
    """One learner that never stopped, on the same inputs."""
    rig = Rig(strategy="A", seed=4)
    rig.teach(SESSION_OF_B, DeterministicTeacher(truth, TASK.memberships))
    rig.play(SESSION_OF_B, demos)
    return rig


def test_a_replica_selector_says_the_session_and_the_instance():
    selector = replica_selector(ROBOT, "s1", "b")
    key, _, parameters = selector.partition("?")
    assert key == f"taskpref/{ROBOT}/rpc/replica"
    assert parse_replica(parameters, b"{}") == ("s1", "b", b"{}")
    gone = replica_selector(ROBOT, "s1", "b", gone=True).partition("?")[2]
    assert parse_replica(gone, None) == ("s1", "b", None)
    for bad, words in (("session=s1", "instance name ''"), ("instance=b", "session name ''"),
                       ("session=a/b;instance=b", "session name 'a/b'"),
                       ("session=s1;instance=b", "has no payload")):
        try:
            parse_replica(bad, None)
        except ValueError as exc:
            assert words in str(exc), (bad, exc)
        else:
            raise AssertionError(f"{bad} was taken")
    replicas = Replicas("main", limit=2)
    assert not replicas.told("s1", "main", b"x")  # its own: ignored
    for n in range(3):
        assert replicas.told(f"s{n}", "b", b"x")
    assert len(replicas) == 2 and replicas.holder("s0") is None  # least recent dropped
    replicas.told("s1", "b", None)  # archived by b: its name stays b's, with no state
    assert replicas.holder("s1") == "b" and replicas.peek("s1") == b""
    assert [r.session for r in replicas.orphans(frozenset({"main"}))] == ["s2"]


class Dialogue:
    """The robot's dialogue on the shared bus: the teacher (when there is one) answers each
    question as it is asked."""

    def __init__(self, shared: MemoryBus, writer: MessageWriter):
        self.writer = writer
        self.teacher: DeterministicTeacher | None = None
        shared.subscribe(f"taskpref/{ROBOT}/*/question", self._on_question)

    def _on_question(self, key: str, payload: bytes) -> None:
        m = decode(key, payload)
        if isinstance(m, QuestionAsked) and self.teacher is not None:
            self.reply(m)

    def reply(self, m: QuestionAsked) -> None:
        answer = self.teacher.answer(read_question(TASK, m))
        self.writer.send(key_of(m.session, "answer"), _msg("AnswerGiven"), m.session,
                         question_id=m.question_id, answer=answer, source="virtual")


def key_of(session: str, channel: str) -> str:
    return f"taskpref/{ROBOT}/{session}/{channel}"


def _play(rigs, capture, session, demos, *, first=0, until=None, dialogue=None):
    """Each demonstration's inputs, handled by the live learners. With `until` (demo,
    step): stop after that action, its question left pending (the dialogue's teacher
    gone)."""
    for d, demo in enumerate(demos, first):
        capture.send(key_of(session, "demo"), _msg("DemoStarted"), session, demo=d)
        drain(*rigs)
        for step, action in enumerate(demo):
            if until == (d, step):
                dialogue.teacher = None
            capture.send(key_of(session, "action"), _msg("ActionObserved"), session,
                         demo=d, step=step, action=TASK.ids[action])
            drain(*rigs)
            if until == (d, step):
                return
        capture.send(key_of(session, "demo"), _msg("DemoEnded"), session, demo=d,
                     actions=len(demo))
        drain(*rigs)


def _msg(name: str):
    from taskpref.schemas import messages

    return getattr(messages, name)


def _models(shared: MemoryBus, session: str) -> list[ModelUpdated]:
    return [decode(k, p) for k, p in shared.messages(f"taskpref/{ROBOT}/{session}/model")]


def test_a_dead_learners_session_goes_on_from_its_replica_bit_identical(caplog):
    """No snapshot directories: b dies with a question pending; main takes the session over
    from what b told it, asks nothing again, takes the answer and ends exactly as one learner
    that never stopped, its outputs numbered on from b's."""
    truth, demos = truth_and_demos("deli", 3, seed=8)
    expected = reference(demos, truth)
    shared, a, b, capture, dialogue = two_learners()
    dialogue.teacher = DeterministicTeacher(truth, TASK.memberships)
    name = SESSION_OF_B
    _play((a, b), capture, name, demos[:2], until=(1, 2), dialogue=dialogue)
    assert b.service.sessions == [name] and a.service.sessions == []
    pending = _questions(shared, name)[-1]
    assert b.service.pending_question(name) == pending.question_id
    last_model_seq = _models(shared, name)[-1].seq

    kill(b, a)
    with caplog.at_level(logging.WARNING, "taskpref.learner"):
        a.service.tick(1.0)  # the member token went: main takes b's session now
    assert f"session {name} taken over from learner instance b" in caplog.text
    assert a.service.sessions == [name] and a.service.pending_question(name) == pending.question_id
    restored = _models(shared, name)[-1]
    assert restored.cause == "restore" and restored.seq == last_model_seq + 1
    said = json.loads(a.service.query_session("", f"session={name}"))
    assert said["instance"] == "main" and said["pending"] == pending.question_id
    # what the capture compares with what it sent, to know what to send again
    assert said["streams"]["action"]["capture"] == {
        "epoch": capture.epoch, "seq": capture.next_seq(key_of(name, "action")) - 1}

    dialogue.teacher = DeterministicTeacher(truth, TASK.memberships)
    dialogue.reply(pending)  # the person answers the question b asked
    drain(a)
    for step, action in enumerate(demos[1][3:], 3):
        capture.send(key_of(name, "action"), _msg("ActionObserved"), name, demo=1, step=step,
                     action=TASK.ids[action])
        drain(a)
    capture.send(key_of(name, "demo"), _msg("DemoEnded"), name, demo=1, actions=len(demos[1]))
    drain(a)
    _play((a,), capture, name, demos[2:], first=2)

    _assert_same(a, expected, name)
    # One numbering over both learners: the outbox main published again (b may have died
    # before it went out) repeats b's last messages byte for byte, nothing else repeats.
    by_seq: dict[int, set[bytes]] = {}
    for _, payload in shared.messages(key_of(name, "model")):
        by_seq.setdefault(decode(key_of(name, "model"), payload).seq, set()).add(payload)
    assert sorted(by_seq) == list(range(len(by_seq))) and all(
        len(p) == 1 for p in by_seq.values())
    asked: dict[str, set[bytes]] = {}  # no question asked again but as the same message
    for message in _questions(shared, name):
        asked.setdefault(message.question_id, set()).add(encode(message))
    assert all(len(p) == 1 for p in asked.values()), asked


def test_a_learner_killed_before_it_told_a_change_is_given_it_again():
    """b dies with an action queued, not yet taken (nor told, nor answered): main takes the
    session one change behind, and the action the capture gives it again (as it does for a
    learner that lacks what it sent since the last turn ended) brings it level."""
    truth, demos = truth_and_demos("deli", 2, seed=8)
    shared, a, b, capture, dialogue = two_learners()
    dialogue.teacher = DeterministicTeacher(truth, TASK.memberships)
    name = SESSION_OF_B
    _play((a, b), capture, name, demos[:1])
    capture.send(key_of(name, "demo"), _msg("DemoStarted"), name, demo=1)
    drain(a, b)
    sent = capture.send(key_of(name, "action"), _msg("ActionObserved"), name, demo=1, step=0,
                        action=TASK.ids[demos[1][0]])
    drain(a)  # main drops it (b's session); b dies before taking it
    kill(b, a)
    a.service.tick(1.0)
    said = json.loads(a.service.query_session("", f"session={name}"))
    assert said["instance"] == "main" and said["actions"] == 0  # one change behind
    assert said["streams"]["action"]["capture"]["seq"] < sent.seq  # it lacks the action
    shared.publish(key_of(name, "action"), encode(sent))  # the capture gives it again
    drain(a)
    for step, action in enumerate(demos[1][1:], 1):
        capture.send(key_of(name, "action"), _msg("ActionObserved"), name, demo=1, step=step,
                     action=TASK.ids[action])
        drain(a)
    capture.send(key_of(name, "demo"), _msg("DemoEnded"), name, demo=1, actions=len(demos[1]))
    drain(a)
    _assert_same(a, reference(demos, truth), name)


def test_a_message_naming_a_dead_learners_session_is_taken_with_its_state(tmp_path):
    """Separate snapshot folders: main learns of b's death, and the next message comes
    before any tick; main takes the session from the replica, into its own folder."""
    truth, demos = truth_and_demos("deli", 2, seed=8)
    shared, a, b, capture, dialogue = two_learners(tmp_path)
    dialogue.teacher = DeterministicTeacher(truth, TASK.memberships)
    name = SESSION_OF_B
    _play((a, b), capture, name, demos[:1])
    kill(b, a)
    _play((a,), capture, name, demos[1:], first=1)
    assert (tmp_path / "main" / f"{name}.json").is_file()
    _assert_same(a, reference(demos, truth), name)


def test_a_change_is_encoded_once_for_its_file_and_the_replicas(tmp_path, monkeypatch):
    """b holds a session, with its own folder and main live: each change of the session is
    encoded once, and those bytes are what main is told and what b's file holds (laid out
    one field a line)."""
    truth, demos = truth_and_demos("deli", 1, seed=8)
    shared, a, b, capture, dialogue = two_learners(tmp_path)
    dialogue.teacher = DeterministicTeacher(truth, TASK.memberships)
    name, path = SESSION_OF_B, tmp_path / "b" / f"{SESSION_OF_B}.json"
    capture.send(key_of(name, "demo"), _msg("DemoStarted"), name, demo=0)
    drain(a, b)
    encoded, told, files = [], [], []
    real_encode, real_write = service_module.encode_snapshot, store_module.write_snapshot

    def encode_once(snap):
        encoded.append(real_encode(snap))
        return encoded[-1]

    def write(target, data, **options):
        files.append(data)
        return real_write(target, data, **options)

    monkeypatch.setattr(service_module, "encode_snapshot", encode_once)
    monkeypatch.setattr(store_module, "write_snapshot", write)
    real_tell = b.plug.tell
    b.plug.tell = lambda selector, payload: (told.append(payload), real_tell(selector, payload))
    for step, action in enumerate(demos[0][:3]):
        capture.send(key_of(name, "action"), _msg("ActionObserved"), name, demo=0, step=step,
                     action=TASK.ids[action])
        drain(a, b)
        assert len(encoded) >= 2 * (step + 1)  # the action, and the answer to its question
        assert told == encoded and files == encoded
        assert path.read_bytes() == msgspec.json.format(encoded[-1], indent=1) + b"\n"
    assert a.service._cluster.replicas.peek(name) == encoded[-1]


def test_a_learner_back_with_an_old_snapshot_lets_the_session_go(tmp_path, caplog):
    """b dies, main takes its session over and goes on; b comes back with its own (older)
    snapshot of it: told main's, it sets its own aside; main keeps the session."""
    truth, demos = truth_and_demos("deli", 2, seed=8)
    shared, a, b, capture, dialogue = two_learners(tmp_path)
    dialogue.teacher = DeterministicTeacher(truth, TASK.memberships)
    name = SESSION_OF_B
    _play((a, b), capture, name, demos[:1])
    kill(b, a)
    a.service.tick(1.0)
    _play((a,), capture, name, demos[1:], first=1)

    back = RingRig(shared, "b", snapshot_dir=tmp_path / "b")
    assert back.service.sessions == [name]  # resumed from its own folder: behind
    back.ring.changed(member_key(ROBOT, "main"), True)
    a.ring.changed(member_key(ROBOT, "b"), True)
    with caplog.at_level(logging.WARNING, "taskpref.learner"):
        for t in (2.0, 2.1, 2.2):
            back.service.tick(t)
            a.service.tick(t)
    assert back.service.sessions == [] and a.service.sessions == [name]
    assert f"session {name} is held by learner instance main too" in caplog.text
    assert (tmp_path / "b" / f"{name}.json.superseded").is_file()
    assert not (tmp_path / "b" / f"{name}.json").exists()
    _assert_same(a, reference(demos, truth), name)


def _questions(shared: MemoryBus, session: str) -> list[QuestionAsked]:
    return of([decode(k, p) for k, p in shared.messages(key_of(session, "question"))],
              QuestionAsked)


def _assert_same(rig: Rig, expected: Rig, name: str) -> None:
    for got, want in zip(rig.alphas(name), expected.alphas(name), strict=True):
        assert np.array_equal(got, want)
    assert (rig.service.session(name).learner.questions_asked
            == expected.service.session(name).learner.questions_asked)


def test_a_learner_that_comes_leaves_running_sessions_and_is_told_them():
    """c comes mid-session and would win the session's name: it asks who holds what
    (rpc/status) and leaves the session to b, which tells it the session's state; when b
    dies, the session goes on where the ring now gives it, exactly."""
    truth, demos = truth_and_demos("deli", 2, seed=8)
    shared, a, b, capture, dialogue = two_learners()
    dialogue.teacher = DeterministicTeacher(truth, TASK.memberships)
    name = next(f"c{i}" for i in range(200) if owner(f"c{i}", {"main", "b"}) == "b"
                and owner(f"c{i}", {"main", "b", "c"}) == "c")
    _play((a, b), capture, name, demos[:1])
    c = RingRig(shared, "c", peers=("main", "b"))
    assert c.service._cluster.replicas.holder(name) == "b"  # from b's rpc/status, before any state
    for rig in (a, b):
        rig.ring.changed(member_key(ROBOT, "c"), True)
    capture.send(key_of(name, "demo"), _msg("DemoStarted"), name, demo=1)
    drain(a, b, c)  # before b told c anything: c leaves the session alone
    assert c.service.sessions == [] and b.service.sessions == [name]
    b.service.tick(1.0)  # b sees c come, and tells it every session it holds
    assert json.loads(c.service.query_status("", ""))["replicas"] == 1
    kill(b, a, c)
    for rig in (a, c):
        rig.service.tick(2.0)
    taker = c if owner(name, {"main", "c"}) == "c" else a
    assert taker.service.sessions == [name]
    demo = demos[1]
    for step, action in enumerate(demo):
        capture.send(key_of(name, "action"), _msg("ActionObserved"), name, demo=1, step=step,
                     action=TASK.ids[action])
        drain(a, c)
    capture.send(key_of(name, "demo"), _msg("DemoEnded"), name, demo=1, actions=len(demo))
    drain(a, c)
    expected = Rig(strategy="A", seed=4)
    expected.teach(name, DeterministicTeacher(truth, TASK.memberships))
    expected.play(name, demos)
    _assert_same(taker, expected, name)


def test_a_learner_back_learns_at_start_that_its_session_went_on_elsewhere(tmp_path, caplog):
    """b restarted after main took its session over: asking who holds what before it
    serves, b sets its own snapshot of the session aside and publishes nothing of it."""
    truth, demos = truth_and_demos("deli", 2, seed=8)
    shared, a, b, capture, dialogue = two_learners(tmp_path)
    dialogue.teacher = DeterministicTeacher(truth, TASK.memberships)
    name = SESSION_OF_B
    _play((a, b), capture, name, demos[:1])
    kill(b, a)
    a.service.tick(1.0)
    published = len(shared.published)
    with caplog.at_level(logging.WARNING, "taskpref.learner"):
        back = RingRig(shared, "b", peers=("main",), snapshot_dir=tmp_path / "b")
    assert back.service.sessions == [] and a.service.sessions == [name]
    assert f"session {name}, resumed from this learner's snapshot, went on at learner" \
           " instance main meanwhile" in caplog.text
    assert not [k for k, _ in shared.published[published:] if name in k]  # nothing of it
    assert (tmp_path / "b" / f"{name}.json.superseded").is_file()


def test_a_session_archived_stays_its_learners(tmp_path):
    """The others forget its state and keep its learner's name: a later run of the session
    (`--session X` again) goes on at the learner that has it in its archive, also when the
    ring would now give the name to another."""
    truth, demos = truth_and_demos("deli", 1, seed=8)
    shared = MemoryBus()
    capture = MessageWriter(shared, publisher="capture")
    Dialogue(shared, MessageWriter(shared, publisher="dialogue")).teacher = \
        DeterministicTeacher(truth, TASK.memberships)
    name = next(f"m{i}" for i in range(100) if owner(f"m{i}", {"main", "b"}) == "main")
    b = RingRig(shared, "b", snapshot_dir=tmp_path / "b")  # alone: every session is its
    _play((b,), capture, name, demos)
    a = RingRig(shared, "main", peers=("b",), snapshot_dir=tmp_path / "main")
    b.ring.changed(member_key(ROBOT, "main"), True)
    b.service.tick(1.0)  # main came: b tells it its session
    replicas = a.service._cluster.replicas
    assert replicas.holder(name) == "b" and replicas.peek(name)
    capture.send(key_of(name, "demo"), _msg("SessionEnded"), name, demos=1)
    drain(a, b)
    b.clock.now += 60.0
    b.service.tick(b.clock.now)  # past --finished-archive: archived, and told so
    assert b.service.sessions == [] and a.service._cluster.replicas.peek(name) == b""
    _play((a, b), capture, name, demos, first=1)  # the session again, one more demo
    assert b.service.sessions == [name] and a.service.sessions == []
    assert b.service.session(name).demos_ended == 2


def test_learners_sharing_a_snapshot_root_tell_each_other_nothing(tmp_path):
    """They take a dead one's sessions from its folder (shared.py): replicas would be
    redundant work on every change."""
    truth, demos = truth_and_demos("deli", 1, seed=8)
    shared = MemoryBus()
    told = []
    shared.serve(f"taskpref/{ROBOT}/rpc/replica", lambda *a: told.append(a))
    with hold_instance(tmp_path, "main"), hold_instance(tmp_path, "b"):
        a, b = (RingRig(shared, i, peers=(other,), snapshot_dir=instance_dir(tmp_path, i),
                        root=SharedSnapshots(tmp_path, i))
                for i, other in (("main", "b"), ("b", "main")))
        capture = MessageWriter(shared, publisher="capture")
        Dialogue(shared, MessageWriter(shared, publisher="dialogue")).teacher = \
            DeterministicTeacher(truth, TASK.memberships)
        _play((a, b), capture, SESSION_OF_B, demos[:1])
        assert b.service.sessions == [SESSION_OF_B] and told == []
        for rig in (a, b):  # c comes, on a host of its own: b tells it its session
            rig.ring.changed(member_key(ROBOT, "c"), True)
            rig.service.tick(1.0)
        assert [parse_replica(t[1], t[2])[:2] for t in told] == [(SESSION_OF_B, "b")]


def test_a_replica_that_cannot_be_taken_is_refused_in_one_line_naming_it(caplog):
    shared, a, b, capture, dialogue = two_learners()
    key = f"taskpref/{ROBOT}/rpc/replica"
    with caplog.at_level(logging.WARNING, "taskpref.learner"):
        a.service.receive_replica(key, "session=s1", b"{}")
        a.service.receive_replica(key, "session=s1;instance=b", b"x" * 1_000_001)
    lines = [r.getMessage() for r in caplog.records]
    assert lines == [
        f"learner: {key}?session=s1: replica refused: instance name '' must be 1-100"
        " letters, digits, '_', '-' or '.' (it becomes one chunk of a key expression)",
        f"learner: {key}?session=s1;instance=b: replica refused: payload of 1000001 bytes is"
        " over the limit of 1000000 bytes (--max-payload)"], lines
    assert len(a.service._cluster.replicas) == 0
    # told, but not a snapshot of this task: refused when it would be taken, the session
    # then starts fresh (one error line naming the replica)
    a.service.receive_replica(key, f"session={SESSION_OF_B};instance=b", b'{"format": 1}')
    kill(b, a)
    with caplog.at_level(logging.ERROR, "taskpref.learner"):
        a.service.tick(1.0)
    assert (f"the replica of session {SESSION_OF_B} told by learner instance b: is not a"
            " learner snapshot" in caplog.text), caplog.text
