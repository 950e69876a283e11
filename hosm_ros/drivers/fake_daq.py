# SPDX-License-Identifier: Apache-2.0
"""``fake_daq``: a stand-in for the bench's I/O board, the simulated plant behind UDP.

Not a ROS node: a plain process that ``hardware_driver`` talks to exactly as it
would to a board (:mod:`hosm_ros.drivers.udp`)::

    fake_daq --port 61100 --driver-port 61101 --duration 6

Each period T (absolute deadlines t_k = t_0 + k T on the system clock, t_0 on the
T grid, as ``plant_simulator`` in real time), it

1. once the last substep of the previous period has begun (t_k - T / substeps),
   integrates that period of :class:`hosm_ros.core.plant.Plant` in ``--substeps``
   RK4 steps, each with the valve voltages of the newest DAC counts received
   before that substep starts (kernel reception time stamps), less the plant's
   transport delay (``--delay`` periods, the bench preset's one): a command takes
   effect within T / substeps of its arrival plus the delay, and the last one is held;
2. at t_k samples the sensors (the plant's noise, no quantization), converts them
   to volts with the inverse calibration and quantizes them with the calibration's
   ADCs, and sends sample k (``seq`` = k, ``t_ns`` = t_k) to the driver. A sample
   due more than :data:`MAX_LAG_PERIODS` periods ago (the process was descheduled)
   is skipped, not sent late (counted ``skipped``; the driver sees a gap in
   ``seq``); the plant integrates on. Both rules are ``plant_simulator``'s.

The plant is the simulator's, with the same settings (``--mass``, ``--seed`` ...)
except that the sensor quantization is the calibration's ADCs (the default
calibration has the simulator's steps). While it waits for a command between
deadlines it blocks in ``select`` on its socket (no busy loop).

``--start first-command`` (default): the plant stays at its initial rest (held,
not integrated; samples still go out) until the first command that is not the
driver's safe command, so that a driver and controller started in any order find
the carriage where ``plant_simulator``'s sample 0 has it. ``--start now``
integrates from sample 0 (with 0 V until a command comes, the valves' leaks move
the load).

Commands are counted like ``plant_simulator`` counts them: answered in period
(arrived before t_seq + T), late, or missing (no command answering a sample sent
after the plant started); safe commands (flag ``FLAG_SAFE``) apart. Every change
from a commanded state to the driver's safe command is timed from the last
ordinary command's arrival: what the valves held when commands stopped.
``--realtime-priority N`` puts the loop on ``SCHED_FIFO`` (as the nodes'
``realtime_priority``). ``--watchdog S`` adds the board's own watchdog (0 V after
S s without any command, counted ``watchdog_trips``; the next command applies
again): what bounds a hold through a stop of the driver's whole process, which
the driver cannot watch from inside (``docs/realtime.md``). Off by default: the
board holds the last counts, as the driver's contract assumes.

At exit (``--duration`` of plant time elapsed, SIGINT or SIGTERM) it prints a
summary, with ``--json`` as one JSON object on stdout, and exits with status 0;
invalid options exit with status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass, field, replace

from hosm_ros.core.errors import HosmError, ParameterError
from hosm_ros.core.plant import Plant, PlantParams
from hosm_ros.drivers.calibration import Calibration, load_calibration
from hosm_ros.drivers.udp import DaqSocket, RawCommand, RawSample
from hosm_ros.entry import RECEIVED
from hosm_ros.cli.plant_options import add_plant_arguments, plant_params
from hosm_ros.paths import config_file
from hosm_ros.scheduling import set_realtime

__all__ = ["main", "build_parser", "FakeDaq", "DaqStats"]

ADDRESS = "127.0.0.1"  # the fake DAQ never leaves the loopback interface
DEFAULT_PORT = 61100  # UDP, commands in (hardware_driver's daq_port)
DEFAULT_DRIVER_PORT = 61101  # UDP, samples out (hardware_driver's local_port)
SAFE_AFTER_KEEP = 100  # safe transitions listed in the summary (the last ones)
ANSWERS_KEEP = 1000  # samples whose answers are remembered (to count duplicates)
STATS_KEEP = 60_000  # latencies kept for the percentiles (the last minute at 1 kHz)
OVERRUN_LIMIT = 1.0  # periods: a sample sent later than this after its deadline counts as an overrun
MAX_LAG_PERIODS = 3  # a sample due longer ago than this many periods is skipped (plant_simulator's rule)


def _percentiles(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    v = sorted(values)
    pick = lambda q: v[min(len(v) - 1, int(q * len(v)))]  # noqa: E731
    return {"p50_ms": pick(0.5) * 1e3, "p99_ms": pick(0.99) * 1e3, "max_ms": v[-1] * 1e3}


@dataclass
class DaqStats:
    """What the fake DAQ counts; :meth:`to_dict` is its JSON summary."""

    samples: int = 0  # samples sent
    skipped: int = 0  # samples not sent: due more than MAX_LAG_PERIODS periods ago (overrun)
    plant_started_at: int | None = None  # sample index the plant started integrating at
    commands: int = 0  # datagrams decoded as commands (ordinary and safe)
    safe_commands: int = 0
    answered: int = 0  # first ordinary command for a sample, arrived before t_seq + T
    late: int = 0  # first ordinary command for a sample, arrived later
    duplicates: int = 0  # a further ordinary command for a sample already answered
    ahead: int = 0  # a command for a sample not sent yet
    safe_transitions: int = 0  # changes from ordinary commands to the driver's safe command
    # s, last ordinary command -> safe command, for the last SAFE_AFTER_KEEP transitions
    safe_after: deque = field(default_factory=lambda: deque(maxlen=SAFE_AFTER_KEEP))
    safe_after_max: float = 0.0
    watchdog_trips: int = 0  # the board's own watchdog (--watchdog)
    overruns: int = 0  # samples sent more than OVERRUN_LIMIT periods after their deadline
    latency: deque = field(default_factory=lambda: deque(maxlen=STATS_KEEP))  # s, command arrival - t_seq
    lateness: deque = field(default_factory=lambda: deque(maxlen=STATS_KEEP))  # s, sample sent - deadline
    first_answered: int | None = None  # seq of the first ordinary command
    answered_unique: int = 0  # samples answered at least once
    answered_seqs: set[int] = field(default_factory=set)  # those of the last ANSWERS_KEEP samples
    answers_floor: int = 0  # seqs below this are no longer in answered_seqs
    sent_since_first: int = 0  # samples sent from first_answered on

    def missing(self) -> int:
        """Samples sent from the first answered one on that no ordinary command answered."""
        if self.first_answered is None:
            return 0
        return max(self.sent_since_first - self.answered_unique, 0)

    def forget_answers_before(self, seq: int) -> None:
        if seq > self.answers_floor + ANSWERS_KEEP:
            self.answered_seqs = {s for s in self.answered_seqs if s >= seq}
            self.answers_floor = seq

    def to_dict(self, socket: DaqSocket | None = None) -> dict:
        out = {
            "samples": self.samples,
            "skipped": self.skipped,
            "plant_started_at": self.plant_started_at,
            "commands": self.commands,
            "safe_commands": self.safe_commands,
            "answered_in_period": self.answered,
            "late": self.late,
            "missing": self.missing(),
            "duplicates": self.duplicates,
            "ahead": self.ahead,
            "safe_transitions": self.safe_transitions,
            "safe_after_ms": [round(s * 1e3, 3) for s in self.safe_after],  # the last ones, oldest first
            "safe_after_max_ms": round(self.safe_after_max * 1e3, 3),
            "watchdog_trips": self.watchdog_trips,
            "overruns": self.overruns,
            "command_latency": _percentiles(self.latency),
            "sample_lateness": _percentiles(self.lateness),
        }
        if socket is not None:
            out.update(invalid_datagrams=socket.invalid, foreign_datagrams=socket.foreign,
                       send_errors=socket.send_errors)
        return out


class FakeDaq:
    """The board loop: plant, calibration and socket; :meth:`run` until stopped.

    Parameters
    ----------
    params : PlantParams
        The simulated bench (its ``sampling_period`` and ``substeps`` set the loop).
    calibration : Calibration
        The conversions; the plant's own sensor quantization is switched off and the
        calibration's ADCs quantize instead.
    sock : DaqSocket
        Opened by :meth:`run`.
    duration : float
        s of plant time after which :meth:`run` returns (0: until :meth:`stop`).
    start : str
        ``first-command`` or ``now`` (see the module docstring).
    watchdog : float
        s without any command after which the board applies 0 V itself (0: never).
    """

    def __init__(self, params: PlantParams, calibration: Calibration, sock: DaqSocket, *,
                 duration: float = 0.0, start: str = "first-command", watchdog: float = 0.0):
        self.params = params
        self.calibration = calibration
        self.sock = sock
        self.period_ns = round(params.sampling_period * 1e9)
        if abs(self.period_ns - params.sampling_period * 1e9) > 1e-3:
            raise ParameterError("--period", f"must be a whole number of ns, got {params.sampling_period!r} s")
        self.samples = round(duration / params.sampling_period) if duration > 0 else None
        if start not in ("first-command", "now"):
            raise ParameterError("--start", f"must be 'first-command' or 'now', got {start!r}")
        self.start = start
        self.watchdog_ns = round(watchdog * 1e9)
        self.stats = DaqStats()
        self._stop = False

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current period (signal-safe)."""
        self._stop = True

    def run(self) -> DaqStats:
        p = self.params
        substeps = p.substeps
        # One RK4 step per call, the arithmetic of Plant.step with h = T / substeps (as
        # plant_simulator in real time), so that a command can apply at any substep.
        plant = Plant(replace(p, sampling_period=p.sampling_period / substeps, substeps=1,
                              position_resolution=0.0, pressure_resolution=0.0))
        cal = self.calibration
        T = self.period_ns
        h = T / substeps
        st = self.stats
        sock = self.sock
        u = (0.0, 0.0)  # V at the valves
        running = self.start == "now"
        if running:
            st.plant_started_at = 0
        inbox: list[RawCommand] = []
        last_ordinary_ns: int | None = None  # arrival of the last ordinary command
        in_safe = True  # the driver's last word was its safe command (or nothing yet)
        last_any_ns: int | None = None
        sent = -1  # last sample sent
        plant_samples = 0

        def receive() -> None:
            while (c := sock.read()) is not None:
                inbox.append(c)

        def wait_until(t_ns: int) -> None:
            while not self._stop and (left := t_ns - time.time_ns()) > 0:
                if sock.wait(left * 1e-9):
                    receive()
            receive()

        delay_ns = p.delay * T  # the plant's transport delay: a command acts delay periods after it came

        def take(until_ns: float) -> None:
            """Apply, in arrival order, the commands received up to ``until_ns`` less the delay."""
            nonlocal u, running, last_ordinary_ns, in_safe, last_any_ns
            while inbox and inbox[0].received_ns + delay_ns <= until_ns:
                c = inbox.pop(0)
                st.commands += 1
                last_any_ns = c.received_ns
                u = cal.counts_to_command(*c.counts)
                if c.safe:
                    st.safe_commands += 1
                    if not in_safe and last_ordinary_ns is not None:
                        after = (c.received_ns - last_ordinary_ns) * 1e-9
                        st.safe_transitions += 1
                        st.safe_after.append(after)
                        st.safe_after_max = max(st.safe_after_max, after)
                    in_safe = True
                    continue
                in_safe = False
                last_ordinary_ns = c.received_ns
                if not running:
                    running = True
                    st.plant_started_at = sent + 1
                if c.seq > sent:
                    st.ahead += 1
                    continue
                if c.seq in st.answered_seqs or c.seq < st.answers_floor:
                    st.duplicates += 1
                    continue
                st.answered_seqs.add(c.seq)
                st.answered_unique += 1
                if st.first_answered is None:
                    st.first_answered = c.seq
                    st.sent_since_first = sent - c.seq + 1  # an upper bound if some were skipped
                t_seq = t0 + c.seq * T
                st.latency.append((c.received_ns - t_seq) * 1e-9)
                if c.received_ns <= t_seq + T:
                    st.answered += 1
                else:
                    st.late += 1

        def watchdog(now_ns: float) -> None:
            nonlocal u
            if self.watchdog_ns and last_any_ns is not None and u != (0.0, 0.0) \
                    and now_ns - last_any_ns > self.watchdog_ns:
                u = (0.0, 0.0)
                st.watchdog_trips += 1

        with sock:
            t0 = (time.time_ns() // T + 1) * T
            k = 0
            while not self._stop:
                t_k = t0 + k * T
                if k > 0:
                    # Period k-1, once its last substep has begun (t_k - h): substep j,
                    # from t_{k-1} + j h, with the newest counts received before then.
                    wait_until(t_k - int(h))
                    if self._stop:
                        break
                    for j in range(substeps):
                        start = t_k - T + j * h
                        take(start)
                        watchdog(start)
                        if running:
                            plant.step(*u)
                    if running:
                        plant_samples += 1
                wait_until(t_k)
                if self._stop or (self.samples is not None and plant_samples >= self.samples):
                    break
                if time.time_ns() - t_k > MAX_LAG_PERIODS * T:
                    # Overrun (descheduled): skip this sample rather than send a burst of
                    # stale ones; the plant goes on, the driver sees a gap in seq.
                    st.skipped += 1
                    k += 1
                    continue
                m = plant.measure()
                volts = cal.quantize(cal.to_volts((m.position, m.velocity, m.pressure_p, m.pressure_n)))
                sock.write(RawSample(seq=k, t_ns=t_k, volts=volts))
                sent = k
                st.samples += 1
                if st.first_answered is not None:
                    st.sent_since_first += 1
                st.forget_answers_before(k - ANSWERS_KEEP)
                late = (time.time_ns() - t_k) * 1e-9
                st.lateness.append(late)
                if late > OVERRUN_LIMIT * p.sampling_period:
                    st.overruns += 1
                k += 1
            take(math.inf)
        return st


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fake_daq", description="A stand-in for the bench's I/O board: the "
                                 "simulated plant in real time behind hosm_ros' UDP datagrams (127.0.0.1).")
    d = PlantParams()
    ap.add_argument("--port", type=int, default=DEFAULT_PORT,
                    help=f"UDP port on {ADDRESS} to receive commands on (the driver's daq_port)")
    ap.add_argument("--driver-port", type=int, default=DEFAULT_DRIVER_PORT,
                    help=f"UDP port on {ADDRESS} to send samples to (the driver's local_port)")
    ap.add_argument("--calibration", default="calibration_default.yaml",
                    help="calibration YAML: a path, or a file name in hosm_ros' config/")
    ap.add_argument("--duration", type=float, default=0.0,
                    help="s of plant time after which to exit (0: until SIGINT/SIGTERM)")
    ap.add_argument("--period", type=float, default=d.sampling_period, help="s, sampling period T")
    ap.add_argument("--substeps", type=int, default=d.substeps, help="RK4 steps per period")
    ap.add_argument("--start", choices=("first-command", "now"), default="first-command",
                    help="when the plant starts moving: at the first ordinary command, or at once")
    ap.add_argument("--watchdog", type=float, default=0.0,
                    help="s without any command after which the board applies 0 V itself (0: never)")
    add_plant_arguments(ap)
    ap.add_argument("--y0", type=float, default=d.y0, help="m, initial position (0 = mid-stroke)")
    ap.add_argument("--p-p0", type=float, default=d.p_p0, help="Pa, initial chamber-P pressure, absolute")
    ap.add_argument("--realtime-priority", type=int, default=0,
                    help="SCHED_FIFO priority of the loop, 1-98 (0: normal scheduling; needs root or "
                         "CAP_SYS_NICE), as the nodes' realtime_priority")
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    return ap


