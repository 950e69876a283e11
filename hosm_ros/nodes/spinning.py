# SPDX-License-Identifier: Apache-2.0
"""What a 1 kHz rclpy loop needs that rclpy makes slow: waiting, logging, scheduling.

(And :func:`run_node`, the ``main()`` the loop nodes share.)

:class:`HotSubscriptions` waits on a node's 1 kHz subscriptions alone, the way
``rclpy.wait_for_message`` waits; :class:`LoopLogger` logs from the loop without
rclpy's 3 ms caller lookup; :data:`REALTIME_SPECS` and :func:`apply_realtime` are
the real-time settings every node of the graph takes (``SCHED_FIFO`` priority of
all its threads, CPU affinity, locked memory).

An rclpy executor rebuilds its wait set from every entity of every node on each
``spin_once`` (six parameter services, the type description service, timers,
guard conditions ...): 0.45-0.7 ms of Python per call on these machines
(``make bench``), i.e. per message, when the loop's own work is 100-200 us.
:class:`HotSubscriptions` keeps a wait set holding only the given subscriptions
and the SIGINT guard condition (about 60 us per wait), takes every message they
hold and calls each subscription's own callback; every :data:`SERVICE_PERIOD`
it runs the node's due timers itself (the diagnostics timer) and looks whether a
service has a request, and only then (or every :data:`FULL_TURN_PERIOD`) gives the
node's executor a turn, so ``ros2 param`` still works. Callbacks are those given to
``create_subscription``: the node stays an ordinary rclpy node, and the executor
alone would run it the same way, only slower.

(``rclpy.experimental.EventsExecutor`` would be the standard answer, but in these
Jazzy wheels a node spun by it ignores SIGINT and SIGTERM and keeps a core 17 %
busy while idle.)
"""

from __future__ import annotations

import contextlib
import faulthandler
import gc
import math
import os
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.logging import LoggingSeverity
from rclpy.signals import SignalHandlerGuardCondition
from rclpy.subscription import Subscription

from hosm_ros.diagnostics import percentile
from hosm_ros.entry import RECEIVED, note_signals
from hosm_ros.paths import use_fastdds_profile
from hosm_ros.ros_params import ParamSpec
from hosm_ros.scheduling import parse_cpu_list, rt_limit_text, set_realtime

__all__ = ["FULL_TURN_PERIOD", "HotSubscriptions", "LoopLogger", "REALTIME_SPECS", "SERVICE_PERIOD", "SPIN_TIME", "apply_realtime",
           "await_shutdown", "bounded_teardown", "check_realtime", "ended_by_signal",
           "init_rclpy", "format_percentiles", "freeze_startup_objects", "parse_cpu_list",
           "run_node", "set_realtime", "set_stamp", "signalled_before_start", "teardown", "try_shutdown"]

SERVICE_PERIOD = 0.1  # s, wall: how often the other entities are looked at (HotSubscriptions.serve)
FULL_TURN_PERIOD = 2.0  # s, wall: an executor turn at least this often, whatever is ready
# s: a loop with a deadline stops sleeping this long before it and spins. On these VMs the
# first ~50 us after a wake-up run 3-6 x slower (a publish: 70 us instead of 12), and a
# timed wait returns 50-100 us late.
SPIN_TIME = 150e-6
FOREVER = -1  # rcl_wait timeout: block until something is ready
# s: how long, after a signal, HotSubscriptions.destroy and ended_by_signal (run_node, teardown)
# wait for rclpy's signal thread to shut the context down (it does so right after triggering the
# guard conditions)
SIGNAL_SHUTDOWN_TIMEOUT = 1.0
# s: how long a node's teardown (destroying the node, rclpy's shutdown) may take before
# the process is ended (bounded_teardown); about 0.1 s normally, 1 s on a busy machine
TEARDOWN_TIMEOUT = 5.0
# s: an in-loop turn (a due timer, the executor's turn) longer than this is logged, at most
# every SLOW_TURN_LOG_PERIOD s: the loop waited that long. (Once-a-second stops of the
# simulator, 9-54 ms, came in 3 benches of 6 on 2026-12-24; this log saw none of them in a
# callback, and the kernel's real-time budget fits them: docs/realtime.md.)
SLOW_TURN = 0.005
SLOW_TURN_LOG_PERIOD = 10.0


