"""The driver side under faults, on running processes (``plant_simulator``, ``hardware_driver``).

(a) kill -9 the controller of a real-time graph mid-run: the simulator's valves go to the
    safe command within the stated bound (from its own record, cross-checked on
    ``/plant/truth``), stay there while no controller runs; a restarted controller takes
    the loop back, within +-10 V, and tracking resumes.
(b) NaN, +-Inf and +-10.5 V commands: rejected and counted; the plant never got them.
(c) A second publisher on ``/actuator/command``: both receivers' ``/diagnostics`` go ERROR
    naming it.
(d) ``hardware_driver`` as a managed node: nothing reaches the board unconfigured, only the
    safe command while inactive, commands while active, the safe command after deactivate.
(e) ``set_parameters`` at run time: ``command_timeout`` below ``sampling_period`` refused
    with a reason naming it (old value kept), a valid one accepted and in force.

Every ROS process runs with the environment of conftest.py (LOCALHOST discovery, this
run's domain); UDP stays on 127.0.0.1, on ports the kernel reports free.
"""

import json
import math
import os
import re
import signal
import time

import numpy as np
import pytest

from messages import stamp_ns
from test_hardware_driver import (
    BIN, RT_NODE, RT_PRIORITY, RT_RECORDER, RT_REFERENCE, START_TIMEOUT, Proc, driver_args, driver_summary,
    fake_daq_args, free_udp_ports, stop_all, stop_recorder_last,
)

T = 0.001  # s, the sampling period of every node here
COMMAND_TIMEOUT = 0.005  # s, the driver side's default
U_MAX = 10.0  # V
# The bound of docs/hardware-contract.md for the simulator: its substeps are on the
# wall-clock grid and a command applies from its reception stamp, so the safe command
# applies at the first substep boundary after command_timeout (at most T/substeps =
# 0.2 ms late) whatever the machine's load; one period is the documented bound.
SIM_SAFE_BOUND = COMMAND_TIMEOUT + T
DIAGNOSTICS_WITHIN = 5.0  # s: the 1 Hz report plus discovery of the new publisher on a busy machine
HELD_REAL_TIME = 0.9  # share of the periods closed below which tracking is not judged
TRACKING_ERROR = 5e-3  # m, after recovery (test_graph.py's real-time bound)
RECOVERY = 1.5  # s after the restarted controller's first law output: reaching phase and settling


def _simulator_summary(log):
    """The counts of ``plant_simulator``'s real-time summary line."""
    line = re.search(r'\[plant_simulator\]: summary: (.*)', log)
    assert line, log
    text = line.group(1)
    numbers = {'answered': r'answered in period (\d+)', 'late': r'late (\d+)', 'missing': r'missing (\d+)',
               'retracted': r'retracted (\d+)', 'ignored': r'ignored (\d+)', 'ahead': r'ahead (\d+)',
               'rejected': r'rejected (\d+)', 'timeouts': r'watchdog timeouts (\d+)',
               'published': r'of the (\d+)\s+published'}
    out = {k: int(re.search(p, text).group(1)) for k, p in numbers.items()}
    silence = re.search(r'silence before each: min ([\d.]+) / max ([\d.]+) / last ([\d.]+) ms', text)
    out['silence_ms'] = dict(zip(('min', 'max', 'last'), map(float, silence.groups()))) if silence else None
    out['text'] = text
    return out


def _spin_until(executor, predicate, timeout, what=''):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f'timed out after {timeout} s waiting for {what}'
        executor.spin_once(timeout_sec=0.01)


def _is_error(level):
    """A DiagnosticStatus level is ERROR (bytes from rclpy, an int from the bag reader)."""
    return level in (b'\x02', 2)


def _values(status):
    return {kv.key: kv.value for kv in status.values}


class Diagnostics:
    """The /diagnostics statuses a node of this process receives, by status name."""

    def __init__(self, node):
        from diagnostic_msgs.msg import DiagnosticArray
        from hosm_ros import qos
        self.node = node
        self.received = []  # (monotonic s, status)
        self.sub = node.create_subscription(DiagnosticArray, '/diagnostics', self._on, qos.DIAGNOSTICS)

    def _on(self, msg):
        now = time.monotonic()
        self.received.extend((now, s) for s in msg.status)

    def latest(self, name, since=0.0):
        found = [s for t, s in self.received if s.name == name and t >= since]
        return found[-1] if found else None

    def wait(self, executor, name, predicate, timeout, since=0.0):
        """The first status of ``name`` received after ``since`` for which ``predicate`` holds."""
        deadline = time.monotonic() + timeout
        seen = 0
        while True:
            matching = [(t, s) for t, s in self.received[seen:] if s.name == name and t >= since]
            seen = len(self.received)
            for t, s in matching:
                if predicate(s):
                    return t, s
            last = self.latest(name)
            assert time.monotonic() < deadline, (
                f'{name}: no matching status within {timeout} s; last: '
                f'{(last.level, last.message, _values(last)) if last else None}')
            executor.spin_once(timeout_sec=0.02)

    def destroy(self):
        self.node.destroy_subscription(self.sub)


