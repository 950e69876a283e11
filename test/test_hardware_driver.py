"""``hardware_driver`` and ``fake_daq``: calibration, wire format, closed loop, watchdog.

(a) ROS-free: calibration round trips and validation, the UDP datagrams and sockets.
(b) The unchanged controller closes the loop through hardware_driver + fake_daq and
    tracks like plant_simulator with the same plant settings (real time, a shortened
    Figure 2 task with both moves, both graphs recorded by bag_recorder).
(c) The driver's watchdog: commands stop, the board gets the safe command within the
    stated bound; invalid, early and superseded commands are counted, never written.
    The board's own watchdog (fake_daq --watchdog) ends a stop of the driver's process.

Every ROS process runs with the environment of conftest.py (LOCALHOST discovery, this
run's domain); UDP stays on 127.0.0.1, on ports the kernel reports free.
"""

import contextlib
import copy
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from hosm_ros.core.errors import ParameterError
from hosm_ros.core.plant import PlantParams
from hosm_ros.drivers.backend import BACKENDS, DaqBackend, UdpBackend, create_backend
from hosm_ros.drivers.calibration import (
    DacChannel,
    SensorChannel,
    calibration_from_dict,
    load_calibration,
)
from hosm_ros.drivers.udp import (
    COMMAND_SIZE,
    FLAG_SAFE,
    SAMPLE_SIZE,
    DaqSocket,
    DriverSocket,
    RawCommand,
    RawSample,
    WireError,
    pack_command,
    pack_sample,
    unpack_command,
    unpack_sample,
)
from hosm_ros.paths import config_file

BIN = Path(sys.prefix) / 'bin'
PY = sys.executable
DEFAULT = config_file('calibration_default.yaml')
START_TIMEOUT = 30.0  # s, a node's start-up on a busy 2-core machine
STOP_TIMEOUT = 20.0  # s, SIGINT to exit
ABORT_TIMEOUT = 5.0  # s, SIGABRT (the stacks written) to exit
COMMAND_TIMEOUT = 0.005  # s, the driver's default watchdog timeout
# The safe-state bound of docs/hardware-contract.md: command_timeout plus the sample
# thread's wake-up, at most one period on an idle machine; the test allows 10 ms of
# wake-up for a shared one (2 cores, other test runs, CPU steal).
SAFE_BOUND = COMMAND_TIMEOUT + 0.010


def default_dict():
    with open(DEFAULT, encoding='utf-8') as f:
        return yaml.safe_load(f)


def free_udp_ports(n):
    """``n`` UDP ports on 127.0.0.1 that the kernel reports free."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind(('127.0.0.1', 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


# --- (a) calibration -----------------------------------------------------------------

def test_driver_modules_are_ros_free():
    """calibration, udp, backend and fake_daq load without rclpy or message packages."""
    code = ('import sys, hosm_ros.drivers.calibration, hosm_ros.drivers.udp, hosm_ros.drivers.backend, '
            'hosm_ros.drivers.fake_daq; '
            'bad = sorted(m for m in sys.modules if m.split(".")[0] in ("rclpy", "hosm_ros_msgs")); '
            'print(bad); sys.exit(1 if bad else 0)')
    result = subprocess.run([PY, '-c', code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr


def test_default_calibration_matches_the_simulators_sensors():
    cal = load_calibration(DEFAULT)
    p = PlantParams()
    assert cal.position.quantum * cal.position.gain == pytest.approx(p.position_resolution, rel=1e-12)
    assert cal.pressure_p.quantum * cal.pressure_p.gain == pytest.approx(p.pressure_resolution, rel=1e-12)
    assert cal.pressure_n.quantum * cal.pressure_n.gain == pytest.approx(p.pressure_resolution, rel=1e-12)
    assert cal.position.si_range == pytest.approx((-p.stroke / 2, p.stroke / 2))
    lo, hi = cal.pressure_p.si_range
    assert lo <= p.p_exhaust and hi >= p.p_supply  # 1-7 bar absolute inside the range
    assert cal.velocity.quantum * abs(cal.velocity.gain) < p.velocity_noise / 10
    assert cal.safe_counts == (0, 0)
    assert cal.counts_to_command(*cal.command_to_counts(10.0, -10.0)) == pytest.approx((10.0, -10.0), abs=4e-4)


def test_adc_quantization_is_the_simulators():
    """Volts through the ADC and back: the plant's round(x / resolution) * resolution."""
    cal = load_calibration(DEFAULT)
    p = PlantParams()
    rng = np.random.default_rng(1)
    for y in rng.uniform(-0.2499, 0.2499, 500):
        got = cal.position.to_si(cal.position.quantize(cal.position.to_volts(y)))
        assert got == pytest.approx(round(y / p.position_resolution) * p.position_resolution, abs=1e-12)
    for pr in rng.uniform(1e5, 7e5, 500):
        got = cal.pressure_p.to_si(cal.pressure_p.quantize(cal.pressure_p.to_volts(pr)))
        assert got == pytest.approx(round(pr / p.pressure_resolution) * p.pressure_resolution, abs=1e-6)


channels = st.builds(
    lambda gain, offset, v_min, span, bits: SensorChannel('position', gain, offset, v_min, v_min + span, bits),
    gain=st.one_of(st.floats(1e-6, 1e6), st.floats(-1e6, -1e-6)),
    offset=st.floats(-1e6, 1e6),
    v_min=st.floats(-10.0, 5.0),
    span=st.floats(0.1, 20.0),
    bits=st.integers(0, 24),
)


