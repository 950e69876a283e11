"""``hosm-analyze`` (hosm_ros.analysis, hosm_ros.cli.analyze, hosm_ros.plotting).

The bags are made here from ``simulate`` runs: every sample becomes an ActuatorState,
Reference, ValveCommand, ControllerStatus and PlantTruth, serialized by rclpy and
written with BagWriter, as the recorder would. Analysing such a bag must give the
numbers ``simulate`` computed.
"""

import contextlib
import csv
import io
import json
import math
import subprocess
import sys

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from hosm_ros_msgs.msg import ActuatorState, ControllerStatus, PlantTruth, Reference, ValveCommand
from rclpy.serialization import serialize_message
from std_msgs.msg import String

from hosm_ros.analysis import analyze_bag, flatten_message
from hosm_ros.bag import BagWriter
from hosm_ros.cli import analyze
from hosm_ros.cli.sim import gains_path
from hosm_ros.core.closedloop import simulate
from hosm_ros.core.control import ControllerParams
from hosm_ros.core.gains import load_gain_table
from hosm_ros.core.plant import PlantParams
from hosm_ros.core.trajectory import Trajectory, TrajectoryParams
from hosm_ros.plotting import FIGURES
from recording import TYPES
from messages import NS, stamped

DURATION = 2.5  # s: the first rest, the first move and the start of the second rest
# Receive time at the recorder after the stamp, ns (a command 0.4 ms after its state).
DELAY = {'/reference': 0, '/actuator/state': 100_000, '/plant/truth': 120_000,
         '/actuator/command': 400_000, '/controller/status': 450_000}
PNG = b'\x89PNG\r\n\x1a\n'


def bag_of_run(path, result, mode, settings, chatter=False):
    """Write the signals of a ``simulate`` run as the five topics of the contract."""
    s = result.signals
    with BagWriter(path, settings=settings) as bag:
        for topic, typ in TYPES.items():
            bag.add_topic(topic, typ)
        if chatter:
            bag.add_topic('/chatter', 'std_msgs/msg/String')
        for k in range(len(s['t'])):
            ns = int(round(s['t'][k] * NS))
            msgs = {
                '/reference': Reference(sample=k, position=s['position_ref'][k],
                                        velocity=s['velocity_ref'][k], pressure_p=s['pressure_ref'][k]),
                '/actuator/state': ActuatorState(sample=k, position=s['position'][k], velocity=s['velocity'][k],
                                                 pressure_p=s['pressure_p'][k], pressure_n=s['pressure_n'][k]),
                '/plant/truth': PlantTruth(sample=k, position=s['true_position'][k],
                                           pressure_p=s['true_pressure_p'][k],
                                           pressure_n=s['true_pressure_n'][k], air_consumed=s['air_consumed'][k],
                                           u_p_applied=s['u_p_applied'][k], u_n_applied=s['u_n_applied'][k]),
                '/actuator/command': ValveCommand(sample=k, u_p=s['u_p'][k], u_n=s['u_n'][k]),
                '/controller/status': ControllerStatus(
                    sample=k, mode=ControllerStatus.MODE_MIMO if mode == 'mimo' else ControllerStatus.MODE_SISO,
                    phase=int(s['phase'][k]), surface=s['surface'][k], sigma_2=s['sigma_2'][k],
                    saturated=bool(s['saturated'][k]), compute_time=50e-6),
            }
            for topic, msg in msgs.items():
                bag.add(topic, ns + DELAY[topic], serialize_message(stamped(msg, ns)), ns)
            if chatter and k % 100 == 0:
                bag.add('/chatter', ns + 1, serialize_message(String(data=f'hello {k}')))
    return path


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    """A SISO and a MIMO run of DURATION s (noise on), simulated and written as bags."""
    d = tmp_path_factory.mktemp('runs')
    table = load_gain_table(gains_path('default'))
    out = {}
    for mode in ('siso', 'mimo'):
        result = simulate(PlantParams(), ControllerParams(mode=mode), table, Trajectory(TrajectoryParams()),
                          duration=DURATION)
        settings = {'mode': mode, 'mass_kg': 32.0, 'gains': 'default', 'timing': 'lockstep'}
        path = bag_of_run(d / f'{mode}.mcap', result, mode, settings, chatter=mode == 'siso')
        out[mode] = (path, result)
    return out


