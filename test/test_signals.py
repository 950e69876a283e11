"""Stopping a process of the graph: a signal at any moment of its start (hosm_ros.entry),
and a teardown that cannot hang (spinning.bounded_teardown).

Python's own SIGINT handler raises KeyboardInterrupt wherever the main thread is; during
the imports of a node's start that could be a weakref callback of importlib, where Python
drops it ("Exception ignored in: <function _get_module_lock.<locals>.cb ...>"), and the
node then ran on with its stop lost. The executables note SIGINT and SIGTERM before
importing anything heavy, and each process stops on a signal noted before its own
handling was in place.
"""

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hosm_ros import entry

BIN = Path(sys.executable).parent
# s: the rest of a start (imports, the controller's table check) on a busy 2-core
# machine, then the stop
STOP_TIMEOUT = 30.0
NODES = sorted(name for name, module in entry.MODULES.items() if module.startswith("hosm_ros.nodes."))
# What each needs to get as far as rclpy.init (and a simulator that starts at once)
ARGS = {"plant_simulator": ["--ros-args", "-p", "wait_for_subscribers:=0"],
        "hardware_driver": ["--ros-args", "-p", "autostart:=false"],
        "fake_daq": ["--json"]}
SIGTERM_BIT = 1 << (signal.SIGTERM - 1)  # in /proc/PID/status SigCgt: SIGTERM is caught


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _output(proc, log: Path) -> str:
    try:
        proc.wait(timeout=STOP_TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail(f"still running {STOP_TIMEOUT} s after the signal (stop lost):\n{log.read_text()}")
    return log.read_text()


# A process that notes the signals as the executables do, gets the signal, and only then
# imports and runs the executable: the signal came before rclpy's handler (or fake_daq's).
BEFORE = """
import os, signal, sys
from hosm_ros import entry
entry.note_signals()
os.kill(os.getpid(), signal.{sig})
sys.argv[0] = {name!r}
sys.exit(getattr(entry, {name!r})())
"""


@pytest.mark.parametrize("name,sig", [(n, "SIGINT") for n in [*NODES, "fake_daq"]] + [("plant_simulator", "SIGTERM")])
def test_a_signal_before_the_start_stops_the_process_unstarted(name, sig, ros_env, tmp_path):
    log = tmp_path / "out.log"
    args = ARGS.get(name, [])
    if name == "fake_daq":  # ports of its own: none shared with a test running beside
        args = [*args, "--port", str(free_udp_port()), "--driver-port", str(free_udp_port())]
    with log.open("w") as out:
        proc = subprocess.Popen([sys.executable, "-c", BEFORE.format(sig=sig, name=name), *args],
                                env=ros_env, cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=out,
                                stderr=subprocess.STDOUT)
    text = _output(proc, log)
    assert proc.returncode == 0, text
    assert "Traceback" not in text, text
    if name == "fake_daq":
        assert '"samples": 0' in text, text  # stopped before its first sample
    else:
        assert f"[{name}]: {sig} before the start: not started" in text, text
    assert not list(tmp_path.rglob("*.mcap")), "the recorder created a bag"


def _handlers_in(pid: int) -> bool | None:
    """Whether the process catches SIGTERM (Python alone does not: the executable's note
    or rclpy's handler does); None once it has ended."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    caught = int(next(line.split()[1] for line in status.splitlines() if line.startswith("SigCgt:")), 16)
    return bool(caught & SIGTERM_BIT)


def _rclpy_loaded(pid: int) -> bool:
    return "librcl.so" in Path(f"/proc/{pid}/maps").read_text()


@pytest.mark.parametrize("name,how,ignored", [("plant_simulator", "executable", False),
                                              ("hardware_driver", "executable", False),
                                              ("plant_simulator", "executable", True),
                                              ("hardware_driver", "python -m hosm_ros.entry", False)])
def test_a_sigint_at_any_moment_of_the_start_stops_the_node(name, how, ignored, ros_env, tmp_path):
    # From the moment the executable's handlers are in (before rclpy is even loaded), to
    # the running node: SIGINT at a spread of instants; each run ends with status 0,
    # without a traceback or a dropped exception, and the summary logged without an error.
    # Also for a node started with SIGINT ignored, as a background job of a
    # non-interactive shell is (rclpy.init would install its handler all the same, but
    # only then), and by python -m hosm_ros.entry.
    argv = [str(BIN / name)] if how == "executable" else [sys.executable, "-m", "hosm_ros.entry", name]
    for after in (0.0, 0.05, 0.15, 0.3, 0.6, 1.0, 1.6):
        log = tmp_path / f"{name}-{after}.log"
        # Inherited across exec. (Set here rather than in a preexec_fn, which is unsafe in
        # a process with threads, as this one has once rclpy is up.)
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if ignored else None
        try:
            with log.open("w") as out:
                proc = subprocess.Popen([*argv, *ARGS[name]], env=ros_env, cwd=tmp_path,
                                        stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
        finally:
            if ignored:
                signal.signal(signal.SIGINT, previous)
        deadline = time.monotonic() + STOP_TIMEOUT
        while not _handlers_in(proc.pid):
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.001)
        if after == 0.0:
            assert not _rclpy_loaded(proc.pid), "SIGINT and SIGTERM caught only once rclpy was loaded"
        time.sleep(after)
        proc.send_signal(signal.SIGINT)
        text = _output(proc, log)
        assert proc.returncode == 0, f"SIGINT {after} s after the handlers: status {proc.returncode}\n{text}"
        assert "Traceback" not in text and "Exception ignored" not in text, text
        lines = text.splitlines()  # rcutils prints a failed /rosout publish after the console line
        assert not any("summary:" in line and nxt.startswith("Failed to publish log message")
                       for line, nxt in zip(lines, lines[1:])), text


# A teardown that hangs in native code holding the GIL, as rmw_fastrtps' destroy_participant
# spinning in Fast DDS's set_listener (eProsima/Fast-DDS#6513) does: libc's sleep called
# through ctypes.PyDLL, which keeps the GIL. Run at SCHED_FIFO when permitted.
TEARDOWN = """
import contextlib, ctypes, os, sys, time
from hosm_ros.nodes import spinning
spinning.TEARDOWN_TIMEOUT = 0.5
with contextlib.suppress(OSError):
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
print("fifo", int(os.sched_getscheduler(0) == os.SCHED_FIFO), flush=True)
with spinning.bounded_teardown():
    print("policy", os.sched_getscheduler(0), flush=True)
    ctypes.PyDLL(None).sleep(int(sys.argv[1]))
time.sleep(1.0)  # past the timeout: the watchdog was cancelled
print("done", flush=True)
"""


@pytest.mark.parametrize("hangs", [False, True])
def test_a_teardown_is_bounded_and_leaves_real_time(hangs, ros_env):
    start = time.monotonic()
    done = subprocess.run([sys.executable, "-c", TEARDOWN, "30" if hangs else "0"], env=ros_env,
                          capture_output=True, text=True, timeout=STOP_TIMEOUT)
    took = time.monotonic() - start
    assert f"policy {os.SCHED_OTHER}" in done.stdout, done.stdout + done.stderr
    if hangs:
        assert done.returncode == 1 and "done" not in done.stdout, done.stdout + done.stderr
        assert "Timeout (0:00:00.500000)!" in done.stderr and 'File "<string>", line 10' in done.stderr, done.stderr
        assert took < 20, took  # not the 30 s of the hang
    else:
        assert done.returncode == 0 and "done" in done.stdout, done.stdout + done.stderr
    if "fifo 1" not in done.stdout:
        pytest.skip("SCHED_FIFO not permitted here: leaving it in the teardown not checked")


def test_python_m_entry_runs_an_executable_by_name(ros_env, tmp_path):
    # hosm-bringup's way without the console scripts: the same entry, the name popped.
    done = subprocess.run([sys.executable, "-m", "hosm_ros.entry", "fake_daq", "--help"], env=ros_env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=STOP_TIMEOUT)
    assert done.returncode == 0 and done.stdout.startswith("usage: fake_daq"), done.stdout + done.stderr
    done = subprocess.run([sys.executable, "-m", "hosm_ros.entry", "no_such_node"], env=ros_env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=STOP_TIMEOUT)
    assert done.returncode == 2 and "usage: python -m hosm_ros.entry {plant_simulator," in done.stderr, done.stderr