class HotSubscriptions:
    """Wait on ``subscriptions`` alone; dispatch their messages to their callbacks.

    Parameters
    ----------
    node : rclpy.node.Node
        Owner of the subscriptions (and of the context).
    subscriptions : list of rclpy.subscription.Subscription
        Served in this order when several are ready.
    executor : rclpy.executors.Executor
        The node's executor, spun now and then for everything else.
    """

    def __init__(self, node, subscriptions, executor):
        self._subs = list(subscriptions)
        self._context = node.context
        self._executor = executor
        self._wait_set = _rclpy.WaitSet(len(self._subs), 1, 0, 0, 0, 0, node.context.handle)
        self._sigint = SignalHandlerGuardCondition(context=node.context)
        self._with_info = [s._callback_type == Subscription.CallbackType.WithMessageInfo for s in self._subs]
        self._node = node
        self._serviced = self._full_turn = time.monotonic()
        self._peek: tuple[int, object] | None = None  # (services, wait set) of service_requested
        self._slow_log = LoopLogger(node.get_logger(), SLOW_TURN_LOG_PERIOD)
        self._signalled = False  # the SIGINT guard condition has fired (see destroy)

    @property
    def subscriptions(self) -> list:
        """The subscriptions waited on (none: a wait that only SIGINT or the timeout ends)."""
        return self._subs

    def spin_once(self, timeout_ns: int = FOREVER, serve: bool = True) -> int:
        """Wait at most ``timeout_ns`` (-1: no limit); run the callbacks; return how many ran;
        then, with ``serve``, :meth:`serve`.

        Raises
        ------
        ExternalShutdownException
            On SIGINT or SIGTERM (rclpy's guard condition, or the signal noted:
            :mod:`hosm_ros.entry`), or when the context is shut down.
        """
        ws = self._wait_set
        ws.clear_entities()
        for sub in self._subs:
            ws.add_subscription(sub.handle)
        ws.add_guard_condition(self._sigint.handle)
        ws.wait(int(timeout_ns) if timeout_ns >= 0 else FOREVER)
        if ws.get_ready_entities("guard_condition") or not self._context.ok() or RECEIVED:
            self._signalled = True
            raise ExternalShutdownException()
        ready = ws.get_ready_entities("subscription")
        count = self._take(ready) if ready else 0
        if serve:
            self.serve()
        return count

    def serve(self) -> None:
        """Every :data:`SERVICE_PERIOD`, run the node's due timers (the diagnostics', once a
        second) and, if one of its services has a request or :data:`FULL_TURN_PERIOD` has
        passed, give the node's executor a turn for the other entities (services, guard
        conditions, waitables). At most one of the two per call: each costs a fraction
        of a period, and a loop with a deadline calls this where it has time (and
        :meth:`spin_once` with ``serve`` false elsewhere).

        A due timer is run here as the executor runs it (``call_timer``, then its
        callback), not by a turn: a turn of the executor costs 0.45-0.7 ms of Python
        (``make bench``) on top of the callback; the controller's 1 Hz diagnostics took
        1.0-1.7 ms by a turn, 0.7-1.0 ms run here (real-time graph, 2026-12-23), the
        next state answered that much later."""
        now = time.monotonic()
        if now - self._serviced < SERVICE_PERIOD:
            return
        self._serviced = now
        if self.run_due_timers():
            return
        if now - self._full_turn >= FULL_TURN_PERIOD or self.service_requested():
            self._full_turn = start = time.monotonic()
            self._executor.spin_once(timeout_sec=0.0)
            self._slow("the executor's turn", start)

    def run_due_timers(self) -> int:
        """Run the callback of every timer of the node that is due (as the executor's
        ``_take_timer`` does: ``call_timer`` sets its next instant); return how many ran."""
        ran = 0
        for timer in list(self._node.timers):
            left = timer.time_until_next_call()
            if left is None or left > 0:
                continue  # canceled, or not due
            start = time.monotonic()
            with timer.handle:
                timer.handle.call_timer()
            timer.callback()
            self._slow(f"timer {getattr(timer.callback, '__qualname__', timer.callback)!s}", start)
            ran += 1
        return ran

    def _slow(self, what: str, start: float) -> None:
        """Log ``what`` (begun at ``start``, monotonic s) if it took over :data:`SLOW_TURN`."""
        took = time.monotonic() - start
        if took > SLOW_TURN:
            self._slow_log.warn("slow turn", lambda: f"{what} took {took * 1e3:.1f} ms in the loop's thread")

    def service_requested(self) -> bool:
        """Whether a service of the node holds a request, looked at without the executor."""
        services = list(self._node.services)
        if not services:
            return False
        if self._peek is None or self._peek[0] != len(services):
            self._peek = (len(services), _rclpy.WaitSet(0, 0, 0, 0, len(services), 0, self._context.handle))
        ws = self._peek[1]
        ws.clear_entities()
        for service in services:
            ws.add_service(service.handle)
        ws.wait(0)
        return bool(ws.get_ready_entities("service"))

    def take(self, subscriptions=None) -> int:
        """Run the callbacks of the messages already queued, without waiting, on
        ``subscriptions`` (a subset of :attr:`subscriptions`; default all); return how many.

        An ``rcl_wait`` costs about 60 us of CPU here even with a zero timeout (the Fast DDS
        RMW attaches and detaches a condition per entity on every call); an empty take 2-4 us.
        """
        return self._take(None if subscriptions is None else {sub.handle.pointer for sub in subscriptions})

    def _take(self, ready) -> int:
        """Take from the subscriptions whose handle pointers are in ``ready`` (None: all)."""
        count = 0
        for sub, with_info in zip(self._subs, self._with_info):
            handle = sub.handle
            if ready is not None and handle.pointer not in ready:
                continue
            with handle:
                while (item := handle.take_message(sub.msg_type, sub.raw)) is not None:
                    sub.callback(*item) if with_info else sub.callback(item[0])
                    count += 1
        return count

    def spin(self) -> None:
        """Until shutdown; the executor is served at least every :data:`SERVICE_PERIOD`."""
        freeze_startup_objects()
        period_ns = int(SERVICE_PERIOD * 1e9)
        while True:
            self.spin_once(period_ns)

    def destroy(self) -> None:
        """Destroy the SIGINT guard condition, after a signal only once rclpy's signal
        thread is done with it.

        On SIGINT or SIGTERM that thread triggers every SIGINT guard condition, walking
        rclpy's list of them with no lock, and then shuts the contexts down (rclpy 7.1.3,
        ``signal_handler.cpp``: ``trigger_guard_conditions``, then ``shutdown_contexts``).
        Woken by the trigger, the node's thread could destroy this guard condition before
        that walk was over. Nodes exited with SIGSEGV at Ctrl-C so: a controller's core
        dump (2026-12-23) had the signal thread faulting in ``rcl_trigger_guard_condition``
        while the main thread destroyed the node's publishers. After a signal (seen by
        :meth:`spin_once`, or pending now), the guard condition is destroyed once the
        context is down, at most :data:`SIGNAL_SHUTDOWN_TIMEOUT` s later."""
        if self._context.ok() and (self._signalled or self._fired()):
            await_shutdown(self._context, SIGNAL_SHUTDOWN_TIMEOUT)
        self._sigint.destroy()

    def _fired(self) -> bool:
        """Whether the SIGINT guard condition has been triggered and not waited on yet."""
        ws = self._wait_set
        ws.clear_entities()
        ws.add_guard_condition(self._sigint.handle)
        ws.wait(0)
        return bool(ws.get_ready_entities("guard_condition"))