@settings(max_examples=200, deadline=None)
@given(channel=channels, fraction=st.floats(0.0, 1.0))
def test_sensor_round_trip_volts_si_volts(channel, fraction):
    volts = channel.v_min + fraction * (channel.v_max - channel.v_min)
    value = channel.to_si(volts)
    assert math.isfinite(value)
    tolerance = 1e-9 * (1 + abs(channel.offset / channel.gain))  # V, the offset's rounding
    assert channel.to_volts(value) == pytest.approx(volts, rel=1e-9, abs=tolerance)
    q = channel.quantize(volts)
    assert channel.v_min <= q <= channel.v_max
    if channel.adc_bits:
        # At most a step (at v_max: the top code is v_max - quantum), and the rounding of
        # v_min + code * quantum, a few ulps of the range's ends (a 22-bit step is 1e-6 V:
        # 1e-9 of it is below the 1.8e-15 V ulp of 8.4 V; hypothesis found it, 2026-12-24).
        rounding = 4 * math.ulp(max(abs(channel.v_min), abs(channel.v_max)))
        assert abs(q - volts) <= channel.quantum * (1 + 1e-9) + rounding


@settings(max_examples=200, deadline=None)
@given(bits=st.integers(2, 24), full_scale=st.floats(0.5, 20.0), offset_binary=st.booleans(),
       fraction=st.floats(-1.0, 1.0))
def test_command_round_trip_volts_counts_volts(bits, full_scale, offset_binary, fraction):
    dac = DacChannel('u_p', bits, full_scale, 2 ** (bits - 1) if offset_binary else 0)
    volts = fraction * full_scale
    counts = dac.to_counts(volts)
    assert dac.count_min <= counts <= dac.count_max
    back = dac.to_volts(counts)
    if counts < dac.count_max:  # the top count is one LSB short of +full scale
        assert abs(back - volts) <= dac.volts_per_count / 2 * (1 + 1e-9)
    assert dac.to_counts(back) == counts
    assert dac.to_counts(0.0) == dac.zero


def test_dac_clamps_and_refuses_nan():
    dac = DacChannel('u_n')
    assert dac.to_counts(25.0) == 32767 and dac.to_counts(-25.0) == -32768
    assert dac.to_volts(10**9) == pytest.approx(10.0 - dac.volts_per_count)
    with pytest.raises(ValueError, match='u_n'):
        dac.to_counts(math.nan)


def test_out_of_range_readings_are_nan():
    cal = load_calibration(DEFAULT)
    position, velocity, pressure_p, pressure_n = cal.to_si((10.5, 0.0, math.nan, 4.0))
    assert math.isnan(position) and math.isnan(pressure_p)
    assert velocity == 0.0 and pressure_n == pytest.approx(4e5)
    assert cal.to_si((0.0, 0.0, 0.0, 0.0))[0] == pytest.approx(-0.25)  # the range is inclusive


def _set(path, value):
    def edit(d):
        node = d
        *parents, leaf = path.split('.')
        for key in parents:
            node = node[key]
        if value is KeyError:
            del node[leaf]
        else:
            node[leaf] = value
        return d
    return edit


@pytest.mark.parametrize('edit, field', [
    (_set('sensors.position.gain', 0.0), 'sensors.position.gain'),
    (_set('sensors.velocity.gain', 'fast'), 'sensors.velocity.gain'),
    (_set('sensors.pressure_p.v_max', -1.0), 'sensors.pressure_p.v_max'),
    (_set('sensors.pressure_n.offset', float('nan')), 'sensors.pressure_n.offset'),
    (_set('sensors.position.adc_bits', 40), 'sensors.position.adc_bits'),
    (_set('sensors.position.adc_bits', 12.5), 'sensors.position.adc_bits'),
    (_set('sensors.velocity.v_min', KeyError), 'sensors.velocity.v_min'),
    (_set('sensors.position.gian', 1.0), 'sensors.position.gian'),
    (_set('sensors.pressure_n', KeyError), 'sensors.pressure_n'),
    (_set('valves.u_p.bits', 1), 'valves.u_p.bits'),
    (_set('valves.u_n.full_scale', -10.0), 'valves.u_n.full_scale'),
    (_set('valves.u_n.zero', 2**31), 'valves.u_n.zero'),
    (_set('valves.u_q', {}), 'valves.u_q'),
    (_set('description', 3), 'description'),
])
def test_validation_names_the_field(edit, field):
    data = edit(copy.deepcopy(default_dict()))
    with pytest.raises(ParameterError) as info:
        calibration_from_dict(data)
    assert info.value.name == field
    assert str(info.value).startswith(f'{field}: ')


def test_yaml_1_1_exponents_are_numbers(tmp_path):
    text = DEFAULT.read_text().replace('gain: 1.0e+5', 'gain: 1e5')
    assert 'gain: 1e5' in text
    path = tmp_path / 'c.yaml'
    path.write_text(text)
    assert load_calibration(path).pressure_p.gain == 1e5


def test_unreadable_files_name_calibration(tmp_path):
    with pytest.raises(ParameterError, match=r'^calibration: cannot read'):
        load_calibration(tmp_path / 'missing.yaml')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('sensors: [\n')
    with pytest.raises(ParameterError, match=r'^calibration: .* not valid YAML'):
        load_calibration(bad)
    empty = tmp_path / 'empty.yaml'
    empty.write_text('')
    with pytest.raises(ParameterError, match=r'^: must be a mapping'):
        load_calibration(empty)


# --- (a) wire format and sockets ---------------------------------------------------------

@settings(max_examples=200, deadline=None)
@given(seq=st.integers(0, 2**64 - 1), t_ns=st.integers(-2**63, 2**63 - 1),
       volts=st.tuples(*[st.floats(allow_nan=False)] * 4), flags=st.integers(0, 0xFFFF))
