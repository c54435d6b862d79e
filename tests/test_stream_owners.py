"""A publisher's stream is its own, on real processes (router, learner, dialogue, a capture
whose actions the test types), on the default profile (no certificates): a forged message
under the capture's publisher name, with its current epoch and the next sequence number and
order, or with a newer epoch, published by another Zenoh session (the test's own, with an
AdvancedPublisher and with a plain put) is refused as `not_owner`, the real capture's next
message is taken (not a duplicate, not superseded) and the session ends with the model of
the undisturbed session. A capture killed and started again (a new Zenoh session) goes on.

The secure profile on namespace hosts, another session's capture certificate:
tests/test_secure_hosts.py.
"""

from __future__ import annotations

import pytest
from system_support import (
    STARTUP_S,
    System,
    assert_same_model,
    in_process_session,
    typed_actions,
)
from taskpref.schemas.messages import ActionObserved, encode, now_ns

SEED = 4
DEMOS = 2
TURN_S = 30.0


def _turns_taken(s: System, session: str, models, n: int) -> None:
    models.wait_until(lambda ms: sum(m.cause == "action" for m in ms) >= n, TURN_S,
                      f"the learner's model after action {n}\n{s.logs()}")


def _type(s: System, session: str, capture, models, actions: list[str], done: int) -> int:
    for action in actions:
        capture.type_line(action)
        done += 1
        _turns_taken(s, session, models, done)
    return done


@pytest.mark.parametrize("epoch", ["same", "newer"])
def test_a_forged_capture_message_neither_stalls_nor_changes_the_session(system, tmp_path,
                                                                         epoch):
    s, session = system, f"forged-{epoch}"
    s.start_learner(tmp_path / "snapshots", SEED)
    s.start_dialogue(SEED)
    errors = s.collect(session, "error")
    actions = s.collect(session, "action")
    models = s.collect(session, "model")
    typed = typed_actions(SEED, DEMOS)
    capture = s.start_typed_capture(session, DEMOS)
    s.wait_alive("capture", capture, STARTUP_S)
    done = _type(s, session, capture, models, typed[:3], 0)

    last = actions.messages[-1]
    newer = epoch == "newer"
    forged = ActionObserved(session=session, seq=0 if newer else last.seq + 1, stamp_ns=now_ns(),
                            publisher="capture", epoch=last.epoch + (1 if newer else 0),
                            order=0 if newer else last.order + 1, demo=last.demo,
                            step=last.step + 1, action="ham")
    key = s.keys(session).action
    s.bus.publish(key, encode(forged))  # an AdvancedPublisher of the test's Zenoh session
    s.bus.session.put(key, encode(forged))  # and a plain put, naming no source
    refused = errors.wait_until(lambda ms: len(ms) >= 2, TURN_S, "the forgeries' refusals")
    assert [e.code for e in refused] == ["not_owner", "not_owner"], refused
    assert f"Zenoh session {s.bus.zid}" in refused[0].reason
    assert "a publisher that names no source" in refused[1].reason
    if newer:
        assert "is still there" in refused[0].reason

    _type(s, session, capture, models, typed[3:], done)  # the real capture's next, and on
    assert capture.wait(TURN_S) == 0, capture.tail()
    assert_same_model(s.model(session), in_process_session(session, SEED, DEMOS,
                                                           demo_seed=SEED))
    assert [e.code for e in errors.messages] == ["not_owner", "not_owner"], errors.messages


def test_a_capture_killed_and_started_again_goes_on_with_its_session(system, tmp_path):
    """Its new Zenoh session holds the stream once the old one is gone."""
    s, session = system, "restarted"
    s.start_learner(tmp_path / "snapshots", SEED)
    s.start_dialogue(SEED)
    errors = s.collect(session, "error")
    models = s.collect(session, "model")
    typed = typed_actions(SEED, DEMOS)
    capture = s.start_typed_capture(session, DEMOS)
    s.wait_alive("capture", capture, STARTUP_S)
    done = _type(s, session, capture, models, typed[:3], 0)
    capture.kill()
    capture = s.restart(capture)
    s.wait_alive("capture", capture, STARTUP_S)
    _type(s, session, capture, models, typed[3:], done)
    assert capture.wait(TURN_S) == 0, capture.tail()
    assert_same_model(s.model(session), in_process_session(session, SEED, DEMOS,
                                                           demo_seed=SEED))
    assert errors.messages == [], errors.messages