def await_shutdown(context, timeout: float) -> bool:
    """Wait at most ``timeout`` s for ``context`` to be shut down (by rclpy's signal
    thread, after a signal); return whether it is."""
    deadline = time.monotonic() + timeout
    while context.ok() and time.monotonic() < deadline:
        time.sleep(0.001)
    return not context.ok()


def freeze_startup_objects() -> None:
    """Exclude everything allocated so far (rclpy, numpy, tables) from the cyclic GC.

    A full collection scans every live object: several milliseconds here, i.e.
    missed periods, at intervals set by the allocation rate. The loop's own
    garbage (small lists and floats) is freed by reference counting; frozen
    objects are simply never scanned again (:func:`gc.freeze`).
    """
    gc.collect()
    gc.freeze()


# The real-time settings of a node, the same in every node of the graph (one table, one
# meaning); config/realtime.yaml sets them per node for hosm-bringup and the launch file.
REALTIME_SPECS = [
    ParamSpec("realtime_priority", int, 0, "", "real time: SCHED_FIFO priority of every thread of the "
              "node, the middleware's included (0: normal scheduling; needs root or CAP_SYS_NICE)",
              min=0, max=98, read_only=True),
    ParamSpec("cpu_affinity", str, "", "", "real time: the CPUs every thread of the node may run on, "
              "as taskset writes them ('1', '0,2', '0-3'; '': any)", read_only=True),
    ParamSpec("lock_memory", bool, False, "", "real time: lock the node's memory, present and future, "
              "in RAM (mlockall; needs root, CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK)",
              read_only=True),
    ParamSpec("nice", int, 0, "", "real time, with realtime_priority 0: the niceness of every thread of "
              "the node (below 0 needs root or CAP_SYS_NICE): above normal work without spending the "
              "kernel's real-time budget (refused beside a realtime_priority)", min=-20, max=19,
              read_only=True),
]


