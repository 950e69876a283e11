"""The controller when its input goes wrong, and as a managed node.

A ``controller`` process (its console script, a node name unique to the run) is
driven by a harness node of the test process that publishes ``ActuatorState`` and
``Reference`` samples (stamps on the 1 ms grid, references 50 samples ahead) and
records ``/actuator/command``, ``/controller/status`` and ``/diagnostics``:

* invalid states (NaN, +-Inf in each field, absurd pressures, a position outside
  the stroke, an absurd velocity, a sample going backwards or repeated), one at a
  time, each answered before the next is sent: every command is finite and within
  +-u_max, the statuses carry the fault codes, and the next valid state gets the
  law's output again, in the reaching phase;
* the state stream stopped for 50 ms, and then until ``/diagnostics`` says ERROR:
  the watchdog's ``FAULT_NO_STATE``, never before ``state_timeout``, the recovery;
* ``autostart:=false``: no command until configure + activate through
  ``~/change_state``; after deactivate, one safe command and then nothing;
* ``set_parameters`` at run time: refused out of range or read-only (reason, old
  value kept), accepted in range (the output is the law's with the new gain);
* a foreign publisher on ``/actuator/command`` named on ``/diagnostics``;
* a controller started into a running stream, and one stopped for longer than the
  reference's look-ahead: every answer is the law's (the queued references taken first).

In-process: the recovery restarts the algorithm without any memory of the samples
before the fault (compared with a fresh core fed the same samples).
"""

from __future__ import annotations

import copy
import itertools
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from hosm_ros_msgs.msg import ActuatorState, ControllerStatus, Reference, ValveCommand  # noqa: E402
from lifecycle_msgs.msg import Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter, parameter_value_to_python  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402

from hosm_ros import qos  # noqa: E402
from hosm_ros.core.control import PAPER_LAW, PHASE_REACHING, ControllerParams, SlidingModeController  # noqa: E402
from hosm_ros.core.gains import load_gain_table  # noqa: E402
from hosm_ros.core.nominal import fit_nominal_model  # noqa: E402
from hosm_ros.core.plant import PlantParams  # noqa: E402
from hosm_ros.paths import config_file  # noqa: E402
from messages import Capture, stamp_ns, stamped  # noqa: E402

BIN = Path(sys.executable).parent
T_NS = 1_000_000  # the sampling period, ns
T = 1e-3  # s, the same (the controller's law time is n * 1e-3)
U_MAX = 10.0  # V, the controller's default
LOOKAHEAD = 50  # reference samples published ahead of the state stream
START_TIMEOUT = 30.0  # s, a node's start on a busy 2-core machine
ANSWER_TIMEOUT = 10.0  # s, one state answered on a loaded machine
DIAG_TIMEOUT = 10.0  # s, a few diagnostics periods and graph discovery
STATE_TIMEOUT = 0.005  # s, the controller's default
# Trip bound slack: the loop wakes at the deadline (its wait ends there), within one
# period on a machine that holds 1 kHz, and the status crosses two processes (the
# state in, the status out: about 1 ms each at p50 here, a few ms in the tail).
TRIP_SLACK = 0.010  # s
# s: a stop of the controller whose backlog its shared-memory port still holds (Fast DDS's
# default port_queue_capacity, 512 messages; two a sample here: about 250 ms)
MAX_BACKLOG_STOP = 0.2
HELD = 0.8  # fraction of the streamed states answered: the machine held 1 kHz (as test_hardware_driver)
_COUNTER = itertools.count()

# The state and reference the loop is fed: at rest, 1 mm off the reference, so that
# the law stays in the reaching phase with a constant, unsaturated output.
STATE = dict(position=-0.124, velocity=0.0, pressure_p=2.85e5, pressure_n=2.6e5)
REF = dict(position=-0.125, pressure_p=2.85e5)
# The same state mirrored about the reference: S0 changes sign, so the law leaves the
# reaching phase (a recovery that did not restart the algorithm would show).
MIRRORED = dict(position=2 * REF["position"] - STATE["position"])
FAULT = {v: k for k, v in vars(ControllerStatus).items() if k.startswith("FAULT_") and isinstance(v, int)}