def _call(node, executor, service_type, name, request, timeout=15.0):
    client = node.create_client(service_type, name)
    try:
        assert client.wait_for_service(timeout_sec=timeout), f'no service {name}'
        future = client.call_async(request)
        _spin_until(executor, future.done, timeout, name)
        return future.result()
    finally:
        node.destroy_client(client)


def _set_parameter(node, executor, target, name, value):
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter
    request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
    return _call(node, executor, SetParameters, f'/{target}/set_parameters', request).results[0]


def _get_parameter(node, executor, target, name):
    from rcl_interfaces.srv import GetParameters
    from rclpy.parameter import parameter_value_to_python
    response = _call(node, executor, GetParameters, f'/{target}/get_parameters', GetParameters.Request(names=[name]))
    return parameter_value_to_python(response.values[0])


def _change_state(node, executor, target, label):
    from lifecycle_msgs.srv import ChangeState
    request = ChangeState.Request()
    request.transition.label = label
    return _call(node, executor, ChangeState, f'/{target}/change_state', request).success


def _lifecycle_state(node, executor, target):
    from lifecycle_msgs.srv import GetState
    return _call(node, executor, GetState, f'/{target}/get_state', GetState.Request()).current_state.label


def _simulator(tmp, env, *params, name='plant_simulator'):
    """The simulator with the paper's plant: no valve lag, so /plant/truth's applied
    voltages are the commands the plant got (the bench preset shows its spools), and no
    transport delay."""
    args = [str(BIN / 'plant_simulator'), '--ros-args', '-p', 'plant:=paper']
    for p in params:
        args += ['-p', p]
    return Proc(name, args, tmp, env)


# --- (a) kill the controller --------------------------------------------------------------------

KILL_AFTER = r'progress sample=([3-9]\d{3}|\d{5,})\b'  # 3 s: in the middle rest at +125 mm
AFTER_RESUME = 4.0  # s of run after the restarted controller's first command
# The restarted controller answers with the safe command (FAULT_NO_REFERENCE) until its
# references arrive: measured up to 1.6 s after its first answer here. A participant
# started after a kill -9 is matched at once but gets no data for 1-2 s (Fast DDS 2.14,
# eProsima/Fast-DDS#5053; measured in test_bag_tools' kill test).
MIN_TAIL = 0.5  # s of law output after RECOVERY for the tracking to be judged


