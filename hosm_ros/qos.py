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

__all__ = ["STATE", "STATE_LATEST", "COMMAND", "REFERENCE", "STATUS", "TRUTH", "CLOCK", "DIAGNOSTICS"]


def _reliable(depth: int, durability: DurabilityPolicy = DurabilityPolicy.VOLATILE) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=durability,
    )


# Depth of the per-sample topics (state, command, status, truth): how many
# samples a reliable publisher keeps for a subscriber that has not acknowledged
# them yet. The notes measured 0 lost at 1 kHz with depth 10 for a subscriber
# that keeps up; but a recorder descheduled on a loaded 2-core machine fell
# behind by more than 10 samples (a lock-step run at load 3 lost 29 of 6049
# states to depth 10), and a lock-step loop runs as fast as the CPU allows.
# 1000 samples (1 s at 1 kHz, about 100 kB) rides out such stalls; a
# subscriber that keeps up sees no difference.
# A writer's samples stay in its history until every reader has acknowledged them;
# readers acknowledge on the writer's heartbeat, every 100 ms with config/fastdds.xml
# (Fast DDS's 3 s let a full 1000 pile up, then released them in one 3-4.6 ms batch).
PER_SAMPLE_DEPTH = 1000

# /actuator/state, publisher (simulator or driver) and recorders.
STATE = _reliable(PER_SAMPLE_DEPTH)

# /actuator/state, the controller's subscription: keep last 1. The controller
# always answers the newest sample; a queued older one would only be answered
# late (a stale command), so an overwritten sample is the right loss, and it
# shows as a gap in ``sample`` (counted as missed). In lock-step the simulator
# waits for each answer, so there is never more than one sample in flight.
STATE_LATEST = _reliable(1)

# /actuator/command: as STATE. The simulator applies the newest command and
# ignores older ones, so a queue never delays it.
COMMAND = _reliable(PER_SAMPLE_DEPTH)

# /reference: keep last 200 and transient local. The reference node publishes
# ``lookahead`` (default 50 samples) ahead of the instant each sample is for, in
# bursts; 200 holds the look-ahead plus a burst. Transient local hands the
# samples already published to a late-joining subscriber (the controller or a
# recorder started after the reference node), which volatile would drop.
REFERENCE = _reliable(200, DurabilityPolicy.TRANSIENT_LOCAL)

# /controller/status and /plant/truth: one message per sample, as STATE.
STATUS = _reliable(PER_SAMPLE_DEPTH)
TRUTH = _reliable(PER_SAMPLE_DEPTH)

# /clock (lock-step only): reliable, keep last 1: only the newest time matters.
# rclpy's TimeSource subscribes best effort, depth 1, which a reliable
# publisher serves (reliable offered, best effort requested is compatible).
CLOCK = _reliable(1)

# /diagnostics: reliable, keep last 10, volatile (the system default that
# diagnostic_updater publishes with): one message per node and second.
DIAGNOSTICS = _reliable(10)

# (The bag recorder adapts its requests to the publishers' offers, as rosbag2
# does, with a deep queue of its own: parameter queue_depth.)