def _plant_params(args: argparse.Namespace) -> PlantParams:
    if not 0 <= args.realtime_priority <= 98:
        raise ParameterError("--realtime-priority", f"must be in [0, 98], got {args.realtime_priority}")
    for option in ("period", "duration", "watchdog"):
        value = getattr(args, option)
        if not math.isfinite(value) or value < 0 or (option == "period" and value <= 0):
            raise ParameterError(f"--{option}", f"must be {'> 0' if option == 'period' else '>= 0'} s, "
                                                f"got {value!r}")
    return plant_params(args, {"y0": "--y0", "p_p0": "--p-p0", "sampling_period": "--period", "substeps": "--substeps"},
                        y0=args.y0, p_p0=args.p_p0, sampling_period=args.period, substeps=args.substeps)


def _format(summary: dict) -> str:
    def pct(d):
        return "n/a" if d is None else f"p50 {d['p50_ms']:.3f} / p99 {d['p99_ms']:.3f} / max {d['max_ms']:.3f} ms"
    safe = summary["safe_after_ms"][-5:]
    return (f"fake_daq summary: {summary['samples']} samples sent, {summary['skipped']} skipped (plant "
            f"started at sample {summary['plant_started_at']}), {summary['overruns']} late by over a period; "
            f"commands received "
            f"{summary['commands']} ({summary['safe_commands']} safe): answered in period "
            f"{summary['answered_in_period']}, late {summary['late']}, missing {summary['missing']}, "
            f"duplicates {summary['duplicates']}; command latency {pct(summary['command_latency'])}; "
            f"sample lateness {pct(summary['sample_lateness'])}; {summary['safe_transitions']} safe "
            f"transitions, after {', '.join(f'{s:.2f}' for s in safe) if safe else '-'} ms of silence (last "
            f"{len(safe)}; max {summary['safe_after_max_ms']:.2f} ms); "
            f"board watchdog trips {summary['watchdog_trips']}; "
            f"invalid datagrams {summary.get('invalid_datagrams', 0)}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        params = _plant_params(args)
        path = config_file(args.calibration)
        try:
            calibration = load_calibration(path)
        except ParameterError as exc:
            raise ParameterError("--calibration", str(exc)) from None
        sock = DaqSocket(ADDRESS, args.driver_port, args.port)
        daq = FakeDaq(params, calibration, sock, duration=args.duration, start=args.start,
                      watchdog=args.watchdog)
    except HosmError as exc:
        print(f"fake_daq: invalid parameter {exc}", file=sys.stderr)
        return 2

    def on_signal(signum, frame):
        daq.stop()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    if RECEIVED:  # noted by the executable (hosm_ros.entry) before this handler: stop as well
        daq.stop()
    for problem in set_realtime(args.realtime_priority):
        print(f"fake_daq: {problem}", file=sys.stderr, flush=True)
    print(f"fake_daq: plant {params.mass:g} kg, noise {args.noise}, seed {args.seed}, "
          f"T = {params.sampling_period:g} s; "
          + (f"board watchdog {args.watchdog:g} s; " if args.watchdog else "no board watchdog; ")
          + f"calibration {path}; commands on {ADDRESS}:{args.port}, samples to {ADDRESS}:{args.driver_port}",
          file=sys.stderr, flush=True)
    try:
        stats = daq.run()
    except ParameterError as exc:  # the port is taken
        print(f"fake_daq: invalid parameter {exc}", file=sys.stderr)
        return 2
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    summary = stats.to_dict(sock)
    if args.json:
        print(json.dumps(summary), flush=True)
    else:
        print(_format(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