def test_killed_controller_gives_the_safe_state_and_a_restart_takes_over(tmp_path):
    from hosm_ros.bag.reader import read_bag
    env = dict(os.environ)
    bag = tmp_path / 'kill.mcap'
    procs = []
    # A long middle rest: the restarted controller takes the load back at +125 mm.
    reference_args = ['-p', 'rest_initial:=1.0', '-p', 'rest_middle:=60.0']
    try:
        procs.append(recorder := Proc('recorder', [str(BIN / 'bag_recorder'), '--ros-args', '-p',
                                                   f'path:={bag}', *RT_RECORDER], tmp_path, env))
        procs.append(controller := Proc('controller', [str(BIN / 'controller'), '--ros-args', *RT_NODE],
                                        tmp_path, env))
        procs.append(Proc('reference', [str(BIN / 'reference'), '--ros-args', *reference_args, *RT_REFERENCE],
                          tmp_path, env))
        controller.wait_for(r'gain table')
        for pattern in (r'/actuator/command: recording', r'/reference: recording'):
            recorder.wait_for(pattern)
        procs.append(sim := _simulator(tmp_path, env, 'wait_for_subscribers:=3', 'graph_timeout:=60.0',
                                       'progress_period:=0.2', f'realtime_priority:={RT_PRIORITY}'))
        sim.wait_for(KILL_AFTER, timeout=START_TIMEOUT + 30)
        os.killpg(controller.proc.pid, signal.SIGKILL)
        controller.proc.wait()
        killed, offset = time.monotonic(), len(sim.log)
        procs.append(restarted := Proc('controller_restarted', [str(BIN / 'controller'), '--ros-args', *RT_NODE],
                                       tmp_path, env))
        deadline = killed + START_TIMEOUT + 30
        while 'commands resumed' not in sim.log[offset:]:  # (an earlier stall may have logged one)
            assert sim.proc.poll() is None and time.monotonic() < deadline, sim.log[offset:] + restarted.log
            time.sleep(0.05)
        dead = time.monotonic() - killed
        resumed = int(re.search(r'commands resumed \(sample (\d+)\)', sim.log[offset:]).group(1))
        time.sleep(AFTER_RESUME)
        codes = {'plant_simulator': sim.stop()}
        stop_recorder_last(procs, recorder, bag)
    finally:
        stop_all(procs)
    assert codes['plant_simulator'] == 0, sim.log
    assert 'Traceback' not in restarted.log, restarted.log
    s = _simulator_summary(sim.log)
    print(f'\nplant_simulator {s["text"]}\ncontroller dead for {dead:.1f} s')
    data = read_bag(bag, ['/actuator/command', '/plant/truth', '/reference', '/diagnostics',
                          '/controller/status'])
    commands, truth = data['/actuator/command'], data['/plant/truth']

    # Nothing out of range was commanded, nothing out of range or non-finite reached the plant.
    u = np.array([(c.u_p, c.u_n) for c in commands])
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= U_MAX), u[~np.isfinite(u).all(axis=1)]
    applied = np.array([(g.u_p_applied, g.u_n_applied) for g in truth])
    assert np.all(np.isfinite(applied)) and np.all(np.abs(applied) <= U_MAX)

    # The kill: the widest gap in the commanded samples.
    samples = np.array([c.sample for c in commands])
    gap = int(np.argmax(np.diff(samples)))
    last, first = int(samples[gap]), int(samples[gap + 1])
    assert (first - last) * T > 1.0, (last, first)  # a restart takes seconds

    # The simulator's own record: the trip after the kill, from its diagnostics (the first
    # ERROR "safe state" report; last_trip_silence_ms is that trip's silence). Its command
    # in force is the killed controller's last one: at or after the last one recorded
    # (the recorder, below the loop's priority, may have lost the last few on a loaded
    # machine), before the restart's first.
    statuses = [s_ for d in data['/diagnostics'] for s_ in d.status if s_.name == 'plant_simulator: loop']
    tripped = [st for st in statuses if _is_error(st.level) and 'safe state' in st.message
               and last - 5 <= int(_values(st)['in_force_sample']) < first]
    assert tripped, [(st.level, st.message) for st in statuses]
    # The 1 Hz report went out during the run (half of them recorded at least: the
    # recorder's losses again).
    wall = float(re.search(r'in ([\d.]+) s wall', s['text']).group(1))
    assert len(statuses) >= wall / 2, (len(statuses), wall)
    # The kill's trip is the last one before the restart (an earlier one is a stall of the
    # loop's, its silence the stall's: 56 ms once, 2026-12-24); its reports, from then to
    # the restart, give its silence.
    # The bound is on the driver's live time: a stall of its own within the silence holds the
    # command (issue 12's rule; the watchdog reports the part of the silence that was its
    # stalls). Once, the kill came just before the kernel's once-a-second real-time stop of
    # the simulator: 70.2 ms of silence, 65.1 of them its own stalls (2026-12-24). Then only
    # the simulator's own count says how long it stood still, and the valves' 0 V below is
    # checked from its reported silence on, not timed independently against the bound.
    values = _values(tripped[-1])
    silence = float(values['last_trip_silence_ms']) * 1e-3
    stalled = float(values['last_trip_stalled_ms']) * 1e-3
    print(f'safe state {silence * 1e3:.3f} ms after the last command, {stalled * 1e3:.3f} ms of it the '
          f'simulator\'s own stalls (bound {SIM_SAFE_BOUND * 1e3:g} ms of live time)')
    assert COMMAND_TIMEOUT < silence - stalled <= SIM_SAFE_BOUND
    timed_against_bound = stalled == 0.0
    # never early, at any trip (the summary rounds to 0.01 ms; the watchdog trips strictly after)
    assert s['silence_ms']['min'] >= COMMAND_TIMEOUT * 1e3, s['text']
    # Cross-check on /plant/truth: the valves held the safe command from a few periods
    # after the last command (never earlier than command_timeout) until the restart.
    by_sample = {g.sample: (g.u_p_applied, g.u_n_applied) for g in truth}
    after = [k for k in sorted(by_sample) if last < k <= first]
    safe_from = next(k for k in after if by_sample[k] == (0.0, 0.0))
    if s['timeouts'] == 1:
        assert (safe_from - last) * T >= COMMAND_TIMEOUT, (last, safe_from)
    else:
        # Other trips than the kill's: the machine stalled the loop past the watchdog too
        # (the simulator's own overruns), and one may have put the valves at 0 V before the
        # kill's silence did; the never-early check above holds at every trip regardless.
        print(f'{s["timeouts"]} watchdog trips in the run (the machine stalled it): safe state at sample '
              f'{safe_from}, {safe_from - last} after the last command, not timed against the kill')
    # From the kill's trip to the restart. The kill's is the last trip before the restart:
    # its command in force is the killed controller's last one applied. (An earlier trip of
    # a stalled loop was followed by more of its commands, some of which the recorder, below
    # the loop's priority, may have lost: from that one, the valves did not stay at 0 V,
    # 2026-12-24, a run with 6 trips.) The valves are at 0 V from that command's sample plus
    # the bound (the simulator stalled in the silence: its reported silence), until the first
    # command the simulator applied from the new controller (its log; the recorder may get
    # the new controller's messages seconds later, as a participant that outlived a kill -9
    # did here: 1.7 s after the simulator).
    killed_last = max(int(_values(st)['in_force_sample']) for st in tripped)
    # + the command's own period and rounding
    onset = killed_last + math.ceil((SIM_SAFE_BOUND if timed_against_bound else silence) / T) + 2
    held = [k for k in after if onset <= k <= resumed]
    assert held and all(by_sample[k] == (0.0, 0.0) for k in held), 'the safe state did not hold'
    # The restarted controller's law takes the valves back: from the first of its law answers
    # that ten more follow within 20 samples (its first answers are safe ones until its
    # reference subscription has matched, and a stall may cut the first law answers short:
    # once the loop stopped for 0.34 s as the new controller joined, and its state stream
    # resumed 245 samples on, 2026-12-24).
    law = [st.sample for st in data['/controller/status'] if st.sample >= first and st.fault == 0]
    law_from = next((k for i, k in enumerate(law) if i + 10 < len(law) and law[i + 10] - k <= 20), None)
    assert law_from is not None, f'no run of law answers after the restart: {law[:50]}'
    assert any(by_sample.get(k, (0.0, 0.0)) != (0.0, 0.0) for k in range(law_from + 1, law_from + 100)), \
        'the restarted controller did not take the valves back'
    # The restart: the simulator left the safe state and says so on /diagnostics. (It may
    # still report ERROR: the killed controller's publisher stays in the graph until its
    # DDS lease expires, and two publishers named /controller are two publishers.)
    assert s['timeouts'] >= 1 and s['rejected'] == 0, s['text']
    later = statuses[next(i for i, st in enumerate(statuses) if st is tripped[0]):]
    assert any('safe state' not in st.message for st in later), [(st.level, st.message) for st in later]

    # Tracking after the restart, gated on the machine having held 1 kHz then.
    reference = {stamp_ns(r.header.stamp): r.position for r in data['/reference']}
    start = law_from + round(RECOVERY / T)
    tail = [g for g in truth if g.sample >= start]
    if len(tail) * T < MIN_TAIL:
        pytest.skip(f'the restarted controller got its references {(law_from - first) * T:.1f} s after its first '
                    f'answer: {len(tail) * T:.2f} s of run left after its recovery, tracking not judged')
    # The periods closed: commands recorded per period of the tail's span, not per truth
    # sample recorded (the recorder, below the loop, loses both on a loaded machine: a run
    # at 52 % in period once counted 1.2 answers per recorded state, 2026-12-24).
    end = tail[-1].sample
    answered = len({c.sample for c in commands if start <= c.sample <= end}) / (end - start + 1)
    errors = [abs(g.position - reference[stamp_ns(g.header.stamp)]) for g in tail if stamp_ns(g.header.stamp) in reference]
    print(f'after the restart: {100 * answered:.0f} % of the periods answered, max |error| '
          f'{max(errors, default=math.nan) * 1e3:.2f} mm from {RECOVERY:g} s after its first law output')
    if answered < HELD_REAL_TIME:
        pytest.skip(f'the machine did not hold 1 kHz after the restart ({100 * answered:.0f} % of the periods '
                    f'answered): tracking not judged')
    assert len(errors) > 0.9 * len(tail), (len(errors), len(tail))
    assert max(errors) < TRACKING_ERROR