# The controllers under test run the paper's law (explicit, backward difference): its command
# for a constant state is constant (the model acceleration's observer has a history), so a
# fault's effect can be told from the law's own.
PAPER_PARAMETERS = [f"{name}:={value}" for name, value in PAPER_LAW.items()]


def _law(alpha: float = PAPER_LAW["alpha"]):
    """The command a fresh SISO core gives for STATE against REF (constant: no history)."""
    core = SlidingModeController(ControllerParams(**{**PAPER_LAW, "alpha": alpha}), fit_nominal_model(PlantParams()),
                                 load_gain_table(config_file("gains_default.csv")))
    ref = SimpleNamespace(velocity=0.0, acceleration=0.0, jerk=0.0, pressure_p_rate=0.0, **REF)
    return core.update(0.0, SimpleNamespace(**STATE), ref)


def _wait(predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"no {what} after {timeout} s"
        time.sleep(0.01)


# -- the harness node ---------------------------------------------------------------------------
class Harness:
    """Publishes states and references, records what the controller publishes (in a
    spinning thread), calls its services."""

    def __init__(self):
        self.node = rclpy.create_node(f"_hosm_faults_harness_{os.getpid()}")
        self.state_pub = self.node.create_publisher(ActuatorState, "/actuator/state", qos.STATE)
        self.ref_pub = self.node.create_publisher(Reference, "/reference", qos.REFERENCE)
        self.lock = threading.Lock()
        self.commands: list[tuple[float, ValveCommand]] = []  # (time.monotonic() at reception, msg)
        self.statuses: list[tuple[float, ControllerStatus]] = []
        self.diagnostics: list[tuple[float, DiagnosticStatus]] = []
        self.command_sub = self.node.create_subscription(ValveCommand, "/actuator/command",
                                                         self._keep(self.commands), qos.COMMAND)
        self.node.create_subscription(ControllerStatus, "/controller/status", self._keep(self.statuses),
                                      qos.STATUS)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, qos.DIAGNOSTICS)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()
        self.origin_ns = (time.time_ns() // T_NS + 1) * T_NS
        self.next_ref = 0
        self.j = 0  # time index of the next state: stamp origin + j T
        self.sample = 0  # its sample number (may go backwards)

    def _keep(self, store):
        def keep(msg):
            with self.lock:
                store.append((time.monotonic(), msg))
        return keep

    def _on_diagnostics(self, msg):
        with self.lock:
            self.diagnostics.extend((time.monotonic(), s) for s in msg.status)

    def clear(self):
        with self.lock:
            self.commands.clear()
            self.statuses.clear()
            self.diagnostics.clear()

    def snapshot(self, store):
        with self.lock:
            return list(store)

    def stamp_ns(self, j: int) -> int:
        return self.origin_ns + j * T_NS

    def publish(self, sample: int | None = None, **fields) -> int:
        """Publish the next state (STATE with ``fields``) and the references ahead of it;
        return its stamp (ns). ``sample``: its number (default: the previous + 1)."""
        while self.next_ref <= self.j + LOOKAHEAD:
            self.ref_pub.publish(stamped(Reference(sample=self.next_ref, **REF), self.stamp_ns(self.next_ref)))
            self.next_ref += 1
        self.sample = self.sample if sample is None else sample
        stamp = self.stamp_ns(self.j)
        self.state_pub.publish(stamped(ActuatorState(sample=self.sample, **{**STATE, **fields}), stamp))
        self.j += 1
        self.sample += 1
        return stamp

    def answer(self, stamp: int) -> tuple[ValveCommand, ControllerStatus]:
        """The command and the status answering the state of ``stamp`` (waits for both)."""
        found = {}

        def both():  # the first of each: a watchdog trip may answer the same stamp later
            for key, store in (("c", self.commands), ("s", self.statuses)):
                for _, m in self.snapshot(store):
                    if stamp_ns(m.header.stamp) == stamp:
                        found[key] = m
                        break
            return len(found) == 2
        _wait(both, ANSWER_TIMEOUT, f"answer to the state stamped {stamp}")
        return found["c"], found["s"]

    def step(self, sample: int | None = None, **fields):
        return self.answer(self.publish(sample, **fields))

    def levels(self, name: str) -> list[tuple[float, DiagnosticStatus]]:
        return [(t, s) for t, s in self.snapshot(self.diagnostics) if s.name == name]

    def call(self, client, request, timeout=ANSWER_TIMEOUT):
        assert client.wait_for_service(timeout_sec=START_TIMEOUT), client.srv_name
        future = client.call_async(request)
        _wait(future.done, timeout, f"response of {client.srv_name}")
        return future.result()

    def close(self):
        self.executor.shutdown()
        self._thread.join(timeout=5.0)
        self.node.destroy_node()


class Stream:
    """The harness's states at 1 kHz from a thread (absolute deadlines, no catch-up
    bursts), pausable; records each sample's publication time."""

    def __init__(self, harness: Harness, alternate: bool = False):
        self.h = harness
        self.alternate = alternate  # every other state MIRRORED: the law leaves the reaching phase
        self.published: list[tuple[float, int]] = []  # (time.monotonic() before publishing, stamp ns)
        self._run = threading.Event()
        self._idle = threading.Event()  # set by the loop while it does not publish
        self._idle.set()
        self._stop = False
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self):
        while not self._stop:
            if not self._run.wait(timeout=0.05):
                continue
            self._idle.clear()
            base, k = time.monotonic(), 0
            while self._run.is_set() and not self._stop:
                t = time.monotonic()  # before: the controller cannot have the state earlier
                fields = MIRRORED if self.alternate and len(self.published) % 2 else {}
                self.published.append((t, self.h.publish(**fields)))
                k += 1
                late = time.monotonic() - (base + k * T)
                if late > 3 * T:  # descheduled: go on from now rather than in a burst
                    base, k = time.monotonic(), 0
                elif late < 0:
                    time.sleep(-late)
            self._idle.set()

    def resume(self):
        self._run.set()

    def pause(self) -> tuple[float, int]:
        """Stop publishing; return the last sample's (publication time, stamp)."""
        self._run.clear()
        assert self._idle.wait(timeout=ANSWER_TIMEOUT)  # the loop finished the sample it was on
        return self.published[-1]

    def close(self):
        self._stop = True
        self._run.clear()
        self._thread.join(timeout=5.0)