@pytest.fixture(scope='module')
def analysed(runs):
    """analyze_bag of each run; the MIMO one with its progress calls recorded."""
    progress = []
    out = {'siso': analyze_bag(runs['siso'][0]),
           'mimo': analyze_bag(runs['mimo'][0], progress=lambda f, phase: progress.append((f, phase)))}
    out['progress'] = progress
    return out


def same(a, b):
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    return a == pytest.approx(b, rel=1e-12, abs=0.0)


def run_main(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = analyze.main(argv)
    return rc, out.getvalue(), err.getvalue()


# --- the numbers of hosm-sim --------------------------------------------------------------

def test_json_of_a_bag_equals_the_metrics_of_simulate(runs):
    path, result = runs['siso']
    proc = subprocess.run([sys.executable, '-m', 'hosm_ros.cli.analyze', str(path), '--json'],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout, parse_constant=lambda c: pytest.fail(f'not strict JSON: {c}'))
    expected = result.metrics.to_dict()
    assert math.isnan(expected['pressure_error_max_pa'])  # SISO: a metric that does not apply
    # Strict JSON: what does not apply (NaN) is null.
    assert all(got[k] is None if isinstance(v, float) and math.isnan(v) else same(got[k], v)
               for k, v in expected.items()), (got, expected)
    assert got['settings'] == {'mode': 'siso', 'mass_kg': 32.0, 'gains': 'default', 'timing': 'lockstep'}


def test_mimo_bag_gives_the_pressure_error_of_simulate(runs, analysed):
    result = runs['mimo'][1]
    a = analysed['mimo']
    expected = result.metrics.to_dict()
    assert a.mode == 'mimo' and a.complete
    for key, value in expected.items():
        assert same(a.metrics.to_dict()[key], value), (key, a.metrics.to_dict()[key], value)
    assert 0 < a.metrics.pressure_error_max_pa < 1e5 and not math.isnan(a.metrics.air_kg)


def test_loop_health_of_a_lockstep_bag(runs, analysed):
    loop = analysed['siso'].loop
    n = len(runs['siso'][1].signals['t'])
    assert loop.states == loop.commands == n
    assert loop.period_s == pytest.approx(1e-3)
    assert loop.answered_in_period == 1.0
    assert loop.latency_p50_s == pytest.approx(400e-6) and loop.latency_max_s == pytest.approx(400e-6)
    assert (loop.sample_gaps, loop.duplicate_states, loop.commands_missing,
            loop.commands_without_state) == (0, 0, 0, 0)
    assert loop.compute_time_max_s == pytest.approx(50e-6)
    assert loop.clock == 'simulated' and loop.recorder_lost is None
    assert loop.driver_answered_in_period is None  # simulate()'s bag has no /diagnostics


# --- several bags: table, figures, CSV -----------------------------------------------------

@pytest.fixture(scope='module')
def side_by_side(runs, tmp_path_factory):
    d = tmp_path_factory.mktemp('out')
    rc, out, err = run_main([str(runs['siso'][0]), str(runs['mimo'][0]),
                             '--plot', str(d / 'figs'), '--csv', str(d / 'csv')])
    return dict(rc=rc, out=out, err=err, figs=d / 'figs', csv=d / 'csv')


def test_table_puts_the_bags_side_by_side(side_by_side, runs):
    assert side_by_side['rc'] == 0, side_by_side['err']
    out = side_by_side['out']
    lines = out.splitlines()
    head = next(line for line in lines if line.split() == ['siso', 'mimo'])
    assert head.index('siso') < head.index('mimo')
    row = {line[:26].strip(): line[26:].split() for line in lines if len(line) > 26}
    siso, mimo = runs['siso'][1].metrics, runs['mimo'][1].metrics
    assert row['max |position error| (mm)'] == [f'{siso.max_error_m * 1e3:.3g}', f'{mimo.max_error_m * 1e3:.3g}']
    assert row['mean |p_P error| (bar)'] == ['-', f'{mimo.pressure_error_mean_pa * 1e-5:.3g}']
    assert row['*mode'] == ['siso', 'mimo'] and row['mass_kg'] == ['32', '32']
    assert row['answered in period (%)'] == ['100', '100']
    assert row['latency p99 (ms)'] == ['0.4', '0.4']
    assert row['commands missing'] == ['0', '0']
    assert 'paper (bench)' not in out  # two cases of the paper: no single paper column


def test_foreign_topic_is_skipped_and_listed(side_by_side, analysed):
    assert 'siso: skipped /chatter (std_msgs/msg/String, 26 messages): not a topic of hosm_ros' \
        in side_by_side['out']
    a = analysed['siso']
    assert a.skipped_topics == [{'topic': '/chatter', 'type': 'std_msgs/msg/String', 'messages': 26}]


def test_plot_writes_one_png_per_figure_and_overlays(side_by_side):
    figs = side_by_side['figs']
    names = sorted(p.name for p in figs.iterdir())
    expected = sorted(f'{prefix}_{fig}.png' for prefix in ('siso', 'mimo', 'overlay') for fig in FIGURES)
    assert names == expected
    for p in figs.iterdir():
        assert p.read_bytes()[:8] == PNG and p.stat().st_size > 10_000


def test_csv_has_one_file_per_topic_with_flattened_field_names(side_by_side, runs):
    d = side_by_side['csv'] / 'siso'
    assert sorted(p.name for p in d.iterdir()) == sorted([
        'actuator_state.csv', 'actuator_command.csv', 'reference.csv', 'controller_status.csv',
        'plant_truth.csv', 'chatter.csv'])
    with open(d / 'actuator_state.csv', newline='') as f:
        rows = list(csv.reader(f))
    assert rows[0] == ['log_time_ns', 'publish_time_ns', 'header.stamp.sec', 'header.stamp.nanosec',
                       'header.frame_id', 'sample', 'position', 'velocity', 'pressure_p', 'pressure_n']
    s = runs['siso'][1].signals
    assert len(rows) - 1 == len(s['t'])
    assert [float(r[6]) for r in rows[1:]] == s['position'].tolist()  # full precision
    assert rows[1][:6] == ['100000', '0', '0', '0', 'actuator', '0']
    with open(d / 'chatter.csv', newline='') as f:
        chatter = list(csv.reader(f))
    assert chatter[0] == ['log_time_ns', 'publish_time_ns', 'data'] and chatter[1][2] == 'hello 0'


def test_flatten_puts_arrays_in_one_json_cell():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from mcap_ros2.decoder import DecoderFactory
    from mcap.records import Schema

    from hosm_ros.bag import message_definition

    msg = DiagnosticArray(status=[DiagnosticStatus(name='a', values=[KeyValue(key='k', value='v')])])
    schema = Schema(id=1, name='diagnostic_msgs/msg/DiagnosticArray', encoding='ros2msg',
                    data=message_definition('diagnostic_msgs/msg/DiagnosticArray').encode())
    decoded = DecoderFactory().decoder_for('cdr', schema)(serialize_message(msg))
    flat = flatten_message(decoded)
    assert list(flat) == ['header.stamp.sec', 'header.stamp.nanosec', 'header.frame_id', 'status']
    assert json.loads(flat['status'])[0]['values'] == [{'key': 'k', 'value': 'v'}]


# --- loop health, counted on a bag with known holes -------------------------------------------

def holes_bag(path):
    """97 states (10-12 missing, 40 twice), commands missing for 20 and 21, one late (50),
    one (200) answering no state; the recorder's own counts as metadata."""
    t0 = 1_700_000_000 * NS  # system time, as a real-time run
    missing_states, missing_commands, late = {10, 11, 12}, {20, 21}, {50: 1_500_000}
    recording = {'/actuator/state': json.dumps({'type': TYPES['/actuator/state'], 'messages': 97,
                                                'missed_gaps': 3, 'lost_qos': 2}),
                 '/actuator/command': json.dumps({'type': TYPES['/actuator/command'], 'messages': 96,
                                                  'missed_gaps': 0, 'lost_qos': None}),
                 'stop': 'SIGINT'}
    with BagWriter(path, settings={'mode': 'siso'}) as bag:
        for topic, typ in TYPES.items():
            bag.add_topic(topic, typ)

        def state(k):
            ns = t0 + k * 1_000_000
            bag.add('/actuator/state', ns + 50_000, serialize_message(stamped(ActuatorState(sample=k), ns)), ns)
            bag.add('/reference', ns, serialize_message(stamped(Reference(sample=k), ns)), ns)
            bag.add('/controller/status', ns + 300_000, serialize_message(stamped(
                ControllerStatus(sample=k, compute_time=k * 1e-6), ns)), ns)

        def command(k):
            ns = t0 + k * 1_000_000
            bag.add('/actuator/command', ns + late.get(k, 300_000),
                    serialize_message(stamped(ValveCommand(sample=k), ns)), ns)

        for k in range(100):
            if k in missing_states:
                continue
            state(k)
            if k not in missing_commands:
                command(k)
        state(40)  # sent twice
        command(200)  # answers a state the bag does not have
        # /diagnostics: two reports of each node during the states, one after them (left out).
        bag.add_topic('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray')
        for ms, share in ((30, 40.0), (60, 50.0), (150, 99.0)):
            report = DiagnosticArray(status=[
                DiagnosticStatus(name=f'{node}: loop', values=[KeyValue(key='rate_hz', value='1000'),
                                                              KeyValue(key='cpu_percent', value=repr(share * i))])
                for i, node in ((1, 'controller'), (2, 'plant_simulator'))])
            bag.add('/diagnostics', t0 + ms * 1_000_000, serialize_message(report), t0 + ms * 1_000_000)
        # The simulator's own totals: an early report, then the last one (at the end).
        for ms, published, applied, late, trips in ((50, 40, 38, 1, 0), (160, 97, 95, 5, 2)):
            totals = {'published_total': published, 'applied_total': applied, 'late_total': late,
                      'watchdog_trips_total': trips}
            report = DiagnosticArray(status=[DiagnosticStatus(
                name='plant_simulator: loop', values=[KeyValue(key=k, value=str(v)) for k, v in totals.items()])])
            bag.add('/diagnostics', t0 + ms * 1_000_000, serialize_message(report), t0 + ms * 1_000_000)
        bag.add_metadata('hosm_ros_recording', recording)
    return path


def test_hardware_driver_s_answered_share_counts_from_its_first_applied_command():
    """hardware_driver publishes from configure on, before any controller answers (1362 of
    4362 samples in a launch of the hardware path): its share is of applied + missing,
    the simulator's of the samples it published."""
    from hosm_ros.analysis import _driver_counts

    def report(name, **totals):
        return DiagnosticArray(status=[DiagnosticStatus(
            name=name, values=[KeyValue(key=f'{k}_total', value=str(v)) for k, v in totals.items()])])

    driver = report('hardware_driver: loop', samples=4362, applied=3000, late=30, missing=20, watchdog_trips=1)
    assert _driver_counts([(1, driver)]) == (pytest.approx(2970 / 3020), 30, 1)
    simulator = report('plant_simulator: loop', published=3100, applied=3000, late=30, missing=20,
                       watchdog_trips=0)
    assert _driver_counts([(1, simulator)]) == (pytest.approx(2970 / 3100), 30, 0)
    assert _driver_counts([(1, report('hardware_driver: loop', samples=10, applied=5, late=0,
                                      watchdog_trips=0))]) == (None, None, None)  # no missing count: none


def test_loop_health_counts_gaps_misses_and_latency(tmp_path):
    path = holes_bag(tmp_path / 'holes.mcap')
    a = analyze_bag(path)
    loop = a.loop
    assert loop.states == 97 and loop.duplicate_states == 1
    assert (loop.sample_gaps, loop.gap_events) == (3, 1)
    assert loop.commands_missing == 2 and loop.commands_without_state == 1
    assert loop.answered_in_period == pytest.approx(94 / 97)
    assert loop.commands_late == 97 - 2 - 94  # the one answered after 1.5 ms
    assert loop.latency_p50_s == pytest.approx(300e-6, abs=1e-9)
    assert loop.latency_max_s == pytest.approx(1.5e-3, abs=1e-9)
    assert loop.compute_time_max_s == pytest.approx(99e-6)
    assert (loop.recorder_missed, loop.recorder_lost) == (3, 2)
    assert loop.cpu_percent == {'controller': 45.0, 'plant_simulator': 90.0}  # the reports during the states
    # the driver side's count: its last report, not the recorder's view of the commands
    assert loop.driver_answered_in_period == pytest.approx((95 - 5) / 97)
    assert (loop.driver_late, loop.driver_watchdog_trips) == (5, 2)
    assert loop.clock == 'system' and loop.period_s == pytest.approx(1e-3)
    # Every state counts in the metrics, the two without a command with the one before it.
    assert a.metrics.samples == 97
    assert any(w.startswith("2 state sample(s) without a recorded command") for w in a.warnings), a.warnings
    assert a.recording['stop'] == 'SIGINT'


# --- cut, foreign and bad files ---------------------------------------------------------------

def test_a_bag_cut_in_half_is_analysed_with_a_warning(runs, tmp_path):
    data = runs['siso'][0].read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:len(data) // 2])
    proc = subprocess.run([sys.executable, '-m', 'hosm_ros.cli.analyze', str(cut)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert 'Traceback' not in proc.stderr
    assert 'hosm-analyze: warning: cut: incomplete file' in proc.stderr
    assert 'run hosm-bag recover' in proc.stderr
    head = proc.stdout.splitlines()[0]
    assert head.startswith(f'cut: {cut} (INCOMPLETE (closed chunks only)), SISO, ')
    samples = int(head.split(', ')[-2].split()[0])
    assert 0.4 < samples / len(runs['siso'][1].signals['t']) < 0.6
    assert 'max |position error| (mm)' in proc.stdout


def test_a_bag_with_nothing_readable_is_an_error(runs, tmp_path):
    data = runs['siso'][0].read_bytes()
    header_end = 8 + 9 + int.from_bytes(data[9:17], 'little')
    cut = tmp_path / 'header_only.mcap'
    cut.write_bytes(data[:header_end + 5])
    rc, out, err = run_main([str(cut)])
    assert rc == 2 and out == ''
    assert f'hosm-analyze: error: {cut}: no readable /actuator/state messages' in err


def test_bad_input_is_named_and_the_good_bags_still_analysed(tmp_path):
    text = tmp_path / 'notes.txt'
    text.write_text('not a bag\n')
    (tmp_path / 'adir').mkdir()
    missing = tmp_path / 'missing.mcap'
    rc, out, err = run_main([str(missing), str(text), str(tmp_path / 'adir')])
    assert rc == 2 and out == ''
    assert f'{missing}: no such file' in err
    assert f'{text}: not an MCAP file' in err
    assert f'{tmp_path / "adir"}: is a directory' in err
    rc, out, err = run_main([str(missing), str(holes_bag(tmp_path / 'good.mcap'))])
    assert rc == 1 and 'max |position error| (mm)' in out and 'no such file' in err


def test_a_bag_of_foreign_topics_only_names_what_is_missing(tmp_path):
    path = tmp_path / 'chatter.mcap'
    with BagWriter(path) as bag:
        bag.add_topic('/chatter', 'std_msgs/msg/String')
        bag.add('/chatter', 1, serialize_message(String(data='hi')))
    rc, _, err = run_main([str(path)])
    assert rc == 2
    assert 'no readable /actuator/state messages' in err and 'topics: /chatter' in err


# --- progress ---------------------------------------------------------------------------------

class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_progress_bar_appears_only_after_a_second():
    clock, out = FakeClock(), io.StringIO()
    bar = analyze.ProgressBar('run', out, clock=clock)
    bar(0.3, 'decoding')
    clock.now = 0.5
    bar(0.5, 'decoding')
    assert out.getvalue() == ''
    clock.now = 1.2
    bar(0.6, 'decoding')
    assert out.getvalue().startswith('\rrun  [' + '#' * 18 + '.' * 12 + ']  60%  decoding')
    bar.close()
    assert out.getvalue().endswith('\n') and '100%  done' in out.getvalue()

    quick = io.StringIO()
    bar = analyze.ProgressBar('fast', quick, clock=FakeClock())
    bar(1.0, 'decoding')
    bar.close()
    assert quick.getvalue() == ''


def test_analysis_reports_progress_to_the_end(analysed):
    seen = analysed['progress']
    fractions = [f for f, _ in seen]
    assert seen[-1] == (1.0, 'done') and {'scanning', 'decoding'} <= {p for _, p in seen}
    assert fractions == sorted(fractions) and all(0.0 <= f <= 1.0 for f in fractions)