class LoopLogger:
    """Log from a 1 kHz loop: at most once per ``period`` s per key, and cheaply.

    rclpy's ``logger.info()`` finds its caller with ``inspect.getframeinfo`` and
    ``os.path.realpath`` on every frame up the stack: about 3 ms per call here,
    three periods of the loop (and ``throttle_duration_sec`` pays it even when it
    prints nothing). This calls the rcutils log function rclpy itself ends with
    (console and ``/rosout`` alike), about 15 us.

    Parameters
    ----------
    logger : rclpy.impl.rcutils_logger.RcutilsLogger
        The node's logger (``node.get_logger()``).
    period : float
        s, minimum interval between two messages of the same key.
    """

    def __init__(self, logger, period: float):
        self._logger = logger
        self._period = period
        self._last: dict[str, float] = {}

    def log(self, key: str, severity, text) -> bool:
        """Log ``text`` (a string, or a callable returning it, called only if logged)."""
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) < self._period or not self._logger.is_enabled_for(severity):
            return False
        self._last[key] = now
        _rclpy.rclpy_logging_rcutils_log(severity, self._logger.name, text() if callable(text) else text,
                                         key, __file__, 0)
        return True

    def info(self, key: str, text) -> bool:
        return self.log(key, LoggingSeverity.INFO, text)

    def warn(self, key: str, text) -> bool:
        return self.log(key, LoggingSeverity.WARN, text)


def set_stamp(msg, ns: int) -> None:
    """Set ``msg.header.stamp`` to ``ns`` nanoseconds (exact: no float on the way)."""
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)


def format_percentiles(values: list[float]) -> str:
    """``p50 / p99 / max`` of durations in s, as ms, for the nodes' end-of-run summaries."""
    if not values:
        return "n/a"
    v = sorted(values)
    return f"p50 {percentile(v, 0.5) * 1e3:.3f} / p99 {percentile(v, 0.99) * 1e3:.3f} / max {v[-1] * 1e3:.3f} ms"


def check_realtime(values: dict) -> set[int]:
    """Check the node's :data:`REALTIME_SPECS` ``values`` together, applying nothing: each
    node calls it as it reads its parameters, whether its timing applies them or not.
    Returns the CPUs of ``cpu_affinity`` (empty: any).

    Raises
    ------
    ParameterError
        ``cpu_affinity`` unreadable or naming a CPU the process may not use; ``nice``
        set beside a ``realtime_priority`` (SCHED_FIFO has no niceness).
    """
    from hosm_ros.core.errors import ParameterError

    priority, nice = values["realtime_priority"], values["nice"]
    if priority and nice:
        raise ParameterError("nice", f"{nice} beside realtime_priority {priority}: SCHED_FIFO threads have no "
                                     "niceness; set one of the two")
    return parse_cpu_list(values["cpu_affinity"])


