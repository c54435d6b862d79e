"""Which learner a session goes to (rendezvous hashing), learners sharing a snapshot
directory (locks, taking a dead one's sessions), and finished sessions freed: logic tests on
the in-memory bus and real files (tests/test_scale.py runs the processes)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from taskpref.schemas.messages import SessionEnded
from taskpref.services.kit.bus import MemoryBus
from taskpref.services.learner.ring import Membership, member_key, owner
from taskpref.services.learner.shared import Located, SharedSnapshots, hold_instance
from test_learner_service import FakeClock, Rig, truth_and_demos

NAMES = [f"study-{i}" for i in range(2000)]


def test_names_spread_evenly_and_a_learner_going_moves_only_its_own():
    three = {"main", "b", "c"}
    before = {n: owner(n, three) for n in NAMES}
    shares = [sum(o == i for o in before.values()) for i in sorted(three)]
    assert all(550 <= s <= 780 for s in shares), shares  # 2000 / 3 each, give or take
    after = {n: owner(n, three - {"b"}) for n in NAMES}
    moved = [n for n in NAMES if before[n] != after[n]]
    assert moved and all(before[n] == "b" for n in moved)  # only b's sessions move
    added = {n: owner(n, three | {"d"}) for n in NAMES}
    assert all(added[n] in (before[n], "d") for n in NAMES)  # a new one only takes


def test_membership_follows_the_member_tokens():
    ring = Membership("nemo", "main")
    assert ring.live() == {"main"} and ring.owner("s1") == "main"
    assert ring.changed(member_key("nemo", "b"), True) and ring.version == 1
    assert not ring.changed(member_key("nemo", "b"), True)  # no change, same version
    assert not ring.changed("taskpref/nemo/alive/learner", True)  # the service's token
    assert not ring.changed(member_key("other", "c"), True)  # another robot's
    assert ring.live() == {"main", "b"}
    assert ring.changed(member_key("nemo", "b"), False) and ring.live() == {"main"}
    assert not ring.changed(member_key("nemo", "main"), False)  # it never drops itself


def test_an_instance_folder_is_held_by_one_process_only(tmp_path):
    with hold_instance(tmp_path, "b") as folder:
        assert folder == tmp_path / "learners" / "b"
        with (pytest.raises(ValueError, match="learner instance 'b' runs there already"),
              hold_instance(tmp_path, "b")):
            pass
        assert SharedSnapshots(tmp_path, "main").alive("b")
    assert not SharedSnapshots(tmp_path, "main").alive("b")  # released with its holder


def test_a_dead_instances_sessions_are_found_and_taken_once(tmp_path):
    dead = tmp_path / "learners" / "b"
    (dead / "archive").mkdir(parents=True)
    (dead / "s1.json").write_text("{}")
    (dead / "archive" / "s2.json").write_text("{}")
    with hold_instance(tmp_path, "main"):
        mine = SharedSnapshots(tmp_path, "main")
        assert mine.instances() == ["b", "main"] and mine.sharers() == ["main"]
        assert mine.orphans() == [("b", "s1")]
        assert mine.locate("s1") == Located("b", False)
        assert mine.locate("s2") == Located("b", True) and mine.locate("s3") is None
        assert mine.adopt(Located("b", False), "s1")
        assert (tmp_path / "s1.json").is_file()
        assert not mine.adopt(Located("b", False), "s1")  # gone: taken once
        assert mine.adopt(Located("b", True), "s2")
        assert (tmp_path / "archive" / "s2.json").is_file()
        assert mine.locate("s1") == Located("main", False) and mine.orphans() == []
        with hold_instance(tmp_path, "b"):  # b back: what is in its folder stays its own
            (dead / "s4.json").write_text("{}")
            assert mine.orphans() == [] and not mine.adopt(Located("b", False), "s4")


def test_a_finished_session_is_archived_after_its_grace_and_its_publishers_closed(tmp_path):
    class ForgetfulBus(MemoryBus):  # the in-memory bus plus what ZenohBus.forget is told
        def __init__(self):
            super().__init__()
            self.forgotten: list[str] = []

        def forget(self, keys) -> None:
            self.forgotten += list(keys)

    clock = FakeClock(0.0)
    bus = ForgetfulBus()
    rig = Rig(bus=bus, strategy="P", snapshot_dir=tmp_path, finished_archive_s=10, clock=clock)
    _, demos = truth_and_demos("classic", 1)
    names = [f"s{i}" for i in range(20)]
    for name in names:
        rig.play(name, demos)
        rig.capture.send(rig.key(name, "demo"), SessionEnded, name, demos=1)
    rig.drain()
    rig.service.tick(5.0)
    assert sorted(rig.service.sessions) == sorted(names)  # within the grace: kept
    clock.now = 12.0
    rig.service.tick(12.0)
    assert rig.service.sessions == []  # freed
    assert all((tmp_path / "archive" / f"{n}.json").is_file() for n in names)
    assert {k.rsplit("/", 2)[1] for k in bus.forgotten} == set(names)
    said = json.loads(rig.service.query_session("", "session=s3"))  # still answered
    assert said["finished"] and said["instance"] == "main"


def test_without_a_ring_a_learner_answers_for_every_session(tmp_path):
    rig = Rig(strategy="P", snapshot_dir=Path(tmp_path))
    assert "error" in json.loads(rig.service.query_session("", "session=never"))