@pytest.fixture(scope="module")
def harness():
    rclpy.init()
    h = Harness()
    yield h
    h.close()
    rclpy.try_shutdown()


class Controller:
    """A controller process with a unique node name, output to a file."""

    def __init__(self, harness: Harness, tmp_path: Path, *params: str):
        self.name = f"controller_f{os.getpid()}_{next(_COUNTER)}"
        self.diag_name = f"{self.name}: loop"
        self.out = tmp_path / f"{self.name}.out"
        argv = [str(BIN / "controller"), "--ros-args", "-r", f"__node:={self.name}"]
        for p in (*PAPER_PARAMETERS, *params):
            argv += ["-p", p]
        with open(self.out, "w") as f:
            self.proc = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         start_new_session=True)
        self.harness = h = harness
        deadline = time.monotonic() + START_TIMEOUT
        # Its subscriptions matched with the harness's publishers: no state is lost.
        while self.name not in h.node.get_node_names() or not (
                h.state_pub.get_subscription_count() and h.ref_pub.get_subscription_count()):
            assert self.proc.poll() is None, f"{self.name} exited {self.proc.returncode}:\n{self.log}"
            assert time.monotonic() < deadline, f"{self.name} not in the graph:\n{self.log}"
            time.sleep(0.05)

    def command_publishers(self) -> list:
        return [i for i in self.harness.node.get_publishers_info_by_topic("/actuator/command")
                if i.node_name == self.name]

    def wait_commanding(self):
        """Until its command publisher is matched with the harness's subscription."""
        _wait(lambda: self.harness.command_sub.get_publisher_count() > 0, START_TIMEOUT,
              f"command publisher of {self.name}")

    def wait_log(self, text: str):
        _wait(lambda: text in self.log, ANSWER_TIMEOUT, f"{text!r} in the log of {self.name}")

    @property
    def log(self) -> str:
        return self.out.read_text(errors="replace")

    def stop(self) -> int:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(timeout=20.0)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        return self.proc.returncode