# --- (a') stop the simulator itself ----------------------------------------------------------

STOP_AT = r'progress sample=(2[5-9]\d{2}|[3-9]\d{3}|\d{5,})\b'  # 2.5 s: in the middle rest at +125 mm
STOPPED = 0.020  # s between SIGSTOP and SIGCONT: four times command_timeout
AFTER_CONTINUE = 1.5  # s of run after SIGCONT
# s after the progress line that sets the stop off within which the stop falls: the
# line's period (0.2 s), the test's polling (0.05 s) and a loaded machine's delays
STOP_WITHIN = 1.0
# samples either side of the stop in which no 0 V the stop caused may reach the plant:
# its own effects (the retraction, catching up) come within command_timeout of the
# continue; a controller the machine holds up later is not the stop's
WINDOW = 50
# samples by which the state a command of the controller answers may precede the first
# truth sample that shows it: a command answering k shows first in truth k + 1 (the input
# of period k's last substep), k + 2 or later if it arrived in that substep or late (more
# than ~5 ms late, the watchdog trips first)
CONTROLLER_SAFE_LAG = 5
# the same for the controller's retraction when its states stop: it goes out
# state_timeout (5 ms) after the last state it answers arrived
RETRACTION_LAG = CONTROLLER_SAFE_LAG + 6


