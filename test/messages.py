"""Messages as the tests build and catch them: stamps as integer ns since the epoch (or
since sim time 0) to and from ``header.stamp``, with a ``header.frame_id`` that a bag must
carry through (the nodes leave it empty); and :class:`Capture`, a publisher stand-in for
nodes driven in-process."""

import copy

NS = 1_000_000_000  # ns per s
FRAME = 'actuator'  # header.frame_id of the messages the tests write


def stamped(msg, ns: int, frame_id: str = FRAME):
    """``msg`` with ``header.stamp`` at ``ns`` and ``header.frame_id``; returns it."""
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, NS)
    msg.header.frame_id = frame_id
    return msg


def stamp_ns(stamp) -> int:
    """ns of a ``builtin_interfaces/Time``."""
    return stamp.sec * NS + stamp.nanosec


class Capture:
    """Stands in for a node's publisher: keeps a copy of every message published (the
    nodes reuse their message objects)."""

    def __init__(self):
        self.messages = []

    def publish(self, msg):
        self.messages.append(copy.deepcopy(msg))
