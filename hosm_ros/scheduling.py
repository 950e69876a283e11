"""Process scheduling for the real-time loops, ROS-free: ``SCHED_FIFO`` priority (or a
niceness), CPU affinity and memory locking of every thread of the process, and the
kernel's real-time limit.

The nodes apply it from their ``REALTIME_SPECS`` parameters
(:func:`hosm_ros.nodes.spinning.apply_realtime`), ``fake_daq`` from its options.
"""

from __future__ import annotations

import ctypes
import os

from hosm_ros.core.errors import ParameterError

__all__ = ["parse_cpu_list", "rt_limit", "rt_limit_text", "set_realtime"]

_MCL_CURRENT, _MCL_FUTURE = 1, 2  # <sys/mman.h> on Linux


def parse_cpu_list(text: str) -> set[int]:
    """CPUs of ``text`` in taskset's list format (``'0,2-3'``); empty: none given.

    Raises
    ------
    ParameterError
        ``cpu_affinity``, naming the part it cannot read or a CPU this machine lacks.
    """
    cpus: set[int] = set()
    available = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set(range(os.cpu_count() or 1))
    for part in filter(None, (p.strip() for p in text.split(","))):
        lo, _, hi = part.partition("-")
        try:
            first, last = int(lo), int(hi or lo)
        except ValueError:
            raise ParameterError("cpu_affinity", f"cannot read {part!r} of {text!r} (expected e.g. '1', "
                                                 f"'0,2' or '0-3')") from None
        if first < 0 or last < first:
            raise ParameterError("cpu_affinity", f"{part!r} of {text!r} is not a range of CPU numbers")
        cpus.update(range(first, last + 1))
    if cpus - available:
        raise ParameterError("cpu_affinity", f"{text!r} names CPU(s) {sorted(cpus - available)} this process "
                                             f"cannot run on (it may use {sorted(available)})")
    return cpus


def rt_limit() -> tuple[int, int] | None:
    """(runtime, period), us: the kernel's real-time budget (``sched_rt_runtime_us`` of every
    ``sched_rt_period_us``; runtime -1: no limit), or None where the kernel does not say.

    The SCHED_FIFO threads of a CPU get at most ``runtime`` of each ``period`` together;
    once they have used it, none of them runs on that CPU until the period ends (RT
    throttling, the kernel's Documentation/scheduler/sched-rt-group.rst): a loop thread
    there stops for up to ``period - runtime`` (50 ms by default), once a period, whichever
    real-time thread spent the budget, one far below the loop's priority included
    (``tools/middleware_probe.py rtlimit``; docs/realtime.md, "The kernel's real-time limit").
    """
    try:
        with open("/proc/sys/kernel/sched_rt_runtime_us") as f:
            runtime = int(f.read())
        with open("/proc/sys/kernel/sched_rt_period_us") as f:
            period = int(f.read())
    except (OSError, ValueError):
        return None
    return runtime, period


def rt_limit_text() -> str:
    """:func:`rt_limit` in a phrase, for a log line or a report."""
    limit = rt_limit()
    if limit is None:
        return "the kernel's real-time limit: unknown (no /proc/sys/kernel/sched_rt_*_us)"
    runtime, period = limit
    if runtime < 0:
        return "the kernel's real-time limit: none (sched_rt_runtime_us -1)"
    return (f"the kernel's real-time limit: {runtime / 1e3:g} ms of every {period / 1e3:g} ms per CPU for "
            f"all SCHED_FIFO threads together, then none runs there until the period ends "
            f"(sched_rt_runtime_us {runtime}, sched_rt_period_us {period})")


def set_realtime(priority: int, cpus: set[int] | None = None, lock_memory: bool = False,
                 nice: int = 0) -> list[str]:
    """Lock the memory, pin to ``cpus`` and put on ``SCHED_FIFO`` ``priority`` (with
    ``priority`` 0: at niceness ``nice``) every thread of this process (the middleware's
    too); what could not be done, for the caller to log.

    For the real-time loop on a busy machine: a woken normal-priority process may
    wait several milliseconds for a core, a FIFO one does not (ros2_control's
    controller_manager does the same). Only for loops that sleep most of the time:
    the kernel's real-time budget (:func:`rt_limit`) is shared by every FIFO thread of
    a CPU, and spending it stops them all. A negative ``nice`` instead puts a node
    above normal work without spending that budget, though normal work can still
    preempt it (docs/realtime.md, "The kernel's real-time limit": the recorder stays at
    SCHED_FIFO for that).
    Each thread is set (``/proc/self/task``), so threads the middleware started with
    the participant are covered; those it starts later inherit policy, priority and
    affinity from the thread that creates them (``pthread_create``'s default
    ``PTHREAD_INHERIT_SCHED``; Fast DDS 2.14 leaves its ``ThreadSettings`` at -1,
    "do not change", unless an XML profile sets them: ``src/cpp/utils/threading``).
    ``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page fault on a page swapped out or
    not yet touched in the loop. ``priority`` 0, ``nice`` 0 and no ``cpus``: nothing to do.
    Niceness is per thread on Linux (``setpriority(PRIO_PROCESS, tid)``), inherited by
    the threads created later.
    """
    problems = []
    if lock_memory:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            problems.append(f"cannot lock the memory (mlockall): {os.strerror(ctypes.get_errno())}")
    tids = [int(tid) for tid in os.listdir("/proc/self/task")] if os.path.isdir("/proc/self/task") else [0]
    if cpus:
        problem = _each_thread(tids, lambda tid: os.sched_setaffinity(tid, cpus))
        if problem:
            problems.append(f"cannot pin to CPU(s) {sorted(cpus)}: {problem}")
    if priority > 0:
        if not hasattr(os, "sched_setscheduler"):
            problems.append("SCHED_FIFO is not available on this system")
        else:
            problem = _each_thread(tids, lambda tid: os.sched_setscheduler(tid, os.SCHED_FIFO,
                                                                            os.sched_param(priority)))
            if problem:
                problems.append(f"cannot set SCHED_FIFO priority {priority}: {problem}; running with normal "
                                "scheduling")
    elif nice:
        problem = _each_thread(tids, lambda tid: os.setpriority(os.PRIO_PROCESS, tid, nice))
        if problem:
            problems.append(f"cannot set niceness {nice}: {problem}; running at niceness "
                            f"{os.getpriority(os.PRIO_PROCESS, 0)}")
    return problems


def _each_thread(tids: list[int], apply) -> OSError | None:
    """``apply(tid)`` for each of ``tids``; the first error (None: all done). A thread that
    ended since it was listed (``ProcessLookupError``) is skipped, not a failure."""
    for tid in tids:
        try:
            apply(tid)
        except ProcessLookupError:
            continue
        except OSError as exc:
            return exc
    return None