@pytest.fixture
def start(harness, tmp_path):
    procs = []

    def _start(*params):
        harness.clear()
        c = Controller(harness, tmp_path, *params)
        procs.append(c)
        return c
    yield _start
    for c in procs:
        rc = c.stop()
        assert rc == 0, c.log
        assert "Traceback" not in c.log, c.log


def _within_limits(commands):
    for _, c in commands:
        assert math.isfinite(c.u_p) and math.isfinite(c.u_n), c
        assert abs(c.u_p) <= U_MAX and abs(c.u_n) <= U_MAX, c


# -- invalid states --------------------------------------------------------------------------
BAD_STATES = [(f, v) for f in STATE for v in (math.nan, math.inf, -math.inf)] + [
    ("pressure_p", 0.0), ("pressure_p", -1e5), ("pressure_p", 1e9),
    ("pressure_n", 0.0), ("pressure_n", -1e5), ("pressure_n", 1e9),
    ("position", 0.3), ("position", -0.27), ("velocity", 50.0), ("velocity", -4.0),
]


def test_invalid_states_never_reach_the_command(harness, start):
    ctl = start("state_timeout:=1.0")  # answers are awaited one by one: no watchdog trip meanwhile
    ctl.wait_commanding()
    law = _law()
    c, s = harness.step()
    assert s.fault == ControllerStatus.FAULT_NONE and s.phase == PHASE_REACHING
    assert (c.u_p, c.u_n) == (law.u_p, law.u_n)

    def faults_then_recovers(expected, sample=None, back=None, **fields):
        """``back``: the faulty state's ``sample`` that many below the next one."""
        harness.step(**MIRRORED)
        c, s = harness.step()
        assert s.phase == ControllerStatus.PHASE_CONVERGING  # out of the reaching phase before the fault
        c, s = harness.step(harness.sample - back if back is not None else sample, **fields)
        assert (c.sample, s.sample) == (harness.sample - 1, harness.sample - 1)
        assert (c.u_p, c.u_n) == (0.0, 0.0), (fields, c)
        assert s.phase == ControllerStatus.PHASE_FAULT and s.fault == expected, (fields, FAULT[s.fault])
        for k in range(3):
            c, s = harness.step()
            assert s.fault == ControllerStatus.FAULT_NONE, (fields, FAULT[s.fault])
            assert (c.u_p, c.u_n) == (law.u_p, law.u_n)
            if k == 0:
                assert s.phase == PHASE_REACHING

    for field, value in BAD_STATES:
        faults_then_recovers(ControllerStatus.FAULT_INVALID_STATE, **{field: value})
    faults_then_recovers(ControllerStatus.FAULT_SAMPLE_ORDER, back=5)  # backwards
    faults_then_recovers(ControllerStatus.FAULT_SAMPLE_ORDER, back=1)  # repeated
    faults_then_recovers(ControllerStatus.FAULT_SAMPLE_ORDER, sample=0)  # a restarted driver
    # The same state twice (same sample and stamp): answered once, no fault, no retraction.
    stamp = harness.publish()
    harness.answer(stamp)
    harness.state_pub.publish(stamped(ActuatorState(sample=harness.sample - 1, **STATE), stamp))
    c, s = harness.step()
    assert s.fault == ControllerStatus.FAULT_NONE and (c.u_p, c.u_n) == (law.u_p, law.u_n)
    assert [stamp_ns(m.header.stamp) for _, m in harness.snapshot(harness.commands)].count(stamp) == 1
    commands = harness.snapshot(harness.commands)
    assert len(commands) >= 4 * len(BAD_STATES)
    _within_limits(commands)