def test_sample_datagram_round_trip(seq, t_ns, volts, flags):
    sample = RawSample(seq, t_ns, volts, flags)
    data = pack_sample(sample)
    assert len(data) == SAMPLE_SIZE == 56
    assert unpack_sample(data) == sample


@settings(max_examples=200, deadline=None)
@given(seq=st.integers(0, 2**64 - 1), counts=st.tuples(*[st.integers(-2**31, 2**31 - 1)] * 2),
       flags=st.integers(0, 0xFFFF))
def test_command_datagram_round_trip(seq, counts, flags):
    command = RawCommand(seq, counts, flags)
    data = pack_command(command)
    assert len(data) == COMMAND_SIZE == 24
    assert unpack_command(data) == command
    assert unpack_command(data).safe == bool(flags & FLAG_SAFE)


def test_datagrams_have_the_documented_layout():
    # Byte by byte against the table in hosm_ros/drivers/udp.py's docstring, assembled
    # here without the module's format strings: a swapped field or byte order shows.
    sample = pack_sample(RawSample(0x0102030405060708, -2, (1.5, -0.25, 2.0, 8.0), 0))
    assert sample[:8] == b"HSMS" + bytes([1, 0, 0, 0])
    assert sample[8:16] == bytes([8, 7, 6, 5, 4, 3, 2, 1])
    assert sample[16:24] == b"\xfe" + b"\xff" * 7  # int64 -2, little-endian
    assert sample[24:32] == bytes.fromhex("000000000000f83f")  # 1.5, IEEE 754 double LE
    assert sample[32:40] == bytes.fromhex("000000000000d0bf")  # -0.25
    assert sample[40:48] == bytes.fromhex("0000000000000040")  # 2.0
    assert sample[48:56] == bytes.fromhex("0000000000002040")  # 8.0
    command = pack_command(RawCommand(7, (1000, -1), FLAG_SAFE))
    assert command == (b"HSMC" + bytes([1, 0]) + bytes([FLAG_SAFE, 0]) + bytes([7, 0, 0, 0, 0, 0, 0, 0])
                       + bytes([0xE8, 0x03, 0, 0]) + b"\xff" * 4)


def test_other_datagrams_are_refused():
    sample = pack_sample(RawSample(1, 2, (0.0, 0.0, 0.0, 0.0)))
    command = pack_command(RawCommand(1, (0, 0)))
    for data, unpack in ((sample[:-1], unpack_sample), (command, unpack_sample),
                         (b'XXXX' + sample[4:], unpack_sample), (sample[:4] + b'\x02\x00' + sample[6:], unpack_sample),
                         (sample, unpack_command), (command + b'\x00', unpack_command)):
        with pytest.raises(WireError):
            unpack(data)


def test_sockets_exchange_samples_and_commands_on_loopback():
    daq_port, driver_port, stranger_port = free_udp_ports(3)
    with DaqSocket('127.0.0.1', driver_port, daq_port) as daq, \
            DriverSocket('127.0.0.1', daq_port, driver_port) as driver:
        assert driver.local_address == '127.0.0.1' and driver.read() is None  # non-blocking
        before = time.time_ns()
        daq.write(RawSample(7, 123, (1.0, -2.0, 3.0, 4.5)))
        assert driver.wait(1.0)
        got = driver.read()
        assert (got.seq, got.t_ns, got.volts) == (7, 123, (1.0, -2.0, 3.0, 4.5))
        assert before <= got.received_ns <= time.time_ns()
        driver.write(RawCommand(7, (-5, 6), FLAG_SAFE))
        assert daq.wait(1.0)
        command = daq.read()
        assert (command.seq, command.counts, command.safe) == (7, (-5, 6), True)
        # A datagram from another port is not the DAQ's: dropped and counted.
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
            stranger.bind(('127.0.0.1', stranger_port))
            stranger.sendto(pack_sample(RawSample(8, 0, (0.0,) * 4)), ('127.0.0.1', driver_port))
            daq.sock.sendto(b'garbage', ('127.0.0.1', driver_port))
            time.sleep(0.05)
        assert driver.read() is None
        assert (driver.foreign, driver.invalid) == (1, 1)


def test_backend_is_chosen_by_name():
    daq_port, local_port = free_udp_ports(2)
    assert set(BACKENDS) == {'udp'}
    backend = create_backend('udp', daq_address='127.0.0.1', daq_port=daq_port, local_port=local_port)
    assert isinstance(backend, UdpBackend) and isinstance(backend, DaqBackend)
    with backend:
        t0 = time.monotonic()
        assert backend.read(0.02) is None
        assert 0.015 < time.monotonic() - t0 < 1.0
    with pytest.raises(ParameterError, match=r"^backend: must be one of 'udp'"):
        create_backend('comedi', daq_address='127.0.0.1', daq_port=1, local_port=2)
    with pytest.raises(ParameterError, match=r'^daq_address: '):
        create_backend('udp', daq_address='localhost', daq_port=1, local_port=2)


# --- processes ---------------------------------------------------------------------------