def apply_realtime(node, values: dict) -> None:
    """:func:`set_realtime` with the node's :data:`REALTIME_SPECS` ``values`` (checked by
    :func:`check_realtime`), logging the outcome on ``node`` (nothing to do: nothing logged)."""
    priority, lock, nice = values["realtime_priority"], values["lock_memory"], values["nice"]
    cpus = check_realtime(values)
    if not (priority or cpus or lock or nice):
        return
    problems = set_realtime(priority, cpus, lock, nice)
    done = [what for what, on in ((f"SCHED_FIFO priority {priority}", priority),
                                  (f"niceness {nice}", nice),
                                  (f"CPU(s) {','.join(map(str, sorted(cpus)))}", cpus),
                                  ("memory locked", lock)) if on]
    log = node.get_logger()
    for problem in problems:
        log.warn(problem)
    log.info(f"real time: {', '.join(done)}" + (" (not all applied)" if problems else "")
             + (f"; {rt_limit_text()}" if priority else ""))


def init_rclpy(name: str, args=None, **options) -> int:
    """``rclpy.init``; 0, or 2 with the reason on stderr when rcl refuses the command line
    (``-p alpha:=`` with no value, an unknown ``--ros-args`` flag): bad input, not a crash.
    Any other failure of the middleware is raised. The participant gets the package's
    Fast DDS profile unless one is named (:func:`~hosm_ros.paths.use_fastdds_profile`)."""
    use_fastdds_profile()
    try:
        rclpy.init(args=args, **options)
    except _rclpy.RCLError as exc:  # a rule rcl cannot parse comes as the base class
        if not (isinstance(exc, _rclpy.RCLInvalidROSArgsError) or "parse" in str(exc)):
            raise
        print(f"[ERROR] [{name}]: invalid arguments: {exc}", file=sys.stderr)
        return 2
    except _rclpy.UnknownROSArgsError as exc:
        print(f"[ERROR] [{name}]: unknown ROS arguments: {exc} (see --ros-args --help)", file=sys.stderr)
        return 2
    return 0


def run_node(name: str, make, errors: dict | None = None, args=None) -> int:
    """The ``main()`` of a loop node: build it, run it until a signal, return the exit status.

    ``make()`` builds the node; ``node.run(executor)`` runs it until shutdown; then
    ``node.close()`` (if it has one: the driver's safe command), and :func:`teardown` with
    ``node.summary()`` (if it has one; a line or None).

    SIGINT and SIGTERM are noted (:func:`hosm_ros.entry.note_signals`, installed here if
    the executable has not already), never raised as KeyboardInterrupt: one that came
    before ``rclpy.init`` ends the run before the node is built; after it, rclpy's handler
    shuts the context down and the node's wait raises ExternalShutdownException (or
    another error, :func:`ended_by_signal`).

    Exit status: 0 after SIGINT/SIGTERM (the normal way to stop a node) or the end of the run;
    2 for a :class:`~hosm_ros.core.errors.ParameterError` ("invalid parameter
    ...", naming it) or a command line rcl cannot parse; ``errors[type]`` for the
    error types given (their text logged).
    """
    from hosm_ros.core.errors import ParameterError  # the core stays import-light

    codes = {ParameterError: 2, **(errors or {})}
    note_signals()
    # A crash in native code prints every thread's Python stack on stderr, the node's log
    # (how the SIGSEGV at SIGINT that HotSubscriptions.destroy now avoids showed itself:
    # the main thread as "Thread", not "Current thread", the fault in a native one).
    faulthandler.enable()
    if init_rclpy(name, args):
        return 2
    logger = rclpy.logging.get_logger(name)
    if signalled_before_start(logger):
        return 0
    node = None
    status = 0
    try:
        node = make()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        node.run(executor)
    except tuple(codes) as exc:
        status = next(code for kind, code in codes.items() if isinstance(exc, kind))
        logger.error(f"invalid parameter {exc}" if isinstance(exc, ParameterError) else str(exc))
    except ExternalShutdownException:
        pass
    except Exception:
        if not ended_by_signal():
            raise
    finally:
        if node is not None and hasattr(node, "close"):
            node.close()
        teardown(node, logger, node.summary() if node is not None and hasattr(node, "summary") else None)
    return status


