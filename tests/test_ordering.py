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


def put(order: StreamOrder, key: str, payload: bytes, now_s: float, source: str | None = None
        ) -> list[tuple[str, bytes]]:
    """What StreamOrder.put releases, as (key, payload) of the source given."""
    out = order.put(key, payload, now_s, source)
    assert all(s == source for _, _, s in out)
    return [(k, p) for k, p, _ in out]


def due(order: StreamOrder, now_s: float) -> list[tuple[str, bytes]]:
    return [(k, p) for k, p, _ in order.due(now_s)]


def test_messages_in_order_pass_at_once():
    order = StreamOrder()
    items = _stream(5)
    assert [x for item in items for x in put(order, *item, 0.0)] == items


def test_a_message_ahead_of_a_gap_waits_for_it():
    order = StreamOrder()
    a, b, c, d = _stream(4)
    assert put(order, *a, 0.0) == [a]
    assert put(order, *c, 0.1) == [] and put(order, *d, 0.2) == []
    assert order.held == 2
    assert put(order, *b, 0.3) == [b, c, d] and order.held == 0


def test_a_gap_that_does_not_fill_is_given_up_after_hold_s(caplog):
    order = StreamOrder(hold_s=3.0)
    a, b, c = _stream(3)
    put(order, *a, 0.0)
    assert put(order, *c, 1.0) == []
    assert due(order, 3.9) == []
    with caplog.at_level(logging.WARNING, logger="taskpref.ordering"):
        assert due(order, 4.0) == [c]
    assert order.skipped == 1 and "1 message(s) of capture" in caplog.text
    assert put(order, *b, 5.0) == [b]  # late after all: passed on, the service judges it


def test_streams_are_independent_and_unordered_messages_go_straight_through():
    order = StreamOrder()
    s1 = _stream(3, session="s1")
    s2 = _stream(3, session="s2", epoch=9)
    assert put(order, *s1[0], 0) == [s1[0]] and put(order, *s2[0], 0) == [s2[0]]
    assert put(order, *s1[2], 0) == []  # s1 waits for its second message ...
    assert put(order, *s2[1], 0) == [s2[1]]  # ... and s2 does not wait with it
    legacy = ("taskpref/r/s1/action", encode(ActionObserved(session="s1", seq=0, stamp_ns=1,
                                                            demo=0, step=0, action="bread")))
    assert put(order, *legacy, 0) == [legacy]  # no stream (a recording from before streams)
    assert put(order, "taskpref/r/s1/action", b"\xff garbage", 0) == [
        ("taskpref/r/s1/action", b"\xff garbage")]
    deep = b"[" * 100_000 + b"]" * 100_000
    assert put(order, "k", deep, 0) == [("k", deep)]


def test_a_restarted_publisher_is_a_new_stream_and_a_late_joiner_starts_where_it_joins():
    order = StreamOrder()
    old, new = _stream(4, epoch=1), _stream(2, epoch=2)
    assert put(order, *old[2], 0) == [old[2]]  # joined late: no waiting for 0 and 1
    assert put(order, *new[0], 0) == [new[0]] and put(order, *new[1], 0) == [new[1]]
    assert put(order, *old[3], 0) == [old[3]]


def test_a_strangers_far_order_neither_stalls_nor_moves_the_stream():
    order = StreamOrder(max_gap=1000)
    items = _stream(3)
    put(order, *items[0], 0)
    far = items[1][1].replace(b'"order":1', b'"order":4000000')
    assert put(order, items[1][0], far, 0) == [(items[1][0], far)]
    assert put(order, *items[1], 0) == [items[1]] and put(order, *items[2], 0) == [items[2]]


def test_the_inbox_releases_held_messages_when_their_wait_is_over(monkeypatch):
    now = [100.0]
    monkeypatch.setattr("taskpref.services.kit.worker.time.monotonic", lambda: now[0])
    inbox = Inbox(StreamOrder(hold_s=2.0))
    a, b, c = _stream(3)
    inbox.put(*a)
    inbox.put(*c)
    assert inbox.get(0.0) == (*a, None) and inbox.get(0.0) is None
    now[0] = 102.5
    assert inbox.get(0.0) == (*c, None)


def test_a_strangers_messages_under_a_streams_name_are_a_stream_of_their_own():
    """Another source's copy of a real stream's name and epoch, ahead of it or at its next
    order, neither holds the real stream's messages back nor makes them late."""
    order = StreamOrder()
    real = _stream(4)
    assert put(order, *real[0], 0, "real") == [real[0]]
    forged = [(k, p) for k, p in _stream(4)]
    assert put(order, *forged[1], 0, "stranger") == [forged[1]]  # its stream starts there
    assert put(order, *forged[3], 0, "stranger") == []  # held in the stranger's stream
    assert put(order, *real[2], 0, "real") == []  # the real one waits for its own 1 ...
    assert put(order, *real[1], 0, "real") == [real[1], real[2]]  # ... which the stranger's
    assert put(order, *real[3], 0, "real") == [real[3]]  # 1 did not stand in for
