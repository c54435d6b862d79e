"""A recording's exchanges as rosbag2 bags, for ROS tools (`ros2 bag info|play`, Foxglove,
rosbags): one bag per session, MCAP storage, std_msgs/msg/String on the topics of
`taskpref ros2` (docs/robots.md), each message as the node would have published or taken it.

    taskpref export out/recordings/*.mcap --rosbag2 bags/
    # -> bags/<session>/metadata.yaml, bags/<session>/<session>_0.mcap

    /taskpref/action    ActionObserved   "DEMO:STEP ACTION" (pinned, as the node takes it)
    /taskpref/answer    AnswerGiven      "QUESTION_ID ANSWER"
    /taskpref/say       Utterance        the line
    /taskpref/question  QuestionAsked    the question's JSON line; TurnEnded of a question and
                        QuestionExpired  the line saying it is closed

Each message's log time is the recorder's (when it received it), its publish time the
message's own stamp. The MCAP is written with the mcap library (schema encoding ros2msg,
message encoding cdr, the String serialized by services/ros2/cdr.py) and metadata.yaml by
hand (rosbag2's version 8 layout), so the test reads them back with an independent reader.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

from mcap.writer import CompressionType, Writer
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    Message,
    QuestionAsked,
    QuestionExpired,
    TurnEnded,
    Utterance,
)
from taskpref.services.ros2 import (
    DEFAULT_NAMESPACE,
    MESSAGE_TYPE,
    TOPICS,
    closed_line,
    encode_string,
    question_line,
    topic_name,
)

__all__ = ["BAG_TOPICS", "ros_items", "write_bag"]

BAG_TOPICS = ("action", "answer", "say", "question")
STRING_DEFINITION = "string data\n"
RELIABLE, VOLATILE, TRANSIENT_LOCAL = 1, 2, 1  # rosbag2's QoS enumerations (reliable = 1, ...)

Item = tuple[str, int, int, str]  # topic, log time ns, publish time ns, text


def ros_items(messages: Iterable[tuple[int, str, Message]],
              namespace: str = DEFAULT_NAMESPACE) -> list[Item]:
    """The ROS 2 messages of one session's recorded (log time, channel, message), in order."""
    items = []
    for log_time, _, m in messages:
        topic, text = _rendered(m)
        if topic is not None:
            items.append((topic_name(namespace, topic), log_time, m.stamp_ns, text))
    return items


def _rendered(m: Message) -> tuple[str | None, str]:
    match m:
        case ActionObserved():
            return "action", f"{m.demo}:{m.step} {m.action}"
        case AnswerGiven():
            return "answer", f"{m.question_id} {m.answer}"
        case Utterance():
            return "say", m.text
        case QuestionAsked():
            return "question", question_line(
                m.session, m.question_id, m.text, m.kind,
                [(o.answer, o.text) for o in m.options], pre=m.pre, post=m.post,
                adverb=m.adverb, choices=m.choices)
        case TurnEnded(question_id=qid) if qid:
            return "question", closed_line(m.session, qid)
        case QuestionExpired():
            return "question", closed_line(m.session, m.question_id)
    return None, ""


def write_bag(directory: Path, name: str, items: list[Item],
              namespace: str = DEFAULT_NAMESPACE) -> Path:
    """A rosbag2 of `items` in directory/<name>/ (which must not exist yet)."""
    bag = directory / name
    if bag.exists():
        raise ValueError(f"--rosbag2 {directory}: {bag} exists (a bag is never overwritten)")
    bag.mkdir(parents=True)
    data = bag / f"{name}_0.mcap"
    topics = [topic_name(namespace, t) for t in BAG_TOPICS]
    with data.open("wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="taskpref")
        schema = writer.register_schema(MESSAGE_TYPE, "ros2msg", STRING_DEFINITION.encode())
        channels = {topic: writer.register_channel(
            topic, "cdr", schema, metadata={"offered_qos_profiles": _qos_yaml(short)})
            for topic, short in zip(topics, BAG_TOPICS, strict=True)}
        for n, (topic, log_time, publish_time, text) in enumerate(items):
            writer.add_message(channels[topic], log_time=log_time, publish_time=publish_time,
                               data=encode_string(text), sequence=n)
        writer.finish()
    counts = Counter(topic for topic, *_ in items)
    times = [log_time for _, log_time, _, _ in items]
    start = min(times, default=0)
    duration = max(times, default=0) - start
    (bag / "metadata.yaml").write_text(_metadata(data.name, topics, counts, start, duration))
    return bag


def _qos_yaml(topic: str) -> str:
    """The topic's offered QoS as rosbag2 writes it (the node's defaults)."""
    latched = TOPICS[topic].latched
    return (f"- history: 1\n  depth: {1 if latched else 10}\n  reliability: {RELIABLE}\n"
            f"  durability: {TRANSIENT_LOCAL if latched else VOLATILE}\n"
            "  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n"
            "  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n"
            "  liveliness: 1\n  liveliness_lease_duration:\n    sec: 2147483647\n"
            "    nsec: 4294967295\n  avoid_ros_namespace_conventions: false\n")


def _metadata(file: str, topics: list[str], counts: Counter, start: int, duration: int) -> str:
    q = json.dumps  # a JSON string is a YAML string
    lines = ["rosbag2_bagfile_information:", "  version: 8", "  storage_identifier: mcap",
             f"  duration:\n    nanoseconds: {duration}",
             f"  starting_time:\n    nanoseconds_since_epoch: {start}",
             f"  message_count: {sum(counts.values())}", "  topics_with_message_count:"]
    for topic, short in zip(topics, BAG_TOPICS, strict=True):
        lines += ["    - topic_metadata:", f"        name: {q(topic)}",
                  f"        type: {q(MESSAGE_TYPE)}", "        serialization_format: cdr",
                  f"        offered_qos_profiles: {q(_qos_yaml(short))}",
                  "        type_description_hash: \"\"",
                  f"      message_count: {counts[topic]}"]
    lines += ["  compression_format: \"\"", "  compression_mode: \"\"",
              f"  relative_file_paths:\n    - {q(file)}",
              f"  files:\n    - path: {q(file)}",
              f"      starting_time:\n        nanoseconds_since_epoch: {start}",
              f"      duration:\n        nanoseconds: {duration}",
              f"      message_count: {sum(counts.values())}",
              "  custom_data: ~", "  ros_distro: \"\""]
    return "\n".join(lines) + "\n"