def test_stopped_simulator_holds_the_last_command(tmp_path):
    """SIGSTOP the simulator for 20 ms, then SIGCONT: its own stall, not the controller's
    silence. No 0 V the stop caused reaches the plant (the last command is held, and so
    is the retraction the controller's state watchdog sends meanwhile), no watchdog trip
    the stop caused, and the controller answers again (law output, no fault) once states
    come back."""
    from hosm_ros.bag.reader import read_bag
    from hosm_ros_msgs.msg import ControllerStatus
    env = dict(os.environ)
    bag = tmp_path / 'stop.mcap'
    procs = []
    reference_args = ['-p', 'rest_initial:=1.0', '-p', 'rest_middle:=60.0']
    try:
        procs.append(recorder := Proc('recorder', [str(BIN / 'bag_recorder'), '--ros-args', '-p',
                                                   f'path:={bag}', *RT_RECORDER], tmp_path, env))
        procs.append(controller := Proc('controller', [str(BIN / 'controller'), '--ros-args', *RT_NODE],
                                        tmp_path, env))
        procs.append(Proc('reference', [str(BIN / 'reference'), '--ros-args', *reference_args, *RT_REFERENCE],
                          tmp_path, env))
        controller.wait_for(r'gain table')
        for pattern in (r'/actuator/command: recording', r'/reference: recording'):
            recorder.wait_for(pattern)
        procs.append(sim := _simulator(tmp_path, env, 'wait_for_subscribers:=3', 'graph_timeout:=60.0',
                                       'progress_period:=0.2', f'realtime_priority:={RT_PRIORITY}'))
        reached = int(sim.wait_for(STOP_AT, timeout=START_TIMEOUT + 30).group(1))
        os.kill(sim.proc.pid, signal.SIGSTOP)
        stopped = time.monotonic()
        time.sleep(STOPPED)
        os.kill(sim.proc.pid, signal.SIGCONT)
        continued = time.monotonic()
        time.sleep(AFTER_CONTINUE)
        codes = {'plant_simulator': sim.stop()}
        stop_recorder_last(procs, recorder, bag)
    finally:
        stop_all(procs)
    assert codes['plant_simulator'] == 0, sim.log
    s = _simulator_summary(sim.log)
    print(f'\nstopped {1e3 * (continued - stopped):.1f} ms; plant_simulator {s["text"]}')
    stalls = int(re.search(r'own stalls (\d+)', s['text']).group(1))
    assert stalls >= 1, s['text']  # the simulator saw its stop
    # The stop did not trip the watchdog: a trip then would have followed a silence of
    # the whole stop. (A trip elsewhere is a controller the machine held up past 5 ms;
    # printed, and judged below only near the stop.)
    assert s['timeouts'] == 0 or s['silence_ms']['max'] < STOPPED * 1e3, s['text']
    if s['timeouts']:
        print(f'{s["timeouts"]} watchdog trips away from the stop (silences {s["silence_ms"]} ms): the machine '
              f'held the controller up')
    # The controller's state watchdog answered the silence with a retraction; held.
    assert 'no state for' in controller.log, controller.log
    assert int(re.search(r'held (\d+)', s['text']).group(1)) >= 1, s['text']
    data = read_bag(bag, ['/plant/truth', '/controller/status'])
    applied = [(g.sample, (g.u_p_applied, g.u_n_applied)) for g in data['/plant/truth']]
    # The stop is the widest gap in the published samples (skipped, not published late)
    # after the progress line that set it off: on a loaded machine the host may have
    # stopped the simulator for longer earlier (a stall of 31 samples at sample 2000 once
    # passed for the stop).
    samples = np.array([k for k, _ in applied])
    near = np.flatnonzero((samples[:-1] >= reached) & (samples[:-1] < reached + STOP_WITHIN / T))
    assert near.size, (reached, samples[-1])
    gap = int(near[np.argmax(np.diff(samples)[near])])
    before, after = int(samples[gap]), int(samples[gap + 1])
    assert (after - before) * T >= STOPPED * 0.9, (before, after)
    # No 0 V reached the plant from before the stop until well after it that the stop
    # caused: the last command was held through the stop, the retraction too, and the
    # controller's answers resumed.
    window = [(k, u) for k, u in applied if before - WINDOW <= k <= after + WINDOW]
    assert window, (before, after)
    status = data['/controller/status']
    unexplained = _unexplained_safe_runs(window, status, after)
    # A loaded machine may hold the controller up past command_timeout away from the stop
    # (the CI run on record: a 5.01 ms silence 48 samples after the continue): a trip of
    # its own, its silence shorter than the stop (asserted above). Each such trip may
    # explain one run of 0 V. The stop's own effects (a trip or an applied retraction
    # through it) would reach the first few states after it, which no trip of a live
    # controller can: its silence runs from the first of them (its 0 V shows 8 or more
    # samples later).
    assert len(unexplained) <= s['timeouts'] and not any(after <= k0 < after + 5 for k0, _ in unexplained), \
        f'0 V reached the plant at samples {unexplained} (stop after {before}, states again from {after}; ' \
        f'{s["timeouts"]} trips)'
    # The controller faulted (no state) and came back: law output for the samples after.
    # Its retraction may answer the sample before `before`: the stop can catch the
    # simulator in the middle of publishing `before` (state, then truth), which the
    # controller then gets only after the continue, its watchdog having answered the one
    # before (seen: statuses 2612 law, 2612 no_state, 2613 law, 2634 law). Its status
    # message says so, or its log does: the recorder, below the loop's priority, may lose
    # that one message on a loaded machine, and the log keeps at most one such warning a
    # second (an earlier stall's may have taken it).
    retracted = [st.sample for st in status if st.fault == ControllerStatus.FAULT_NO_STATE] + \
        [int(k) for k in re.findall(r'no state for [\d.]+ ms after sample (\d+)', controller.log)]
    assert any(before - 1 <= k <= after + 5 for k in retracted), \
        (before, after, retracted, [(st.sample, st.fault) for st in status if before - 3 <= st.sample <= after + 5])
    law = [st.sample for st in status if st.sample > after and st.fault == 0]
    assert law and law[0] < after + 50, (after, law[:5])


