"""services/kit/ordering.py: each publisher's messages of a session back in publish order."""

from __future__ import annotations

import logging

from taskpref.schemas.messages import ActionObserved, DemoStarted, encode
from taskpref.services.kit.bus import MemoryBus, MessageWriter
from taskpref.services.kit.ordering import StreamOrder
from taskpref.services.kit.worker import Inbox


def _stream(n: int, *, session: str = "s1", publisher: str = "capture", epoch: int = 7):
    """n messages of one stream, as (key, payload), in publish order."""
    bus = MemoryBus()
    writer = MessageWriter(bus, publisher=publisher, epoch=epoch)
    for i in range(n):
        if i % 2 == 0:
            writer.send(f"taskpref/r/{session}/demo", DemoStarted, session, demo=i)
        else:
            writer.send(f"taskpref/r/{session}/action", ActionObserved, session, demo=i,
                        step=0, action="bread")
    return bus.published


def test_messages_in_order_pass_at_once():
    order = StreamOrder()
    items = _stream(5)
    assert [x for item in items for x in order.put(*item, 0.0)] == items


def test_a_message_ahead_of_a_gap_waits_for_it():
    order = StreamOrder()
    a, b, c, d = _stream(4)
    assert order.put(*a, 0.0) == [a]
    assert order.put(*c, 0.1) == [] and order.put(*d, 0.2) == []
    assert order.held == 2
    assert order.put(*b, 0.3) == [b, c, d] and order.held == 0


def test_a_gap_that_does_not_fill_is_given_up_after_hold_s(caplog):
    order = StreamOrder(hold_s=3.0)
    a, b, c = _stream(3)
    order.put(*a, 0.0)
    assert order.put(*c, 1.0) == []
    assert order.due(3.9) == []
    with caplog.at_level(logging.WARNING, logger="taskpref.ordering"):
        assert order.due(4.0) == [c]
    assert order.skipped == 1 and "1 message(s) of capture" in caplog.text
    assert order.put(*b, 5.0) == [b]  # late after all: passed on, the service judges it


def test_streams_are_independent_and_unordered_messages_go_straight_through():
    order = StreamOrder()
    s1 = _stream(3, session="s1")
    s2 = _stream(3, session="s2", epoch=9)
    assert order.put(*s1[0], 0) == [s1[0]] and order.put(*s2[0], 0) == [s2[0]]
    assert order.put(*s1[2], 0) == []  # s1 waits for its second message ...
    assert order.put(*s2[1], 0) == [s2[1]]  # ... and s2 does not wait with it
    legacy = ("taskpref/r/s1/action", encode(ActionObserved(session="s1", seq=0, stamp_ns=1,
                                                            demo=0, step=0, action="bread")))
    assert order.put(*legacy, 0) == [legacy]  # no stream (a recording from before streams)
    assert order.put("taskpref/r/s1/action", b"\xff garbage", 0) == [
        ("taskpref/r/s1/action", b"\xff garbage")]
    deep = b"[" * 100_000 + b"]" * 100_000
    assert order.put("k", deep, 0) == [("k", deep)]


def test_a_restarted_publisher_is_a_new_stream_and_a_late_joiner_starts_where_it_joins():
    order = StreamOrder()
    old, new = _stream(4, epoch=1), _stream(2, epoch=2)
    assert order.put(*old[2], 0) == [old[2]]  # joined late: no waiting for 0 and 1
    assert order.put(*new[0], 0) == [new[0]] and order.put(*new[1], 0) == [new[1]]
    assert order.put(*old[3], 0) == [old[3]]


def test_a_strangers_far_order_neither_stalls_nor_moves_the_stream():
    order = StreamOrder(max_gap=1000)
    items = _stream(3)
    order.put(*items[0], 0)
    far = items[1][1].replace(b'"order":1', b'"order":4000000')
    assert order.put(items[1][0], far, 0) == [(items[1][0], far)]
    assert order.put(*items[1], 0) == [items[1]] and order.put(*items[2], 0) == [items[2]]


def test_the_inbox_releases_held_messages_when_their_wait_is_over(monkeypatch):
    now = [100.0]
    monkeypatch.setattr("taskpref.services.kit.worker.time.monotonic", lambda: now[0])
    inbox = Inbox(StreamOrder(hold_s=2.0))
    a, b, c = _stream(3)
    inbox.put(*a)
    inbox.put(*c)
    assert inbox.get(0.0) == a and inbox.get(0.0) is None
    now[0] = 102.5
    assert inbox.get(0.0) == c
