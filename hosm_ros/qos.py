# SPDX-License-Identifier: Apache-2.0
"""QoS profiles of the hosm_ros topics, named by role and used by both ends.

Every ``create_publisher`` / ``create_subscription`` of the package names one
of these, so a publisher and its subscribers can never disagree by accident.
The depths come from the 1 kHz measurements of ``shared/notes/ros2-on-wheels.md``
(two processes, small messages, 2 cores, 10 s runs):

=======================  ========  ==========  ===================================
setup                    rate      lost        round trip p50 / p99 / max
=======================  ========  ==========  ===================================
best effort, keep last 1 999 Hz    0.2-0.4 %   0.43 / 1.05 / 3.8 ms
reliable, keep last 1    998 Hz    0.2-0.6 %   0.45 / 1.1 / 3.6 ms
either, keep last 10     999 Hz    0           0.43 / 1.0-1.2 / 6.6-13.6 ms
=======================  ========  ==========  ===================================

Depth-1 losses are samples overwritten while a process is descheduled; depth 10
lost none. Reliability is used everywhere: on one machine it costs nothing
measurable, and it lets a recorder or the lock-step loop rely on delivery.

No deadline QoS: a subscription requesting a deadline does not match a
publisher that offers none (a driver written elsewhere), and in lock-step a
wall-clock deadline is meaningless. Missed periods are counted instead from
the ``sample`` counter every message carries (a gap of n means n - 1 missed).
"""

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

__all__ = ["STATE", "STATE_LATEST", "COMMAND", "REFERENCE", "STATUS", "TRUTH", "CLOCK"]


def _reliable(depth: int, durability: DurabilityPolicy = DurabilityPolicy.VOLATILE) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=durability,
    )


# /actuator/state, publisher (simulator or driver) and recorders: keep last 10,
# the depth that lost 0 samples at 1 kHz where depth 1 lost 0.2-0.6 %.
STATE = _reliable(10)

# /actuator/state, the controller's subscription: keep last 1. The controller
# always answers the newest sample; a queued older one would only be answered
# late (a stale command), so an overwritten sample is the right loss, and it
# shows as a gap in ``sample`` (counted as missed). In lock-step the simulator
# waits for each answer, so there is never more than one sample in flight.
STATE_LATEST = _reliable(1)

# /actuator/command: keep last 10, as STATE (0 lost at 1 kHz). The simulator
# applies the newest command and ignores older ones, so a queue never delays it.
COMMAND = _reliable(10)

# /reference: keep last 200 and transient local. The reference node publishes
# ``lookahead`` (default 50 samples) ahead of the instant each sample is for, in
# bursts; 200 holds the look-ahead plus a burst. Transient local hands the
# samples already published to a late-joining subscriber (the controller or a
# recorder started after the reference node), which volatile would drop.
REFERENCE = _reliable(200, DurabilityPolicy.TRANSIENT_LOCAL)

# /controller/status and /plant/truth: keep last 10, one message per sample like
# STATE (0 lost at 1 kHz).
STATUS = _reliable(10)
TRUTH = _reliable(10)

# /clock (lock-step only): reliable, keep last 1: only the newest time matters.
# rclpy's TimeSource subscribes best effort, depth 1, which a reliable
# publisher serves (reliable offered, best effort requested is compatible).
CLOCK = _reliable(1)

# (The bag recorder adapts its requests to the publishers' offers, as rosbag2
# does, with a deep queue of its own: parameter queue_depth.)