def _unexplained_safe_runs(applied, status, after):
    """The runs of 0 V in ``applied`` ((sample, (u_p, u_n)) in sample order; a run goes
    on across samples the recorder lost), as (first, last) samples, that no safe command
    of the controller's own explains: one answering a sample from ``CONTROLLER_SAFE_LAG``
    (``RETRACTION_LAG`` for a retraction) before the run's first to the one before it (a
    command answering k shows first in truth k + 1). Its faults of the state or the reference explain a run (a loaded
    machine can hold the reference up), and so does a retraction of a controller without
    states (``FAULT_NO_STATE``) answering a sample from ``after`` on (a controller held
    up after the stop: the simulator applies it). Not the stop's own retraction,
    answering a sample before ``after``: the simulator holds that one."""
    from hosm_ros_msgs.msg import ControllerStatus
    own = {st.sample: RETRACTION_LAG if st.fault == ControllerStatus.FAULT_NO_STATE else CONTROLLER_SAFE_LAG
           for st in status if st.fault != ControllerStatus.FAULT_NONE
           and (st.fault != ControllerStatus.FAULT_NO_STATE or st.sample >= after)}
    runs, zero = [], False
    for k, u in applied:
        if u != (0.0, 0.0):
            zero = False
        elif zero:
            runs[-1][1] = k
        else:
            runs.append([k, k])
            zero = True
    return [(k0, k1) for k0, k1 in runs if not any(k0 - lag <= k < k0 for k, lag in own.items())]


# --- (b) bad commands --------------------------------------------------------------------------

# by the stand-in's answer count: early in the second of the run, which a stand-in held up
# by a busy machine (it is the test process, at normal priority) still reaches
BAD = {20: (math.nan, 0.0), 40: (0.0, math.nan), 60: (math.inf, 0.0), 80: (0.0, -math.inf),
       100: (10.5, 0.0), 120: (0.0, -10.5)}


def test_simulator_rejects_bad_commands(node_executor, tmp_path):
    """A stand-in controller answers each state with 1 V / -1 V; before six of them, a
    bad command for the same sample. None reaches the plant; all are counted."""
    from hosm_ros_msgs.msg import ActuatorState, PlantTruth, ValveCommand
    from hosm_ros import qos
    node, executor = node_executor
    env = dict(os.environ)
    answered, applied = [], []
    pub = node.create_publisher(ValveCommand, '/actuator/command', qos.COMMAND)

    def on_state(state):
        if len(answered) in BAD:
            u_p, u_n = BAD[len(answered)]
            pub.publish(ValveCommand(header=state.header, sample=state.sample, u_p=u_p, u_n=u_n))
        pub.publish(ValveCommand(header=state.header, sample=state.sample, u_p=1.0, u_n=-1.0))
        answered.append(state.sample)

    subs = [node.create_subscription(ActuatorState, '/actuator/state', on_state, qos.STATE_LATEST),
            node.create_subscription(PlantTruth, '/plant/truth',
                                     lambda g: applied.append((g.u_p_applied, g.u_n_applied)), qos.TRUTH)]
    sim = _simulator(tmp_path, env, 'duration:=1.0', 'graph_timeout:=60.0', f'realtime_priority:={RT_PRIORITY}')
    try:
        deadline = time.monotonic() + START_TIMEOUT + 30
        while sim.proc.poll() is None:
            assert time.monotonic() < deadline, sim.log
            executor.spin_once(timeout_sec=0.01)
        for _ in range(50):
            executor.spin_once(timeout_sec=0.01)
    finally:
        sim.stop()
        for sub in subs:
            node.destroy_subscription(sub)
        node.destroy_publisher(pub)
    assert sim.proc.returncode == 0, sim.log
    s = _simulator_summary(sim.log)
    print(f'\nplant_simulator {s["text"]}')
    assert len(answered) > max(BAD), s['text']
    assert s['rejected'] == len(BAD), s['text']
    assert s['ahead'] == 0, s['text']
    u = np.array(applied)
    assert len(u) > 500 and np.all(np.isfinite(u)) and np.all(np.abs(u) <= U_MAX)
    # What the plant got: the stand-in's 1 V / -1 V or the safe command, nothing else.
    assert set(map(tuple, u.tolist())) <= {(1.0, -1.0), (0.0, 0.0)}, set(map(tuple, u.tolist()))


