"""The ROS 2 node (`taskpref ros2`): a ROS 2 robot's topics as the capture's and the
dialogue's inputs and outputs (docs/robots.md).

What others may use (the rosbag2 export writes the node's topics): the names below; they
import no rclpy. Only node.py and main.py's `run` do: rclpy is the optional dependency
group `ros2`.
"""

from .cdr import encode_string, string_bytes
from .topics import (
    DEFAULT_NAMESPACE,
    MESSAGE_TYPE,
    TOPICS,
    closed_line,
    question_line,
    topic_name,
)

__all__ = ["DEFAULT_NAMESPACE", "MESSAGE_TYPE", "TOPICS", "closed_line", "encode_string",
           "question_line", "string_bytes", "topic_name"]