# -- the state watchdog ----------------------------------------------------------------------
def _answered_fraction(harness, published) -> float:
    stamps = {stamp_ns(c.header.stamp) for _, c in harness.snapshot(harness.commands)}
    return sum(stamp in stamps for _, stamp in published) / max(len(published), 1)


def test_state_watchdog_trips_and_recovers(harness, start):
    ctl = start()
    ctl.wait_commanding()
    stream = Stream(harness, alternate=True)
    try:
        stream.resume()
        time.sleep(1.0)
        before = list(stream.published)
        t_last, stamp_last = stream.pause()
        # The alternating states took the law past its reaching phase before the stop.
        assert any(s.phase == ControllerStatus.PHASE_HOLDING for _, s in harness.snapshot(harness.statuses))

        # The trip answers the last state before the stop, with the safe command.
        def trip():
            return [(t, s) for t, s in harness.snapshot(harness.statuses)
                    if stamp_ns(s.header.stamp) == stamp_last and s.fault == ControllerStatus.FAULT_NO_STATE]
        time.sleep(0.05)  # the 50 ms stop
        # A controller stalled for most of it would see the next state before its deadline
        # and never trip: the stop then lasts until the trip is seen (the bound is not
        # judged on such a run, see below).
        stretched = not trip()
        _wait(trip, ANSWER_TIMEOUT, "FAULT_NO_STATE status answering the last state before the stop")
        stream.resume()
        t_trip, s_trip = trip()[0]
        assert s_trip.phase == ControllerStatus.PHASE_FAULT
        safe = [c for _, c in harness.snapshot(harness.commands)
                if stamp_ns(c.header.stamp) == stamp_last and (c.u_p, c.u_n) == (0.0, 0.0)]
        assert len(safe) == 1  # once per trip
        delay = t_trip - t_last
        assert delay > STATE_TIMEOUT  # never before the timeout (the status left after the deadline)
        # Law outputs again after the stop, the first of them in the reaching phase.
        def after():
            return [s for _, s in harness.snapshot(harness.statuses) if stamp_ns(s.header.stamp) > stamp_last]
        _wait(lambda: sum(s.fault == ControllerStatus.FAULT_NONE for s in after()) > 100, ANSWER_TIMEOUT,
              "100 law outputs after the stop")
        assert next(s for s in after() if s.fault == ControllerStatus.FAULT_NONE).phase == PHASE_REACHING
        held = _answered_fraction(harness, before)
        gaps = [b[0] - a[0] for a, b in zip(before[-200:], before[-199:])]
        print(f"watchdog: trip {delay * 1e3:.2f} ms after the last state (timeout {STATE_TIMEOUT * 1e3:g} ms); "
              f"answered {100 * held:.1f} % of the streamed states; stream's largest gap "
              f"{max(gaps) * 1e3:.2f} ms")

        # A stop long enough for a diagnostics report to fall inside it: ERROR, then back.
        stream.pause()
        _wait(lambda: any(s.level == DiagnosticStatus.ERROR and "no_state" in s.message
                          for _, s in harness.levels(ctl.diag_name)), DIAG_TIMEOUT, "diagnostics ERROR (no_state)")
        t_resume = time.monotonic()
        stream.resume()
        _wait(lambda: any(t > t_resume + 0.2 and s.level in (DiagnosticStatus.OK, DiagnosticStatus.WARN)
                          for t, s in harness.levels(ctl.diag_name)), DIAG_TIMEOUT, "diagnostics OK/WARN again")
        values = {kv.key: kv.value for kv in harness.levels(ctl.diag_name)[-1][1].values}
        assert values["watchdog"] == "on" and float(values["faults_no_state"]) >= 2
        assert values["lifecycle_state"] == "active"
        silence = float(values["last_trip_silence_ms"]) * 1e-3  # the controller's own, at the long stop's trip
        assert silence > STATE_TIMEOUT
        print(f"watchdog: the controller's silence at its trip {silence * 1e3:.2f} ms")
    finally:
        stream.close()
    _within_limits(harness.snapshot(harness.commands))
    if held < HELD or max(gaps) > STATE_TIMEOUT or stretched:  # (a gap that long: the harness stalled)
        pytest.skip(f"the machine did not hold 1 kHz (answered {100 * held:.0f} % of the states, stream gap "
                    f"{max(gaps) * 1e3:.1f} ms, trip after the 50 ms stop: {stretched}): trip bound not "
                    f"checked ({delay * 1e3:.1f} ms)")
    assert delay < STATE_TIMEOUT + TRIP_SLACK
    assert silence < STATE_TIMEOUT + TRIP_SLACK  # the controller's own view: the wake-up alone