# --- (d) the driver's lifecycle ------------------------------------------------------------------

def test_driver_lifecycle(node_executor, tmp_path):
    """autostart:=false; a fresh fake_daq for each phase, so that its summary tells what
    the board got in that phase; a stand-in controller answers every state with 1 V."""
    from hosm_ros_msgs.msg import ActuatorState, ValveCommand
    from hosm_ros import qos
    test_node, executor = node_executor
    env = dict(os.environ)
    target = f'hardware_driver_t{os.getpid()}_lc'
    daq_port, local_port = free_udp_ports(2)
    states = []
    pub = test_node.create_publisher(ValveCommand, '/actuator/command', qos.COMMAND)

    def on_state(state):
        states.append(state.sample)
        pub.publish(ValveCommand(header=state.header, sample=state.sample, u_p=1.0, u_n=-1.0))

    sub = test_node.create_subscription(ActuatorState, '/actuator/state', on_state, qos.STATE_LATEST)
    driver = Proc('hardware_driver', driver_args(daq_port, local_port, '-r', f'__node:={target}',
                                                 '-p', 'autostart:=false', *RT_NODE), tmp_path, env)
    boards = {}

    def board_phase(phase, answers):
        """Run a fake_daq until ``answers`` more states were answered (0: for 1 s); its summary."""
        daq = Proc(f'fake_daq_{phase}', fake_daq_args(daq_port, local_port), tmp_path, env, stdout=True)
        try:
            want = len(states) + answers
            if answers:
                _spin_until(executor, lambda: len(states) >= want, START_TIMEOUT, f'{answers} states ({phase})')
            else:
                end = time.monotonic() + 1.0
                while time.monotonic() < end:
                    executor.spin_once(timeout_sec=0.01)
            assert daq.proc.poll() is None, daq.log
        finally:
            assert daq.stop() == 0, daq.log
        boards[phase] = json.loads(daq.out.strip().splitlines()[-1])
        return boards[phase]

    try:
        driver.wait_for(r'autostart is false')
        assert _lifecycle_state(test_node, executor, target) == 'unconfigured'
        _spin_until(executor, lambda: pub.get_subscription_count() >= 1 and sub.get_publisher_count() >= 1,
                    START_TIMEOUT, 'the driver in the graph')
        # Unconfigured: the board is closed; nothing is published, nothing written.
        board = board_phase('unconfigured', 0)
        assert board['samples'] > 500 and board['commands'] == 0 and not states, (board, states)
        # Inactive: states published, commands ignored, the safe command held.
        assert _change_state(test_node, executor, target, 'configure')
        assert _lifecycle_state(test_node, executor, target) == 'inactive'
        board = board_phase('inactive', 300)
        assert board['commands'] > 0 and board['commands'] == board['safe_commands'], board
        assert board['plant_started_at'] is None, board
        # Active: the stand-in's commands reach the board.
        assert _change_state(test_node, executor, target, 'activate')
        assert _lifecycle_state(test_node, executor, target) == 'active'
        daq = Proc('fake_daq_active', fake_daq_args(daq_port, local_port), tmp_path, env, stdout=True)
        try:
            want = len(states) + 300
            _spin_until(executor, lambda: len(states) >= want, START_TIMEOUT, '300 states (active)')
            # Deactivate with the board running and commands still coming: the safe command.
            assert _change_state(test_node, executor, target, 'deactivate')
            want = len(states) + 100
            _spin_until(executor, lambda: len(states) >= want, START_TIMEOUT, '100 states (deactivated)')
        finally:
            assert daq.stop() == 0, daq.log
        board = json.loads(daq.out.strip().splitlines()[-1])
        assert board['plant_started_at'] is not None and board['commands'] - board['safe_commands'] > 100, board
        assert board['safe_transitions'] >= 1, board
        assert _lifecycle_state(test_node, executor, target) == 'inactive'
        board = board_phase('deactivated', 200)
        assert board['commands'] > 0 and board['commands'] == board['safe_commands'], board
        # Cleanup closes the board: nothing is written any more.
        assert _change_state(test_node, executor, target, 'cleanup')
        assert _lifecycle_state(test_node, executor, target) == 'unconfigured'
        board = board_phase('cleaned_up', 0)
        assert board['commands'] == 0, board
        code = driver.stop()
    finally:
        driver.stop()
        test_node.destroy_subscription(sub)
        test_node.destroy_publisher(pub)
    assert code == 0, driver.log
    d = driver_summary(driver.log)
    inactive = int(re.search(r'while inactive (\d+)', d['text']).group(1))
    print(f'\ndriver {d["text"]}')
    assert d['applied'] > 100 and inactive >= 300 + 100 + 200, d['text']
    assert d['rejected'] == d['ahead'] == 0, d['text']