class Proc:
    """A process in its own session, output to a log file; stopped with SIGINT."""

    def __init__(self, name, args, tmp_path, env, stdout=None):
        self.name = name
        self.log_path = tmp_path / f'{name}.log'
        self._log = open(self.log_path, 'wb')
        self.stdout_path = tmp_path / f'{name}.out' if stdout else None
        self._out = open(self.stdout_path, 'wb') if stdout else None
        self.proc = subprocess.Popen(args, env=env, stdout=self._out or self._log,
                                     stderr=self._log if self._out else subprocess.STDOUT,
                                     start_new_session=True)
        self._signalled = False

    @property
    def log(self):
        return self.log_path.read_text(errors='replace')

    @property
    def out(self):
        return self.stdout_path.read_text(errors='replace')

    def wait_for(self, pattern, timeout=START_TIMEOUT):
        """The first match of ``pattern`` in the log, waited for up to ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while not (match := re.search(pattern, self.log)):
            assert self.proc.poll() is None, f'{self.name} exited ({self.proc.returncode}):\n{self.log}'
            assert time.monotonic() < deadline, f'{self.name}: no {pattern!r} after {timeout} s:\n{self.log}'
            time.sleep(0.05)
        return match

    def wait(self, timeout):
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def send(self, sig=signal.SIGINT):
        """Send ``sig`` once (a second SIGINT could cut a clean shutdown short)."""
        if self.proc.poll() is None and not self._signalled:
            self._signalled = True
            self.proc.send_signal(sig)

    def stop(self, sig=signal.SIGINT, timeout=STOP_TIMEOUT):
        """``sig``, then wait; None if it had to be killed. A node still there after
        ``timeout`` gets SIGABRT first: faulthandler (run_node) writes every thread's
        Python stack to its log, where the failure shows it."""
        self.send(sig)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGABRT)
            try:
                self.proc.wait(timeout=ABORT_TIMEOUT)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            return None
        finally:
            self._log.close()
            if self._out:
                self._out.close()


def stop_all(procs):
    """SIGINT to every process still running, then wait; return the exit statuses."""
    for p in procs:
        p.send(signal.SIGINT)
    return {p.name: p.stop() for p in procs}


# s without growth of a recorder's file after which it has written what was published (it
# closes a chunk within 0.05 s of a message; its own 1 Hz diagnostics leave longer quiet
# stretches), and the longest wait for it
RECORDER_QUIET = 0.3
RECORDER_DRAIN = 10.0


def stop_recorder_last(procs, recorder, bag):
    """Stop every process of ``procs`` but ``recorder``, let the recorder write what they
    published (its file ``bag`` has not grown for :data:`RECORDER_QUIET` s, at most
    :data:`RECORDER_DRAIN` s), then stop it; return every exit status.

    A recorder below the loop's priority can be seconds behind on a loaded machine, and
    what it has not taken when its SIGINT comes is lost: a fixed 0.3 s wait once cut a
    SIGSTOP test's bag off before the stop (2026-12-24)."""
    codes = stop_all([p for p in procs if p is not recorder])
    deadline = time.monotonic() + RECORDER_DRAIN
    size, since = -1, time.monotonic()
    while recorder.proc.poll() is None:
        now = time.monotonic()
        grown = bag.stat().st_size if bag.exists() else 0
        if grown != size:
            size, since = grown, now
        elif now - since >= RECORDER_QUIET:
            break
        if now > deadline:  # printed with the test's output: what it judges may lack the end
            print(f'{recorder.name}: {bag.name} still growing ({size} bytes) {RECORDER_DRAIN:g} s after the '
                  'others stopped')
            break
        time.sleep(0.02)
    return {**codes, recorder.name: recorder.stop()}


def driver_args(daq_port, local_port, *extra):
    return [PY, '-m', 'hosm_ros.entry', 'hardware_driver', '--ros-args', '-p', f'daq_port:={daq_port}',
            '-p', f'local_port:={local_port}', *extra]


def fake_daq_args(daq_port, local_port, *extra):
    return [PY, '-m', 'hosm_ros.entry', 'fake_daq', '--port', str(daq_port), '--driver-port', str(local_port),
            '--json', *extra]


def driver_summary(log):
    line = re.search(r'\[hardware_driver\]: summary: (.*)', log)
    assert line, log
    text = line.group(1)
    numbers = {
        'samples': r'(\d+) samples published', 'board_gaps': r'board gaps (\d+)', 'overruns': r'overruns (\d+)',
        'applied': r'commands applied (\d+)', 'late': r'\(late (\d+)\)', 'ignored': r'ignored (\d+)',
        'ahead': r'ahead (\d+)', 'rejected': r'rejected (\d+)', 'missing': r'missing (\d+)',
        'inactive': r'while inactive (\d+)',
        'timeouts': r'watchdog timeouts (\d+)', 'own_stalls': r'own stalls (\d+)', 'safe_writes': r'safe writes (\d+)',
    }
    out = {k: int(re.search(p, text).group(1)) for k, p in numbers.items()}
    silences = re.search(r'board silences (\d+)', text)  # listed only when there were some
    out['board_silences'] = int(silences.group(1)) if silences else 0
    silence = re.search(r'silence before each: min ([\d.]+) / max ([\d.]+) / last ([\d.]+) ms', text)
    out['silence_ms'] = dict(zip(('min', 'max', 'last'), map(float, silence.groups()))) if silence else None
    out['text'] = text
    return out


# --- (b) the closed loop through the driver vs the simulator ---------------------------------

# A shortened Figure 2 task: both moves (0.924 s each, 0.59 m/s, 2.2 m/s^2), 0.5 s rests.
# The reference publishes the initial rest until the first state sample arrives and
# starts the task start_delay after the stream's sample 0, however late it saw it; the
# plant starts at that instant (the simulator's sample 0; fake_daq's first command, a
# few periods after its sample 0), so 1 s + 0.5 s of rest precede the first move in
# both runs.
REFERENCE_ARGS = ['-p', 'rest_initial:=0.5', '-p', 'rest_middle:=0.5', '-p', 'rest_final:=0.5',
                  '-p', 'start_delay:=1.0']