def test_a_controller_behind_its_stream_takes_the_references_first(harness, start):
    """A backlog of references beside the newest state, twice. (1) States and references
    flow before the controller starts, as a hardware driver's do: its subscriptions
    queue the reference's transient-local history and all that came during configure
    and activation. (2) The controller SIGSTOPped for longer than the look-ahead: the
    newest state's reference is queued behind it. The loop serves the state first, and
    must take the queued references before it answers: every answer is the law's, none
    the safe command for want of a reference. (Before, (1) answered the first state so
    and held the loop 5-8 ms taking the backlog after it: a trip of the driver's
    watchdog on the launch's hardware path.)"""
    stream = Stream(harness)
    try:
        stream.resume()
        time.sleep(0.3)  # more than the reference's history depth of samples
        ctl = start()
        _wait(lambda: len(harness.snapshot(harness.statuses)) >= 200, START_TIMEOUT, "200 statuses")
        os.kill(ctl.proc.pid, signal.SIGSTOP)
        stop = time.monotonic()
        time.sleep(2 * LOOKAHEAD * T)
        os.kill(ctl.proc.pid, signal.SIGCONT)
        stopped_s = time.monotonic() - stop
        stopped = len(harness.snapshot(harness.statuses))
        _wait(lambda: len(harness.snapshot(harness.statuses)) >= stopped + 200, ANSWER_TIMEOUT,
              "200 statuses after the stop")
    finally:
        stream.close()
    statuses = [s for _, s in harness.snapshot(harness.statuses)]
    if stopped_s > MAX_BACKLOG_STOP:
        pytest.skip(f"the test process kept the controller stopped {stopped_s * 1e3:.0f} ms: more than its "
                    f"shared-memory port queues, whose overflow is resent on the next heartbeat")
    assert not [s.sample for s in statuses if s.fault == ControllerStatus.FAULT_NO_REFERENCE], ctl.log
    assert "no reference for this instant" not in ctl.log, ctl.log
    _within_limits(harness.snapshot(harness.commands))


# -- lifecycle -------------------------------------------------------------------------------
def test_lifecycle_commands_only_while_active(harness, start):
    ctl = start("autostart:=false")
    assert ctl.command_publishers() == []  # unconfigured: no command publisher at all
    _wait(lambda: any(s.level == DiagnosticStatus.OK and s.message.startswith("unconfigured")
                      for _, s in harness.levels(ctl.diag_name)), DIAG_TIMEOUT, "diagnostics 'unconfigured'")
    client = harness.node.create_client(ChangeState, f"/{ctl.name}/change_state")
    stream = Stream(harness)
    try:
        stream.resume()
        time.sleep(0.5)
        assert harness.snapshot(harness.commands) == []

        def change(transition):
            return harness.call(client, ChangeState.Request(transition=Transition(id=transition))).success

        assert change(Transition.TRANSITION_CONFIGURE)
        ctl.wait_commanding()
        t_configured = time.monotonic()
        _wait(lambda: sum(t > t_configured for t, _ in stream.published) > 200, ANSWER_TIMEOUT,
              "states streamed while inactive")
        time.sleep(0.1)  # (answers to them would be in flight)
        assert harness.snapshot(harness.commands) == []  # inactive: still nothing
        assert change(Transition.TRANSITION_ACTIVATE)
        _wait(lambda: len(harness.snapshot(harness.commands)) > 100, ANSWER_TIMEOUT, "commands while active")
        assert change(Transition.TRANSITION_DEACTIVATE)
        t_deactivated = time.monotonic()
        _wait(lambda: sum(t > t_deactivated for t, _ in stream.published) > 200, ANSWER_TIMEOUT,
              "states streamed after the deactivation")
        time.sleep(0.1)  # (answers to them would be in flight)
        commands = harness.snapshot(harness.commands)
        statuses = [s for _, s in harness.snapshot(harness.statuses)]
    finally:
        stream.close()
        harness.node.destroy_client(client)
    inactive = [i for i, s in enumerate(statuses) if s.fault == ControllerStatus.FAULT_INACTIVE]
    assert inactive == [len(statuses) - 1], "one FAULT_INACTIVE status, the last one"
    last = commands[-1][1]  # nothing after it while 200 more states came
    assert (last.u_p, last.u_n) == (0.0, 0.0) and last.sample == statuses[-1].sample
    _within_limits(commands)