def teardown(node, logger, summary: str | None) -> None:
    """The end of a node's process: log ``summary`` (if any), destroy ``node`` (if any) and
    shut rclpy down, the last two within :func:`bounded_teardown`.

    The summary is logged before the teardown while the context is up (to ``/rosout``
    too), so that a teardown ended at its bound still leaves it in the log. After a signal
    rclpy's signal thread shuts the context down (waited for, at most
    :data:`SIGNAL_SHUTDOWN_TIMEOUT` s, so that nothing races it), and a logger named as a
    live node then fails to publish to ``/rosout`` ("Failed to publish log message to
    rosout: publisher's context is invalid"): the summary comes once the node is
    destroyed, and a teardown ended at its bound goes without it."""
    if node is not None:
        ended_by_signal(node.context)  # a signal's shutdown waited for: nothing races it
    if summary and (node is None or node.context.ok()):
        logger.info(summary)
        summary = None
    with bounded_teardown():
        if node is not None:
            node.destroy_node()
        try_shutdown()
    if summary:
        logger.info(summary)


@contextlib.contextmanager
def bounded_teardown():
    """Around a node's teardown (``destroy_node``, rclpy's shutdown): the process ends with
    status 1 if it has not finished within :data:`TEARDOWN_TIMEOUT` s, with every thread's
    Python stack on stderr after ``Timeout (0:00:05)!`` (faulthandler's own thread, which
    needs no GIL).

    Why: destroying the DDS participant can spin for ever. Fast DDS 2.14's
    ``DomainParticipantImpl::set_listener(nullptr)``, which rmw_fastrtps' ``destroy_participant``
    calls, waits for the discovery callback in flight with an infinite deadline, and where
    ``std::condition_variable`` does not wait on the steady clock natively (these wheels'
    build) that wait returns at once and loops, holding the participant's mutex nearly all
    the time: the callback's thread, which needs that mutex to finish, cannot get it
    (eProsima/Fast-DDS#6513). Seen 2026-12-24: a simulator's main thread spinning in
    ``rcl_node_fini`` -> ``destroy_participant`` -> ``set_listener`` beside a receive thread
    blocked in ``MyRTPSParticipantListener::onReaderDiscovery`` (gdb), 15 s and more, one
    node exit of 800 stopped during their start beside busy processes (a hand-run variant
    of ``tools/middleware_probe.py starts``, which counts such exits); before, the driver in
    ``release_state_machine``'s fini (in 217 rounds of the probe's former ``exits``, now
    ``starts --window 2.5 2.5``) and a simulator in ``make test``, its log ending before
    its summary.

    The thread also leaves SCHED_FIFO first (the others keep theirs): spinning at the
    loop's priority it would hold up the other real-time work of its CPU, the peers'
    exits included."""
    with contextlib.suppress(OSError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # 0: the calling thread
    faulthandler.dump_traceback_later(TEARDOWN_TIMEOUT, exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


def signalled_before_start(logger) -> bool:
    """Right after :func:`init_rclpy`: whether SIGINT or SIGTERM was noted before rclpy's
    handler was in place (which then had no context to shut down). If so it is logged and
    the context shut down: the node is not to be started."""
    if not RECEIVED:
        return False
    logger.info(f"{RECEIVED[0]} before the start: not started")
    try_shutdown()
    return True


def ended_by_signal(context=None) -> bool:
    """Whether SIGINT or SIGTERM was noted and ``context`` (the default one) is down: its
    shutdown by rclpy's signal thread waited for, at most :data:`SIGNAL_SHUTDOWN_TIMEOUT` s
    (no wait without a signal). :func:`teardown` waits so; in a node's ``except Exception``
    after its run it says whether the error is the end of a run a signal stopped. rclpy's
    signal thread shuts the context down after triggering the wait's guard conditions, so
    a take or the building of a node can fail with an RCLError before the shutdown is
    through: such an error ends the run like
    :class:`~rclpy.executors.ExternalShutdownException`; any other is raised. (Before the
    signals were noted, a KeyboardInterrupt pending inside a pybind11 call came out as
    "RuntimeError: Unable to convert call argument" from a take: a simulator at SIGINT,
    2026-12-23.)"""
    return bool(RECEIVED) and await_shutdown(rclpy.get_default_context() if context is None else context,
                                             SIGNAL_SHUTDOWN_TIMEOUT)


def try_shutdown() -> None:
    """``rclpy.try_shutdown()``, when rclpy's signal handler may shut the context down at
    the same moment: it checks that the context is up, then shuts it down, and the
    handler's thread can come in between (rcl then says "rcl_shutdown already called";
    seen when a node had nothing left to do after SIGINT)."""
    try:
        rclpy.try_shutdown()
    except _rclpy.RCLError:
        if rclpy.ok():
            raise