PLANT_DURATION = 4.5  # s of plant time: the task ends 4.35 s after the reference starts
# SCHED_FIFO priority of the loop's processes (simulator or driver and fake_daq, and the
# controller), config/realtime.yaml's; 0 (HOSM_TEST_RT_PRIORITY=0) runs them with normal
# scheduling. Without root the nodes log it and run normally. The reference and the
# recorder below it, as config/realtime.yaml has them (on a loaded machine a reference
# at normal priority starves the controller of its samples).
RT_PRIORITY = int(os.environ.get('HOSM_TEST_RT_PRIORITY', '40'))
RT_NODE = ['-p', f'realtime_priority:={RT_PRIORITY}']
RT_REFERENCE = ['-p', f'realtime_priority:={RT_PRIORITY - 10}'] if RT_PRIORITY > 10 else []
RT_RECORDER = ['-p', f'realtime_priority:={RT_PRIORITY - 20}'] if RT_PRIORITY > 20 else []
RECORDER_READY = [r'/actuator/command: recording', r'/controller/status: recording', r'/reference: recording']


def _tracking(bag):
    from hosm_ros.bag.reader import signals_from_bag
    # Every state counts, as in hosm-analyze: a state no command answered is held at the
    # last command (the task's coverage is the reference's, whether the loop closed or not).
    s = signals_from_bag(bag, hold_commands=True)
    has_ref = np.isfinite(s['position_ref'])
    err = np.abs(s['position'] - s['position_ref'])[has_ref]
    v = s['velocity_ref'][has_ref]
    span = int(s['sample'][-1] - s['sample'][0] + 1)
    return {
        'max_error_m': float(np.max(err)),
        'samples': int(has_ref.sum()),
        'closed_fraction': int(np.count_nonzero(s['answered'])) / span,  # periods with a state and its command
        'moves': (bool(np.any(v > 0.5)), bool(np.any(v < -0.5))),
        'ends_at_rest': bool(v[-1] == 0.0 and abs(s['position_ref'][has_ref][-1] + 0.125) < 1e-9),
        'missing_commands': s['missing_commands'],
    }


def _simulator_run(tmp, env):
    bag = tmp / 'sim.mcap'
    procs = []
    try:
        procs.append(recorder := Proc('sim_recorder', [str(BIN / 'bag_recorder'), '--ros-args', '-p',
                                                       f'path:={bag}', *RT_RECORDER], tmp, env))
        procs.append(controller := Proc('sim_controller', [str(BIN / 'controller'), '--ros-args', *RT_NODE],
                                        tmp, env))
        procs.append(Proc('sim_reference', [str(BIN / 'reference'), '--ros-args', *REFERENCE_ARGS, *RT_REFERENCE],
                          tmp, env))
        controller.wait_for(r'gain table')
        for pattern in RECORDER_READY:
            recorder.wait_for(pattern)
        procs.append(sim := Proc('plant_simulator', [
            str(BIN / 'plant_simulator'), '--ros-args', '-p', f'duration:={PLANT_DURATION}',
            '-p', 'wait_for_subscribers:=3', '-p', 'graph_timeout:=60.0', *RT_NODE], tmp, env))
        rc = sim.wait(START_TIMEOUT + PLANT_DURATION * 5)
        assert rc == 0, sim.log
        stop_recorder_last(procs, recorder, bag)
    finally:
        stop_all(procs)
    # The recorder's exit status is its own test's business (test_bag_recorder.py); here
    # the bag must be complete (signals_from_bag refuses a file without summary).
    return {'bag': bag, 'tracking': _tracking(bag), 'log': sim.log}


def _driver_run(tmp, env):
    bag = tmp / 'driver.mcap'
    daq_port, local_port = free_udp_ports(2)
    procs = []
    try:
        procs.append(recorder := Proc('drv_recorder', [str(BIN / 'bag_recorder'), '--ros-args', '-p',
                                                       f'path:={bag}', *RT_RECORDER], tmp, env))
        procs.append(controller := Proc('drv_controller', [str(BIN / 'controller'), '--ros-args', *RT_NODE],
                                        tmp, env))
        procs.append(driver := Proc('hardware_driver', driver_args(daq_port, local_port, *RT_NODE), tmp, env))
        procs.append(reference := Proc('drv_reference',
                                       [str(BIN / 'reference'), '--ros-args', *REFERENCE_ARGS, *RT_REFERENCE],
                                       tmp, env))
        controller.wait_for(r'gain table')
        driver.wait_for(r'board open')
        reference.wait_for(r'task of')
        for pattern in RECORDER_READY + [r'/actuator/state: recording']:  # every publisher is up
            recorder.wait_for(pattern)
        procs.append(daq := Proc('fake_daq', fake_daq_args(daq_port, local_port, '--duration', str(PLANT_DURATION),
                                                           '--realtime-priority', str(RT_PRIORITY)),
                                 tmp, env, stdout=True))
        rc = daq.wait(START_TIMEOUT + PLANT_DURATION * 5)
        assert rc == 0, daq.log
        codes = stop_recorder_last(procs, recorder, bag)
    finally:
        stop_all(procs)
    assert codes['hardware_driver'] == 0, driver.log
    return {'bag': bag, 'tracking': _tracking(bag), 'daq': json.loads(daq.out.strip().splitlines()[-1]),
            'driver': driver_summary(driver.log), 'log': driver.log}


@pytest.fixture(scope='module')
def loop_runs(tmp_path_factory):
    env = dict(os.environ)
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    sim = _simulator_run(tmp_path_factory.mktemp('sim'), env)
    drv = _driver_run(tmp_path_factory.mktemp('drv'), env)
    print(f"\nsimulator: {sim['tracking']}\ndriver: {drv['tracking']}\ndriver {drv['driver']['text']}\n"
          f"fake_daq: {drv['daq']}")
    return sim, drv