# -- parameters at run time ----------------------------------------------------------------------
def test_parameters_at_run_time(harness, start):
    ctl = start("state_timeout:=1.0")
    ctl.wait_commanding()
    params = AsyncParameterClient(harness.node, ctl.name)
    assert params.wait_for_services(timeout_sec=START_TIMEOUT)

    def set_(name, value):
        future = params.set_parameters([Parameter(name, value=value)])
        _wait(future.done, ANSWER_TIMEOUT, f"set_parameters {name}")
        return future.result().results[0]

    def get(name):
        future = params.get_parameters([name])
        _wait(future.done, ANSWER_TIMEOUT, f"get_parameters {name}")
        return parameter_value_to_python(future.result().values[0])

    old = _law()
    c, _ = harness.step()
    assert (c.u_p, c.u_n) == (old.u_p, old.u_n)
    for value in (-1.0, 2e9):
        r = set_("alpha", value)
        assert not r.successful and "alpha" in r.reason and "1e-06" in r.reason and "1000000000" in r.reason, r
    assert get("alpha") == PAPER_LAW["alpha"]
    c, _ = harness.step()
    assert (c.u_p, c.u_n) == (old.u_p, old.u_n)  # the old gain still in force

    r = set_("mode", "mimo")
    assert not r.successful and "mode" in r.reason and "read-only" in r.reason, r
    r = set_("state_timeout", 0.0015)  # within the spec's range, below 2 sampling periods
    assert not r.successful and "state_timeout" in r.reason and "0.002" in r.reason, r
    r = set_("pressure_max", 4e4)  # below pressure_min
    assert not r.successful and "pressure_max" in r.reason and "pressure_min" in r.reason, r

    assert set_("alpha", 100.0).successful
    assert get("alpha") == 100.0
    new = _law(alpha=100.0)
    assert new.u_p != old.u_p and not new.saturated
    c, s = harness.step()
    assert (c.u_p, c.u_n) == (new.u_p, new.u_n) and s.fault == ControllerStatus.FAULT_NONE
    # A bound tightened at run time applies from the next state.
    assert set_("pressure_max", 2.7e5).successful
    _, s = harness.step()
    assert s.fault == ControllerStatus.FAULT_INVALID_STATE  # pressure_p 2.85e5 Pa now above it
    ctl.wait_log("set: alpha=100.0")


# -- a second publisher on /actuator/command ------------------------------------------------------
def test_foreign_command_publisher_is_reported(harness, start):
    ctl = start()
    ctl.wait_commanding()
    _wait(lambda: harness.levels(ctl.diag_name), DIAG_TIMEOUT, "diagnostics")
    assert all("other publishers" not in s.message for _, s in harness.levels(ctl.diag_name))
    foreign_name = f"_hosm_foreign_{os.getpid()}"
    foreign = rclpy.create_node(foreign_name)
    pub = foreign.create_publisher(ValveCommand, "/actuator/command", qos.COMMAND)
    t0 = time.monotonic()
    try:
        def named():
            return [(t, s) for t, s in harness.levels(ctl.diag_name)
                    if t > t0 and s.level == DiagnosticStatus.ERROR and foreign_name in s.message]
        _wait(named, DIAG_TIMEOUT, f"diagnostics ERROR naming {foreign_name}")
        print(f"foreign publisher reported {named()[0][0] - t0:.2f} s after it was created")
        values = {kv.key: kv.value for kv in named()[0][1].values}
        assert foreign_name in values["foreign_command_publishers"]
    finally:
        foreign.destroy_publisher(pub)
        foreign.destroy_node()
    t1 = time.monotonic()
    _wait(lambda: any(t > t1 and foreign_name not in s.message for t, s in harness.levels(ctl.diag_name)),
          DIAG_TIMEOUT, "diagnostics without the foreign publisher")
    ctl.wait_log(f"other publishers on /actuator/command: /{foreign_name}")


