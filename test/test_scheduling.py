"""hosm_ros.scheduling: niceness on every thread, the kernel's real-time limit, and the
real-time settings a node refuses (apply_realtime)."""

import subprocess
import sys
from pathlib import Path

import pytest

from hosm_ros.core.errors import ParameterError
from hosm_ros.scheduling import rt_limit, rt_limit_text

# A child process that starts a thread, sets its niceness with set_realtime, starts a
# second thread, then prints the niceness of every thread of the process as the kernel
# has it (/proc/self/task/*/stat, field 19).
NICE_CHILD = """
import os, sys, threading
from hosm_ros.scheduling import set_realtime
stop = threading.Event()
before = threading.Thread(target=stop.wait); before.start()
print(set_realtime(0, nice=int(sys.argv[1])))
after = threading.Thread(target=stop.wait); after.start()
for tid in sorted(os.listdir('/proc/self/task')):
    stat = open(f'/proc/self/task/{tid}/stat').read()
    print(int(stat.rsplit(')', 1)[1].split()[16]))
stop.set()
"""


def test_nice_reaches_every_thread_those_started_before_and_after():
    # 19, the highest niceness: raising it needs no privilege, whatever the runner's own.
    out = subprocess.run([sys.executable, "-c", NICE_CHILD, "19"], capture_output=True, text=True,
                         timeout=60, check=True).stdout.split()
    assert out[0] == "[]"  # nothing it could not do
    assert out[1:] == ["19", "19", "19"]  # the main thread and both others


def test_the_kernel_limit_is_read_as_the_kernel_says_it():
    files = [Path(f"/proc/sys/kernel/sched_rt_{name}_us") for name in ("runtime", "period")]
    if not all(f.is_file() for f in files):
        assert rt_limit() is None and "unknown" in rt_limit_text()
        return
    runtime, period = (int(f.read_text()) for f in files)
    assert rt_limit() == (runtime, period)
    text = rt_limit_text()
    assert (f"{runtime / 1e3:g} ms of every {period / 1e3:g} ms" in text) if runtime >= 0 else ("none" in text)


def test_a_priority_and_a_niceness_together_are_refused_naming_nice():
    pytest.importorskip("rclpy")
    from hosm_ros.nodes.spinning import apply_realtime

    values = {"realtime_priority": 30, "nice": -5, "cpu_affinity": "", "lock_memory": False}
    with pytest.raises(ParameterError, match=r"^nice: -5 beside realtime_priority 30"):
        apply_realtime(None, values)  # refused before anything is applied or logged