# Below this share of periods closed (a state and its command) by the simulator's own
# loop, or of samples sent by fake_daq, the machine did not hold 1 kHz (other jobs, CPU
# steal on a shared 2-core host): the comparison says nothing about the driver then.
HELD_REAL_TIME = 0.8
# Periods closed in both runs before their tracking is compared (a loop that misses
# more loses accuracy whatever the driver does: at 90-95 % the driver-side watchdogs
# trip several times a run on this machine, each a few periods at 0 V; one CI run with
# both loops above 90 % gave 2.4 mm through the driver against 0.33 mm).
HELD_FOR_COMPARISON = 0.97
MAX_ERROR = 5e-3  # m, what the real-time loop must hold (the paper's bench: 1.38 mm)


def _require_real_time(sim, drv, yardstick=True):
    """Skip unless the machine held 1 kHz in both runs and the simulator's own loop held the task.

    The simulator run is the yardstick: where it loses the loop (a controller starved
    of CPU loses the sliding surface and saturates), the driver run cannot be compared
    with it. A driver run that is worse than a sound simulator run fails.
    """
    closed = sim['tracking']['closed_fraction']
    closed_drv = drv['tracking']['closed_fraction']
    daq = drv['daq']
    sent = daq['samples'] / max(daq['samples'] + daq['skipped'], 1)
    # The driver run has one process more on the same 2 cores (fake_daq): it needs its
    # own loop to have held the period too, or its tracking says nothing about the driver.
    if min(closed, closed_drv) < HELD_FOR_COMPARISON or sent < HELD_REAL_TIME:
        pytest.skip(f'the machine did not hold 1 kHz: the simulator loop closed {100 * closed:.0f} % of its '
                    f'periods, the driver loop {100 * closed_drv:.0f} %, fake_daq sent {100 * sent:.0f} % '
                    f'of its samples (need {100 * HELD_FOR_COMPARISON:.0f}, {100 * HELD_FOR_COMPARISON:.0f} and '
                    f'{100 * HELD_REAL_TIME:.0f} %)')
    if yardstick and not sim['tracking']['max_error_m'] < MAX_ERROR:
        pytest.skip(f"the simulator's own real-time loop lost the task (max error "
                    f"{sim['tracking']['max_error_m'] * 1e3:.1f} mm with {100 * closed:.0f} % of its periods "
                    f"closed): no yardstick for the driver run")


def test_both_runs_cover_the_task(loop_runs):
    # One CI run's loop closed 22 % of 1545 periods in a 4500-period task: a machine that
    # starves the processes that long cuts the recorded run, whatever the nodes do.
    _require_real_time(*loop_runs, yardstick=False)
    for run in loop_runs:
        t = run['tracking']
        assert t['moves'] == (True, True), t
        assert t['ends_at_rest'], t


def test_driver_loop_tracks_like_the_simulator(loop_runs):
    _require_real_time(*loop_runs)
    sim, drv = (run['tracking']['max_error_m'] for run in loop_runs)
    assert sim < MAX_ERROR and drv < MAX_ERROR, (sim, drv)
    assert drv < 2 * sim + 0.2e-3, (sim, drv)


def test_driver_run_counts(loop_runs):
    _require_real_time(*loop_runs, yardstick=False)
    _, drv = loop_runs
    d, daq = drv['driver'], drv['daq']
    assert daq['plant_started_at'] is not None
    # Every sample the board sent was published, or dropped by the driver as an overrun.
    assert daq['samples'] - 5 <= d['samples'] + d['overruns'] <= daq['samples'], (d['text'], daq)
    assert d['board_gaps'] <= daq['skipped'], (d['text'], daq)
    assert d['rejected'] == d['ahead'] == 0, d['text']
    assert d['applied'] > HELD_REAL_TIME * d['samples'], d['text']  # the controller answered
    assert daq['missing'] < (1 - HELD_REAL_TIME) * daq['samples'], daq
    assert daq['invalid_datagrams'] == daq['duplicates'] == daq['ahead'] == 0, daq


# --- (c) the watchdog ------------------------------------------------------------------------

def _command(pub, state, u_p, u_n, sample=None):
    """Publish on ``pub`` a command answering ``state`` (or ``sample``) with ``u_p``, ``u_n`` (V)."""
    from hosm_ros_msgs.msg import ValveCommand
    msg = ValveCommand(sample=state.sample if sample is None else sample, u_p=u_p, u_n=u_n)
    msg.header.stamp = state.header.stamp
    pub.publish(msg)


@contextlib.contextmanager
def stand_in_loop(node_executor, tmp_path, on_state, ready, board_args=()):
    """``hardware_driver`` and ``fake_daq`` (the board, with ``board_args``), the test's node
    as the controller: ``on_state(state, pub)`` for every state (``pub``: the command
    publisher). Yields, once ``ready()``, a namespace with ``driver``, ``daq`` (the
    processes) and ``spin(s)`` (the test's executor for ``s`` seconds); at the end of the
    block stops the board, then the driver, their exit statuses in ``codes``."""
    from hosm_ros_msgs.msg import ActuatorState, ValveCommand
    from hosm_ros import qos

    node, executor = node_executor
    env = dict(os.environ)
    daq_port, local_port = free_udp_ports(2)
    pub = node.create_publisher(ValveCommand, '/actuator/command', qos.COMMAND)
    sub = node.create_subscription(ActuatorState, '/actuator/state', lambda state: on_state(state, pub),
                                   qos.STATE_LATEST)

    def spin(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)

    run = types.SimpleNamespace(spin=spin, codes=None)
    procs = []
    try:
        procs.append(driver := Proc('hardware_driver', driver_args(daq_port, local_port, *RT_NODE), tmp_path, env))
        driver.wait_for(r'board open')
        deadline = time.monotonic() + START_TIMEOUT
        while pub.get_subscription_count() == 0 or sub.get_publisher_count() == 0:
            assert time.monotonic() < deadline, driver.log
            executor.spin_once(timeout_sec=0.05)
        procs.append(daq := Proc('fake_daq', fake_daq_args(daq_port, local_port, *board_args, '--realtime-priority',
                                                           str(RT_PRIORITY)), tmp_path, env, stdout=True))
        run.driver, run.daq = driver, daq
        deadline = time.monotonic() + START_TIMEOUT
        while not ready():
            assert time.monotonic() < deadline, driver.log + daq.log
            executor.spin_once(timeout_sec=0.01)
        yield run
        run.codes = {'fake_daq': daq.stop()}
        run.codes['hardware_driver'] = driver.stop()
    finally:
        stop_all(procs)
        node.destroy_subscription(sub)
        node.destroy_publisher(pub)