# -- recovery, in-process ------------------------------------------------------------------------
def _moving_state(sample, stamp_ns, k):
    """A carriage accelerating at 2 m/s^2: a velocity difference across a gap is not 0."""
    m = ActuatorState(sample=sample, position=-0.1 + 1e-6 * k * k, velocity=2e-3 * k,
                      pressure_p=3e5, pressure_n=2.8e5)
    return stamped(m, stamp_ns)


@pytest.mark.parametrize("fault", ["watchdog", "nan", "backwards"])
def test_recovery_forgets_the_samples_before_the_fault(harness, fault):
    from hosm_ros.nodes.controller import Controller as Node

    node = Node(parameter_overrides=[Parameter("state_timeout", value=0.002),
                                     *(Parameter(name, value=value) for name, value in PAPER_LAW.items())])
    try:
        node.command_pub, node.status_pub = commands, statuses = Capture(), Capture()
        origin = 7_000_000_000
        refs = {k: stamped(Reference(sample=k, **REF), origin + k * T_NS) for k in range(120)}
        for ref in refs.values():
            node._on_reference(ref)
        for k in range(20):
            node._on_state(_moving_state(k, origin + k * T_NS, k))
        if fault == "watchdog":
            time.sleep(0.01)
            node._watchdog()
            gap, sample0 = 40, 60  # the stream resumes 40 samples later
        elif fault == "nan":
            node._on_state(stamped(ActuatorState(sample=20, position=math.nan, pressure_p=3e5, pressure_n=2.8e5),
                                  origin + 20 * T_NS))
            gap, sample0 = 40, 60
        else:
            gap, sample0 = 40, 3  # a restarted driver: its counter starts low again
            node._on_state(_moving_state(2, origin + 40 * T_NS, 40))
        assert statuses.messages[20].phase == ControllerStatus.PHASE_FAULT
        assert (commands.messages[20].u_p, commands.messages[20].u_n) == (0.0, 0.0)
        first = len(statuses.messages)

        # A fresh core fed the same samples from the recovery on, at the same law times.
        fresh = SlidingModeController(ControllerParams(**PAPER_LAW), fit_nominal_model(PlantParams()),
                                      load_gain_table(config_file("gains_default.csv")))
        continued = copy.deepcopy(node.core)  # what no reset would give: the derivative across the gap
        for i, k in enumerate(range(gap + 1, gap + 40)):
            state = _moving_state(sample0 + i, origin + k * T_NS, k)
            node._on_state(state)
            ref = SimpleNamespace(velocity=0.0, acceleration=0.0, jerk=0.0, pressure_p_rate=0.0, **REF)
            expected = fresh.update(k * T, state, ref)
            s, c = statuses.messages[first + i], commands.messages[first + i]
            assert s.fault == ControllerStatus.FAULT_NONE
            assert (c.u_p, c.u_n, s.phase, s.sigma_ddot, s.surface) == (
                expected.u_p, expected.u_n, expected.phase, expected.sigma_ddot, expected.surface)
            assert abs(c.u_p) <= U_MAX and abs(c.u_n) <= U_MAX
            if i == 0:
                assert s.phase == PHASE_REACHING and s.sigma_ddot == 0.0
                assert continued.update(k * T, state, ref).sigma_ddot != 0.0  # the comparison has teeth
    finally:
        node.destroy_node()