# --- (c) and (e): idle receivers -----------------------------------------------------------------

@pytest.fixture(scope='module')
def receivers(tmp_path_factory):
    """plant_simulator in real time (starting at once, no controller) and an unconfigured
    hardware_driver, names unique to this run."""
    tmp = tmp_path_factory.mktemp('receivers')
    env = dict(os.environ)
    tag = f't{os.getpid()}'
    sim_name, drv_name = f'plant_simulator_{tag}', f'hardware_driver_{tag}'
    daq_port, local_port = free_udp_ports(2)
    procs = [Proc('plant_simulator', [str(BIN / 'plant_simulator'), '--ros-args', '-r', f'__node:={sim_name}',
                                      '-p', 'wait_for_subscribers:=0'], tmp, env),
             Proc('hardware_driver', driver_args(daq_port, local_port, '-r', f'__node:={drv_name}',
                                                 '-p', 'autostart:=false'), tmp, env)]
    try:
        procs[0].wait_for(r'starting \(realtime')
        procs[1].wait_for(r'autostart is false')
        yield {'simulator': sim_name, 'driver': drv_name, 'procs': procs}
    finally:
        codes = stop_all(procs)
    assert codes == {'plant_simulator': 0, 'hardware_driver': 0}, [p.log[-6000:] for p in procs]  # stacks at the end


def test_foreign_publisher_on_the_command_topic_is_reported(node_executor, receivers):
    import rclpy
    from hosm_ros_msgs.msg import ValveCommand
    from hosm_ros import qos
    test_node, executor = node_executor
    diagnostics = Diagnostics(test_node)
    names = {'simulator': f'{receivers["simulator"]}: loop', 'driver': f'{receivers["driver"]}: loop'}
    try:
        for name in names.values():  # both report, no foreign publisher yet
            diagnostics.wait(executor, name, lambda st: 'publishers on' not in st.message, 15.0)
        pub = test_node.create_publisher(ValveCommand, '/actuator/command', qos.COMMAND)
        intruder = rclpy.create_node(f'intruder_{os.getpid()}', context=test_node.context)
        executor.add_node(intruder)
        intruder_pub = intruder.create_publisher(ValveCommand, '/actuator/command', qos.COMMAND)
        appeared = time.monotonic()
        for name in names.values():
            t, status = diagnostics.wait(executor, name, lambda st: _is_error(st.level) and
                                         f'/intruder_{os.getpid()}' in st.message, DIAGNOSTICS_WITHIN,
                                         since=appeared)
            print(f'\n{name}: ERROR {t - appeared:.2f} s after the intruder appeared: {status.message}')
            assert f'/intruder_{os.getpid()}' in _values(status)['command_publishers']
        intruder.destroy_publisher(intruder_pub)
        executor.remove_node(intruder)
        intruder.destroy_node()
        gone = time.monotonic()
        for name in names.values():
            diagnostics.wait(executor, name, lambda st: 'intruder' not in st.message, DIAGNOSTICS_WITHIN + 5,
                             since=gone)
        test_node.destroy_publisher(pub)
    finally:
        diagnostics.destroy()
    for proc in receivers['procs']:
        assert re.search(r'2 publishers on /actuator/command: .*intruder', proc.log), proc.log


@pytest.mark.parametrize('which', ['simulator', 'driver'])
def test_command_timeout_is_checked_and_changed_at_run_time(node_executor, receivers, which):
    test_node, executor = node_executor
    target = receivers[which]
    result = _set_parameter(test_node, executor, target, 'command_timeout', 0.0005)
    assert not result.successful
    assert 'command_timeout' in result.reason and 'sampling_period' in result.reason, result.reason
    assert _get_parameter(test_node, executor, target, 'command_timeout') == COMMAND_TIMEOUT
    result = _set_parameter(test_node, executor, target, 'command_timeout', 1e-5)  # below the range
    assert not result.successful and 'command_timeout' in result.reason, result.reason
    read_only = {'simulator': ('timing', 'lockstep'), 'driver': ('daq_port', 1234)}[which]
    result = _set_parameter(test_node, executor, target, *read_only)
    assert not result.successful and 'read-only' in result.reason, result.reason
    result = _set_parameter(test_node, executor, target, 'command_timeout', 0.01)
    assert result.successful, result.reason
    assert _get_parameter(test_node, executor, target, 'command_timeout') == 0.01
    # In force: the node's own report says so.
    diagnostics = Diagnostics(test_node)
    try:
        diagnostics.wait(executor, f'{target}: loop', lambda st: _values(st)['command_timeout_ms'] == '10',
                         DIAGNOSTICS_WITHIN)
    finally:
        diagnostics.destroy()
    assert _set_parameter(test_node, executor, target, 'command_timeout', COMMAND_TIMEOUT).successful
