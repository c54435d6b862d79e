"""std_msgs/msg/String on the wire: its CDR serialization (the bytes rclpy hands a raw
subscription and a rosbag2 file holds).

    encapsulation  2 bytes: 0x00 0x01 little-endian CDR (0x00 0x00 big-endian), 2 bytes options
    length         uint32: the string's bytes + 1 (its NUL)
    data           the bytes, then NUL (then padding)

rclpy decodes a String whose bytes are not UTF-8 with replacement characters, silently; the
ROS 2 node takes its topics raw and decodes them here, so such an input is refused by name.
"""

from __future__ import annotations

import struct

from taskpref.schemas.messages import ErrorCode
from taskpref.services.kit.boundary import Refused

__all__ = ["encode_string", "string_bytes"]

_LE, _BE = b"\x00\x01", b"\x00\x00"


def encode_string(text: str) -> bytes:
    """A std_msgs/msg/String holding `text`, serialized (little-endian CDR)."""
    data = text.encode("utf-8")
    return _LE + b"\x00\x00" + struct.pack("<I", len(data) + 1) + data + b"\x00"


def string_bytes(raw: bytes) -> bytes:
    """The bytes of a serialized std_msgs/msg/String (not decoded); Refused if it is not one."""
    if len(raw) < 8 or raw[:2] not in (_LE, _BE):
        raise Refused(f"not a serialized std_msgs/String ({len(raw)} bytes)", ErrorCode.MALFORMED)
    (length,) = struct.unpack("<I" if raw[:2] == _LE else ">I", raw[4:8])
    if length < 1 or 8 + length > len(raw) or raw[8 + length - 1] != 0:
        raise Refused(f"a std_msgs/String whose length {length} does not fit its"
                      f" {len(raw)} bytes", ErrorCode.MALFORMED)
    return raw[8:8 + length - 1]