def test_watchdog_writes_the_safe_command_when_commands_stop(node_executor, tmp_path):
    """A stand-in controller answers 500 states with 1 V, plus bad commands, then falls silent."""
    answered = []
    bad = {100: (math.nan, 0.0, None), 200: (10.5, 0.0, None), 300: (0.0, -11.0, None),
           400: (2.0, 2.0, 'ahead'), 450: (2.0, 2.0, 'older')}
    ahead = 10**9  # a sample number the driver will not publish during the test

    def on_state(state, pub):
        if len(answered) >= 500:
            return  # silent from here on
        if len(answered) in bad:
            u_p, u_n, kind = bad[len(answered)]
            if kind == 'ahead':
                _command(pub, state, u_p, u_n, sample=state.sample + ahead)
            elif kind == 'older':
                _command(pub, state, 1.0, -1.0)
                _command(pub, state, u_p, u_n, sample=state.sample - 1)  # older than the one just applied
                answered.append(state.sample)
                return
            else:
                _command(pub, state, u_p, u_n)
        _command(pub, state, 1.0, -1.0)
        answered.append(state.sample)

    with stand_in_loop(node_executor, tmp_path, on_state, lambda: len(answered) >= 500) as run:
        run.spin(0.5)  # silence: the watchdog fires; states still flow
        run.driver.wait_for(r'safe command written', timeout=5.0)
    driver, daq = run.driver, run.daq
    assert run.codes == {'fake_daq': 0, 'hardware_driver': 0}, driver.log + daq.log
    d = driver_summary(driver.log)
    summary = json.loads(daq.out.strip().splitlines()[-1])
    print(f'\ndriver {d["text"]}\nfake_daq: {summary}')
    # The bad commands: counted, never written. (Under load the test's own answers may
    # come more than command_timeout apart, and the watchdog trips before the end; the
    # last trip is the silence this test made.)
    assert d['rejected'] == 3 and d['ahead'] == 1 and d['ignored'] == 1, d['text']
    assert d['timeouts'] >= 1, d['text']
    # Every sample published from the first one answered on was answered by an applied
    # command or is counted missing, the silent tail to the exit included. (A sample
    # number a board gap or an overrun skipped was never published: it is neither.)
    assert d['inactive'] == 0, d['text']  # active before the board's first sample
    tail = d['samples'] - answered[0]
    assert tail <= d['applied'] + d['missing'] <= tail + d['board_gaps'] + d['overruns'], d['text']
    assert d['missing'] >= d['samples'] - answered[-1] - 1, d['text']  # the tail alone
    # Safe writes: one at start, one with every sample while safe (before the first 1 V
    # command and after each trip), one at exit.
    assert d['safe_writes'] >= d['timeouts'] + 2 and summary['safe_commands'] >= d['timeouts'] + 1, (d, summary)
    assert summary['duplicates'] == 0 and summary['ahead'] == 0, summary
    silence = d['silence_ms']
    assert silence['min'] >= COMMAND_TIMEOUT * 1e3, d['text']  # never early
    # Each trip is a change to the safe command at the board; so is a board silence while
    # the board still listened (the board descheduled past command_timeout with every
    # state answered), unlike the one at the end, after fake_daq stopped first.
    assert d['timeouts'] <= summary['safe_transitions'] <= d['timeouts'] + d['board_silences'], (d['text'], summary)
    # The bound, from both ends: the driver's silence at its last trip, and how long the
    # board held the last 1 V command before the safe one came (the lower end of the
    # latter is blurred by the transport, the upper one is the bound).
    sent = summary['samples'] / max(summary['samples'] + summary['skipped'], 1)
    if sent < HELD_REAL_TIME:
        pytest.skip(f'the machine did not hold 1 kHz (fake_daq sent {100 * sent:.0f} % of its samples): '
                    f'safe command after {silence["last"]:.2f} ms (driver), {summary["safe_after_ms"][-1]:.2f} ms '
                    f'(board); bound not checked')
    assert silence['last'] <= SAFE_BOUND * 1e3, d['text']
    assert 0 < summary['safe_after_ms'][-1] <= SAFE_BOUND * 1e3, summary


BOARD_STOPPED = 0.030  # s of SIGSTOP of fake_daq: six times command_timeout


