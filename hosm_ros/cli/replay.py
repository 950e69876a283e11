"""``hosm-replay``: replay a recorded run through a controller with another tuning, in one command.

What ``docs/replay.md`` does with three processes: ``bag_player`` republishes the bag's
``/actuator/state`` and ``/reference`` on its sim time, in lock-step with the answers
(no state is lost, the replay is deterministic); a ``controller`` with the run's
parameters and the changes given answers them on ``/replay/command`` and
``/replay/status`` (never ``/actuator/command``); ``bag_recorder`` records those and the
inputs. Then, with ``--compare``, the comparison of ``hosm-analyze --compare``.

Examples
--------
::

    hosm-replay bags/run.mcap -p implicit_horizon:=0.03 --compare
    hosm-replay bags/run.mcap -p gains_file:=my_gains.csv --out bags/replay-mygains.mcap
    hosm-replay bags/run.mcap --params config/hosm.yaml -p mode:=mimo -p alpha_1:=250.0 --compare

The controller starts from ``--params`` (default: the ``params_file`` the bag's settings
name, as ``hosm-bringup`` records it, else ``config/hosm.yaml``); each ``-p NAME:=VALUE``
then changes one of its parameters (``controller --help`` lists them). The changes are
stored in the replay's settings (MCAP metadata ``hosm_ros``), so ``hosm-analyze`` shows
them. The replay is open loop: see docs/replay.md.

Every process runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and the
``ROS_DOMAIN_ID`` of the environment (else one picked from the process id), each in a
process group of its own, stopped with SIGINT; their output goes to ``REPLAYED.log``.

Exit status: 0 replayed (and compared); 1 a node or the comparison failed; 2 bad
usage, a bad bag or a parameter a node refused.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from ..bag.reader import REFERENCE_TOPIC, STATE_TOPIC, BagReadError, bag_topics, read_metadata
from ..bag.recover import BagFileError
from ..bringup import _command, _environment
from ..core.errors import HosmError, ParameterError
from ..paths import config_file

__all__ = ["build_parser", "main"]

PROG = "hosm-replay"
REPLAY_COMMAND = "/replay/command"
REPLAY_STATUS = "/replay/status"
RECORDED = [REPLAY_COMMAND, REPLAY_STATUS, STATE_TOPIC, REFERENCE_TOPIC]
DEFAULT_PARAMS = "hosm.yaml"
START_DELAY = 1.0  # s: the player's wait once both subscribers are there (the recorder's other topics)
WAIT_TIMEOUT = 120.0  # s: the player's wait for the controller and the recorder
STOP_TIMEOUT = 20.0  # s, from SIGINT to SIGKILL
DRAIN_TIME = 1.0  # s after the player's end before the recorder is stopped (its last messages in flight)
PROGRESS_PERIOD = 1.0  # s between two redraws of the progress line (5 s when stderr is no terminal)
NON_TTY_PROGRESS = 5.0
EXIT_PARAMETER = 2  # a node's exit status for a parameter it refused
_OVERRIDE = re.compile(r"^([A-Za-z_][A-Za-z0-9_.]*):=(.+)$")
_AT = re.compile(r"at ([0-9.]+) s of ([0-9.]+) s: (\d+) messages")
_RECORDING = re.compile(r"\]: (/\S+): recording ")  # the recorder's line once it subscribed


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0].split(": ", 1)[1],
                                 epilog="Exit status: 0 replayed, 1 a node or the comparison failed, "
                                        "2 bad usage or a refused parameter.")
    ap.add_argument("bag", metavar="BAG", help="the recorded run: an .mcap file or a bag directory "
                                               "with /actuator/state and /reference")
    ap.add_argument("--params", metavar="FILE", help="the controller's parameter file (default: the bag's "
                                                     "params_file setting, else config/hosm.yaml)")
    ap.add_argument("-p", dest="overrides", action="append", default=[], metavar="NAME:=VALUE",
                    help="change one controller parameter, e.g. -p implicit_horizon:=0.03 (s); repeatable")
    ap.add_argument("--compare", action="store_true",
                    help="then print the comparison with the recorded commands (hosm-analyze --compare)")
    ap.add_argument("--out", metavar="REPLAYED.mcap",
                    help="the replay's bag (default: bags/replay-<bag name>-<YYYYmmdd-HHMMSS>.mcap)")
    return ap


def _overrides(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        m = _OVERRIDE.match(item)
        if not m:
            raise ParameterError("-p", f"{item!r}: expected NAME:=VALUE, e.g. alpha:=400.0")
        out[m.group(1)] = m.group(2)
    return out


def _check_bag(path: str) -> dict:
    """The bag's settings; a bag without the controller's inputs is refused."""
    if not Path(path).exists():
        raise ParameterError("BAG", f"no such file or directory: {path!r}")
    try:
        topics = bag_topics(path)[0]
    except (BagFileError, BagReadError, OSError, ValueError) as exc:
        raise ParameterError("BAG", f"{path}: {exc}") from None
    missing = [t for t in (STATE_TOPIC, REFERENCE_TOPIC) if t not in topics]
    if missing:
        raise ParameterError("BAG", f"{path} has no {' and no '.join(missing)}: nothing for a controller to answer")
    settings = read_metadata(path).get("hosm_ros", {})
    return settings


def _params_file(args, settings: dict) -> Path:
    text = args.params or settings.get("params_file") or DEFAULT_PARAMS
    path = config_file(text)
    if not path.is_file():
        which = "--params" if args.params else "the bag's params_file setting"
        raise ParameterError("--params", f"{which}: no such parameter file: {text!r}")
    return path


class Replay:
    """The three processes, their output in one log, a progress line on stderr."""

    def __init__(self, bag: str, params: Path, overrides: dict[str, str], out: Path):
        self.bag, self.out = bag, out
        self.env = _environment()
        self.log_path = out.with_suffix(".log")
        self.procs: dict[str, subprocess.Popen] = {}
        self.lines: dict[str, list[str]] = {}
        self.position: tuple[float, float] | None = None
        self.recording: set[str] = set()  # topics the recorder has subscribed to
        self._lock = threading.Lock()
        settings = {"replay_of": str(bag), "params_file": str(params), **overrides}
        ros_overrides = [a for k, v in overrides.items() for a in ("-p", f"{k}:={v}")]
        self.argv = {
            "bag_recorder": _command("bag_recorder", [], {
                "path": str(out), "use_sim_time": True, "topics": RECORDED, "settings": json.dumps(settings)}),
            "controller": _command("controller", [params], {"use_sim_time": True})
            + ["-r", f"actuator/command:={REPLAY_COMMAND.lstrip('/')}",
               "-r", f"controller/status:={REPLAY_STATUS.lstrip('/')}"] + ros_overrides,
            "bag_player": _command("bag_player", [], {
                "bag": str(bag), "topics": [STATE_TOPIC, REFERENCE_TOPIC], "wait_for_subscribers": 2,
                "wait_timeout": WAIT_TIMEOUT, "delay": START_DELAY, "lockstep_topic": REPLAY_COMMAND}),
        }

    def _pump(self, name: str, proc: subprocess.Popen, log) -> None:
        for raw in proc.stdout:
            line = raw.rstrip("\n")
            with self._lock:
                log.write(f"[{name}] {line}\n")
                log.flush()
                self.lines[name] = (self.lines.get(name, []) + [line])[-20:]
            m = _AT.search(line) if name == "bag_player" else None
            if m:
                self.position = (float(m.group(1)), float(m.group(2)))
            m = _RECORDING.search(line) if name == "bag_recorder" else None
            if m:
                self.recording.add(m.group(1))

    def _start(self, name: str, log) -> None:
        proc = subprocess.Popen(self.argv[name], env=self.env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, bufsize=1, start_new_session=True)
        self.procs[name] = proc
        threading.Thread(target=self._pump, args=(name, proc, log), daemon=True).start()
        with self._lock:
            log.write(f"[{PROG}] started {name} (pid {proc.pid}): {' '.join(self.argv[name])}\n")

    def _stop(self, name: str) -> int | None:
        proc = self.procs.get(name)
        if proc is None:
            return None
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
        try:
            return proc.wait(timeout=STOP_TIMEOUT)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return -signal.SIGKILL

    def _failure(self, name: str, status: int) -> str:
        tail = "\n  ".join(self.lines.get(name, [])[-6:])
        return f"{name} exited with status {status}:\n  {tail}\n(all output: {self.log_path})"

    def run(self) -> int:
        """Start recorder and controller, then the player; until the player ends. Returns
        0, or the exit status to give (a node's failure is printed)."""
        self.out.parent.mkdir(parents=True, exist_ok=True)
        start = time.monotonic()
        with open(self.log_path, "w") as log:
            try:
                for name in ("bag_recorder", "controller"):
                    self._start(name, log)
                # The player starts once the recorder takes the controller's outputs (it
                # subscribes to a topic when it sees its publisher): no answer goes unrecorded.
                deadline = start + WAIT_TIMEOUT
                while not {REPLAY_COMMAND, REPLAY_STATUS} <= self.recording:
                    for name in ("bag_recorder", "controller"):
                        status = self.procs[name].poll()
                        if status is not None:
                            print(f"{PROG}: error: {self._failure(name, status)}", file=sys.stderr)
                            return EXIT_PARAMETER if status == EXIT_PARAMETER else 1
                    if time.monotonic() > deadline:
                        print(f"{PROG}: error: the recorder did not subscribe to {REPLAY_COMMAND} and "
                              f"{REPLAY_STATUS} within {WAIT_TIMEOUT:g} s (output: {self.log_path})", file=sys.stderr)
                        return 1
                    time.sleep(0.1)
                self._start("bag_player", log)
                period = PROGRESS_PERIOD if sys.stderr.isatty() else NON_TTY_PROGRESS
                next_line = start + period
                while self.procs["bag_player"].poll() is None:
                    for name in ("bag_recorder", "controller"):
                        status = self.procs[name].poll()
                        if status is not None:
                            print(f"{PROG}: error: {self._failure(name, status)}", file=sys.stderr)
                            return EXIT_PARAMETER if status == EXIT_PARAMETER else 1
                    if time.monotonic() >= next_line:
                        self._progress(time.monotonic() - start)
                        next_line += period
                    time.sleep(0.1)
                status = self.procs["bag_player"].returncode
                self._progress(time.monotonic() - start, done=status == 0)
                if status != 0:
                    print(f"{PROG}: error: {self._failure('bag_player', status)}", file=sys.stderr)
                    return EXIT_PARAMETER if status == EXIT_PARAMETER else 1
                time.sleep(DRAIN_TIME)
            finally:
                statuses = {name: self._stop(name) for name in ("bag_player", "controller", "bag_recorder")}
        if statuses["bag_recorder"] not in (0, None):
            print(f"{PROG}: error: {self._failure('bag_recorder', statuses['bag_recorder'])}", file=sys.stderr)
            return 1
        return 0

    def _progress(self, elapsed: float, done: bool = False) -> None:
        if done:
            text = f"{PROG}: replayed {self.bag} in {elapsed:.1f} s"
        elif self.position is None:
            text = f"{PROG}: starting the player, the controller and the recorder ({elapsed:.0f} s)"
        else:
            at, total = self.position
            text = (f"{PROG}: {at:.1f} of {total:.1f} s of the bag ({100.0 * at / max(total, 1e-9):.0f} %), "
                    f"{elapsed:.0f} s")
        end = "\n" if done or not sys.stderr.isatty() else ""
        sys.stderr.write(("\r\033[K" if sys.stderr.isatty() else "") + text + end)
        sys.stderr.flush()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        overrides = _overrides(args.overrides)
        settings = _check_bag(args.bag)
        params = _params_file(args, settings)
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = Path(args.out or f"bags/replay-{Path(args.bag.rstrip('/')).stem}-{stamp}.mcap")
        if out.suffix != ".mcap":
            raise ParameterError("--out", f"{str(out)!r}: the replay is recorded to one .mcap file")
        if out.exists():
            raise ParameterError("--out", f"{str(out)!r} exists; recordings are never overwritten")
    except HosmError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    status = Replay(args.bag, params, overrides, out).run()
    if status:
        return status
    print(f"{PROG}: the replay is in {out}", file=sys.stderr)
    if not args.compare:
        return 0
    from .analyze import main as analyze

    return 1 if analyze(["--compare", args.bag, str(out)]) else 0


if __name__ == "__main__":
    sys.exit(main())