def test_a_silent_board_is_no_trip_and_its_next_state_is_owed_an_answer(node_executor, tmp_path):
    """Stop the board (SIGSTOP fake_daq) while the stand-in controller answers everything:
    a board silence, the safe command written, no trip. Stop it again, the stand-in falling
    silent during the stop (a controller dead while the board was): once the board sends
    again, its state is owed an answer and the watchdog trips (docs/hardware-contract.md)."""
    answering, answered = [True], []

    def on_state(state, pub):
        if answering[0]:
            _command(pub, state, 1.0, -1.0)
            answered.append(state.sample)

    with stand_in_loop(node_executor, tmp_path, on_state, lambda: len(answered) >= 500) as run:
        os.kill(run.daq.proc.pid, signal.SIGSTOP)
        run.spin(BOARD_STOPPED)
        os.kill(run.daq.proc.pid, signal.SIGCONT)
        run.spin(1.2)  # past the driver's one-a-second throttle of each warning
        os.kill(run.daq.proc.pid, signal.SIGSTOP)
        run.spin(0.005)  # the states in flight answered
        answering[0] = False
        run.spin(BOARD_STOPPED - 0.005)
        os.kill(run.daq.proc.pid, signal.SIGCONT)
        run.spin(0.3)
    driver, daq = run.driver, run.daq
    assert run.codes == {'fake_daq': 0, 'hardware_driver': 0}, driver.log + daq.log
    d = driver_summary(driver.log)
    print(f'\ndriver {d["text"]}')
    assert d['board_silences'] >= 2, d['text']  # both stops (the board, not the controller)
    lines = driver.log.splitlines()
    silences = [i for i, line in enumerate(lines) if 'board silence, not a watchdog trip' in line]
    rearmed = [i for i, line in enumerate(lines) if "since the board's first state after its silence" in line]
    assert len(silences) >= 2 and d['timeouts'] >= 1, driver.log
    # The second stop's silence, then the trip of the re-armed watchdog: no command after it.
    assert rearmed and rearmed[-1] > silences[-1], driver.log


BOARD_WATCHDOG = 0.050  # s, fake_daq --watchdog: the longest the board holds a command unwatched
DRIVER_STOPPED = 0.150  # s between SIGSTOP and SIGCONT of the driver: three times the board's watchdog


def test_board_watchdog_ends_a_stop_of_the_driver_and_the_loop_takes_it_back(node_executor, tmp_path):
    """SIGSTOP the driver (a stop of its whole process: nothing of it runs, its own watchdog
    neither) for 150 ms beside a board watchdog of 50 ms: the board puts 0 V on the valves
    once, during the stop; after SIGCONT the driver publishes again, the stand-in controller
    answers and the board applies its commands (docs/realtime.md, "What the driver side
    does through its own stop")."""
    answered = []

    def on_state(state, pub):
        _command(pub, state, 1.0, -1.0)
        answered.append(time.monotonic())

    with stand_in_loop(node_executor, tmp_path, on_state, lambda: len(answered) >= 500,
                       board_args=('--watchdog', str(BOARD_WATCHDOG))) as run:
        os.kill(run.driver.proc.pid, signal.SIGSTOP)
        stopped = time.monotonic()
        run.spin(DRIVER_STOPPED)  # nothing to answer: the driver publishes nothing
        os.kill(run.driver.proc.pid, signal.SIGCONT)
        continued = time.monotonic()
        run.spin(0.5)
    driver, daq = run.driver, run.daq
    assert run.codes == {'fake_daq': 0, 'hardware_driver': 0}, driver.log + daq.log
    d = driver_summary(driver.log)
    board = json.loads(daq.out.strip().splitlines()[-1])
    during = sum(stopped < t < continued for t in answered)
    after = sum(t > continued for t in answered)
    print(f'\nstopped {1e3 * (continued - stopped):.1f} ms; answers during {during}, after {after}\n'
          f'driver {d["text"]}\nfake_daq: {board}')
    assert during <= 2, during  # (a state on its way at the SIGSTOP)
    # The board's watchdog ended the hold during the stop; a live driver writes every
    # period and trips it nowhere else, unless the machine stopped the driver too.
    assert board['watchdog_trips'] >= 1, board
    sent = board['samples'] / max(board['samples'] + board['skipped'], 1)
    if sent >= HELD_REAL_TIME:
        assert board['watchdog_trips'] == 1, board
    # The loop took the valves back: the driver published again, the stand-in answered,
    # and those commands were applied.
    assert after > 100, after
    assert d['applied'] >= len(answered) - during - 10, d['text']
    assert board['commands'] >= d['applied'], (d['text'], board)


# --- start-up errors ------------------------------------------------------------------------------

@pytest.mark.parametrize('args, pattern', [
    (['-p', 'command_timeout:=0.0005'], r'invalid parameter command_timeout: must exceed sampling_period'),
    (['-p', 'backend:=comedi'], r'invalid parameter backend: '),
    (['-p', 'daq_address:=bench.local'], r'invalid parameter daq_address: must be an IPv4 address'),
    (['-p', 'calibration_file:=BAD'], r'invalid parameter calibration_file: .*bad\.yaml: sensors\.position\.v_max: '
                                      r'must be above v_min'),
    (['-p', 'calibration_file:=/nonexistent/c.yaml'],
     r'invalid parameter calibration_file: .*calibration: cannot read'),
])
def test_driver_bad_parameter_exits_2_naming_it(tmp_path, args, pattern):
    bad = tmp_path / 'bad.yaml'
    bad.write_text(yaml.safe_dump(_set('sensors.position.v_max', -1.0)(default_dict())))
    args = [a.replace('BAD', str(bad)) for a in args]
    daq_port, local_port = free_udp_ports(2)
    result = subprocess.run(driver_args(daq_port, local_port, *args), env=dict(os.environ), capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert re.search(pattern, result.stderr), result.stderr


@pytest.mark.parametrize('args, pattern', [
    (['--mass', '-3'], r'invalid parameter --mass: '),
    (['--period', '0'], r'invalid parameter --period: '),
    (['--calibration', '/nonexistent/c.yaml'], r'invalid parameter --calibration: calibration: cannot read'),
])
def test_fake_daq_bad_option_exits_2_naming_it(args, pattern):
    daq_port, local_port = free_udp_ports(2)
    result = subprocess.run(fake_daq_args(daq_port, local_port, *args), capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert re.search(pattern, result.stderr), result.stderr
