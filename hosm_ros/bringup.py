# SPDX-License-Identifier: Apache-2.0
"""``hosm-bringup``: run the whole graph (simulator or hardware driver, controller, reference, recorder).

Examples
--------
::

    hosm-bringup --mode siso --timing lockstep --bag bags/siso.mcap   # = hosm-sim, recorded
    hosm-bringup --mode mimo --timing realtime --duration 6.05 --bag bags/mimo-rt.mcap
    hosm-bringup --timing realtime --duration 3 --no-bag --mass 17
    hosm-bringup --driver hardware --daq fake --duration 6.05     # the hardware path, fake_daq as the board

What it does
    Starts the nodes as separate processes (the console scripts beside this
    Python, else ``python -m hosm_ros.entry <name>``), each in a session and
    process group of its own, with ``--ros-args --params-file FILE`` plus the
    run's overrides, on this machine only (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``)
    and on ``ROS_DOMAIN_ID`` (inherited, else chosen and printed).

    Order: with the simulator, all at once; the simulator waits, before its
    sample 0, for its subscribers (controller, reference and recorder), a
    command publisher and the subscriptions of :data:`ENDPOINTS` (the
    controller's to ``/reference``, the recorder's to the command, the status
    and the reference: ``wait_for_subscriptions``), then its ``settle_time``.
    On the hardware path the driver publishes as soon as the board sends, so
    recorder, controller, reference and ``hardware_driver`` come first, and
    once a graph query (rclpy, from here) shows their :data:`ENDPOINTS`,
    ``fake_daq`` (``--daq fake``), the board whose samples pace the driver, or
    nothing (a real board, on the parameter file's
    ``daq_address``/``daq_port``: already sending). In lock-step every node but
    the simulator runs on ``use_sim_time``; the simulator is the clock (the
    hardware path is real time only).

    Real time: every node also gets ``--params-file`` of the real-time overlay
    (``--realtime``, default ``config/realtime.yaml``, the file the launch file
    reads too): priorities, CPU affinity, memory locking; ``fake_daq``, not a
    node, ``hardware_driver``'s priority (``--realtime-priority``).
    Lock-step: every node is started that way at the loop's priority (the
    loop's speed is then the messages', not the scheduler's).

    While it runs: one progress line on stderr (sample, simulated time, speed),
    from the simulator's progress log; node warnings and errors are echoed, and
    every line of every node goes to the log file (beside the bag).

    The end: the simulator (or ``fake_daq``) exits by itself after
    ``--duration`` (default: the task's duration, from the parameter file; with
    a real board, bring-up waits that long itself); bring-up then stops the
    controller, the reference and the driver (SIGINT to their process groups),
    and the recorder (it takes what its subscriptions still hold before it
    closes the file): with them when the simulator ended the run (its last
    samples acknowledged), else once they have exited; it SIGKILLs whatever has
    not exited :data:`STOP_TIMEOUT` after its SIGINT. Ctrl-C does the same at
    once, the recorder last.

Exit status: 0 if every node exited cleanly; 2 if a node refused its
parameters; 1 for any other failure (a node that died, a graph that did not
connect within ``--graph-timeout``); 130 after Ctrl-C.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .core.errors import HosmError, ParameterError
from .core.gains import load_gain_table
from .core.plant import PLANT_PRESETS, PlantParams
from .core.trajectory import Trajectory, TrajectoryParams
from .paths import config_file, use_fastdds_profile

__all__ = ["main", "build_parser", "NODES", "realtime_settings"]

NODES = ("bag_recorder", "controller", "reference", "plant_simulator")  # --driver simulator, started at once
HARDWARE_NODES = ("bag_recorder", "controller", "reference", "hardware_driver", "fake_daq")  # --driver hardware,
# in this order: the board last, once the graph is connected
DRIVERS = {"simulator": "plant_simulator", "hardware": "hardware_driver"}
# Nodes that declare the real-time parameters (spinning.REALTIME_SPECS) and get the overlay as
# a parameter file (every node of the graph).
REALTIME_NODES = ("plant_simulator", "hardware_driver", "controller", "reference", "bag_recorder")
LOOP_NODES = ("plant_simulator", "hardware_driver", "controller")  # --rt-priority sets theirs
GRAPH_TIMEOUT = 60.0  # s, default: the graph connected (ENDPOINTS), the simulator's wait or bring-up's
GRAPH_TIMEOUT_MAX = 3600.0  # s, the simulator's graph_timeout's range
GRAPH_POLL = 0.1  # s
PROGRESS_PERIOD = 0.5  # s, the simulator's progress log and the progress line
REALTIME_FILE = "realtime.yaml"  # the real-time overlay, in hosm_ros' config/ (the launch file's too)
CHILD_POLL = 0.02  # s, how often the run's end (the clock child's exit) and a failed node are looked for
# What each node shows in the graph once it is ready, (kind, topic). On the hardware path
# bring-up's graph check waits for these before the board; with the simulator, the
# simulator waits for the subscriptions (loop_subscriptions), and the graph starts at once.
# A recorder subscribes to a topic once it has a publisher: its subscriptions imply the
# controller's and the reference's publishers.
ENDPOINTS = {
    "controller": (("sub", "/actuator/state"), ("sub", "/reference"), ("pub", "/actuator/command"),
                   ("pub", "/controller/status")),
    "reference": (("pub", "/reference"),),
    "bag_recorder": (("sub", "/actuator/command"), ("sub", "/controller/status"), ("sub", "/reference"),
                     ("sub", "/actuator/state")),
    "hardware_driver": (("pub", "/actuator/state"), ("sub", "/actuator/command")),
}
# And on the simulator's own topics, which the hardware path lacks: the reference's state
# subscription (in real time it drops it at the first state, so bring-up's check, made while
# the driver's states flow, cannot ask for it) and the recorder's to the truth.
SIMULATOR_SUBSCRIPTIONS = (("reference", "/actuator/state"), ("bag_recorder", "/plant/truth"))
STOP_TIMEOUT = 10.0  # s, from SIGINT to SIGKILL
NON_TTY_PROGRESS = 5.0  # s, progress line period when stderr is not a terminal
DOMAIN_ID_RANGE = (1, 100)  # chosen ROS_DOMAIN_ID (Fast DDS accepts 0-101 on Linux)

_PROGRESS = re.compile(r"progress sample=(\d+)(?:/(\d+))? t=([0-9.]+) s rate=(\d+)")
_ECHO = re.compile(r"\[(WARN|WARNING|ERROR|FATAL)\]|summary|Traceback|Error|closed ")


@dataclass
class Child:
    """One node process and what bring-up knows of it."""

    name: str
    argv: list[str]
    priority: int = 0  # SCHED_FIFO priority, set from here once it and its siblings are started (0: none)
    proc: subprocess.Popen | None = None
    signalled: bool = False  # we sent SIGINT: a non-zero exit then is ours
    lines: list[str] = field(default_factory=list)  # last lines, for error reports

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hosm-bringup", description=__doc__.split("\n")[0])
    ap.add_argument("--mode", choices=("siso", "mimo"), default="siso", help="controller (eqs 31-32 or 34-42)")
    ap.add_argument("--driver", choices=tuple(DRIVERS), default="simulator",
                    help="the driver side: the simulator (default) or hardware_driver (real time only)")
    ap.add_argument("--daq", choices=("fake",), default=None,
                    help="with --driver hardware: start fake_daq as the board (default: a real board)")
    ap.add_argument("--board-watchdog", type=float, default=0.0, metavar="S",
                    help="with --daq fake: s without any command after which the board applies 0 V itself "
                         "(fake_daq --watchdog; 0, the default: none, the board holds the last command)")
    ap.add_argument("--plant", choices=tuple(sorted(PLANT_PRESETS)), default=None,
                    help="plant preset of the simulator or fake_daq (default: the parameter file's, bench)")
    ap.add_argument("--timing", choices=("lockstep", "realtime"), default="realtime",
                    help="lockstep: simulated time, as fast as the CPU allows, = hosm-sim; realtime: wall clock")
    ap.add_argument("--duration", type=float, default=None,
                    help="s of simulated time (default: the task's, from the parameter file)")
    ap.add_argument("--bag", default=None, help="MCAP file to record (default bags/<mode>-<timing>-<time>.mcap)")
    ap.add_argument("--no-bag", action="store_true", help="do not start the recorder")
    ap.add_argument("--params", default="hosm.yaml", help="parameter file (default: hosm_ros' config/hosm.yaml)")
    ap.add_argument("--seed", type=int, default=None, help="sensor noise seed of the simulator")
    ap.add_argument("--mass", type=float, default=None, help="moving mass, kg (Table 1: 17-47; default 32)")
    ap.add_argument("--realtime", default=REALTIME_FILE,
                    help=f"realtime: the real-time overlay (default: hosm_ros' config/{REALTIME_FILE})")
    ap.add_argument("--rt-priority", type=int, default=None,
                    help="realtime: SCHED_FIFO priority of the loop (driver side and controller) instead of "
                         "the overlay's; 0 = no real-time settings at all (normal scheduling everywhere)")
    ap.add_argument("--graph-timeout", type=float, default=GRAPH_TIMEOUT,
                    help=f"s to wait for the nodes to connect, the simulator's wait before its sample 0 or, on "
                         f"the hardware path, bring-up's before the board (default {GRAPH_TIMEOUT:g}; at most "
                         f"{GRAPH_TIMEOUT_MAX:g})")
    ap.add_argument("--log", default=None, help="log file of the nodes' output (default: beside the bag)")
    return ap


# -- set-up ---------------------------------------------------------------------------
def _load_params(path: Path, option: str = "--params") -> dict:
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ParameterError(option, f"cannot read {str(path)!r}: {exc}") from None
    if not isinstance(data, dict):
        raise ParameterError(option, f"{str(path)!r} is not a ROS parameter file")
    return data


def _section(params: dict, node: str) -> dict:
    for key in (node, "/" + node, "/**"):
        entry = params.get(key)
        if isinstance(entry, dict) and isinstance(entry.get("ros__parameters"), dict):
            return entry["ros__parameters"]
    return {}


def task_duration(params: dict) -> float:
    """s: the reference node's task plus its start delay, as the parameter file sets them."""
    ref = _section(params, "reference")
    fields = {f: ref[f] for f in ("y_low", "y_high", "v_max", "a_max", "rest_initial", "rest_middle",
                                   "rest_final", "cycles", "p_center", "kappa") if f in ref}
    return Trajectory(TrajectoryParams(**fields)).duration + float(ref.get("start_delay", 0.0))


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return "'" + v.replace("'", "''") + "'" if v == "" or any(c in v for c in " :{}[],#'\"") else v
    return repr(v)


# The nodes whose parameters a bag records (the recorder's own are about the file).
RECORDED_PARAMETERS = ("controller", "reference", "plant_simulator")


def resolved_parameters(params: dict, overrides: dict[str, dict],
                        nodes: tuple[str, ...] = RECORDED_PARAMETERS) -> dict[str, dict]:
    """``{node: {name: value}}`` each of ``nodes`` starts with: its declared defaults, the
    parameter file's section over them, bring-up's overrides over both (as
    ``--params-file`` then ``-p`` resolve them)."""
    out = {}
    for node in nodes:
        specs = importlib.import_module(f"hosm_ros.nodes.{node}").SPECS
        values = {s.name: s.default for s in specs}
        values.update((k, v) for k, v in _section(params, node).items() if k in values)
        values.update((k, v) for k, v in overrides.get(node, {}).items() if k in values)
        out[node] = values
    return out


def gain_table_settings(gains_file: str) -> dict:
    """What the controller's gain table was computed from (its CSV header, eqs 14-22)."""
    table = load_gain_table(config_file(gains_file))
    return {"order": table.order, "t_F_s": table.t_F, "epsilon_s": table.epsilon,
            "Q": table.Q.tolist(), "P_F": table.P_F.tolist()}


def realtime_settings(path: Path, loop_priority: int | None = None) -> dict[str, dict]:
    """``{node: {name: value}}`` of the real-time overlay at ``path`` (``config/realtime.yaml``'s
    format), the loop's nodes at ``loop_priority`` instead if given. The nodes check their
    own values at start; checked here: that the overlay is a parameter file of the graph's
    nodes, and that the reference and the recorder run below the loop.

    Raises
    ------
    ParameterError
        ``--realtime`` (or ``--rt-priority``), naming the file, node and value."""
    data = _load_params(path, "--realtime")
    out = {}
    for node, entry in data.items():
        if node not in REALTIME_NODES or not isinstance(entry, dict) \
                or not isinstance(entry.get("ros__parameters"), dict):
            raise ParameterError("--realtime", f"{str(path)!r}: {node!r} is not a section 'NODE: ros__parameters:' "
                                               f"of {', '.join(REALTIME_NODES)}")
        out[node] = dict(entry["ros__parameters"])
    if loop_priority is not None:
        for node in LOOP_NODES:
            out.setdefault(node, {})["realtime_priority"] = loop_priority
    def priority(node):  # a value that is no integer is the node's to refuse at start (exit 2)
        value = out.get(node, {}).get("realtime_priority", 0)
        return value if type(value) is int else 0

    loop = min((priority(n) for n in LOOP_NODES), default=0)
    for node in ("reference", "bag_recorder"):
        below = priority(node)
        if loop and below >= loop:
            raise ParameterError("--rt-priority" if loop_priority is not None else "--realtime",
                                 f"the loop's SCHED_FIFO priority {loop} must exceed {node}'s {below} "
                                 f"({str(path)!r}): nothing outside the loop may preempt it")
    return out


def board_watchdog_problem(seconds: float, fake_board: bool, fake_board_how: str) -> str | None:
    """Why ``seconds`` is no board watchdog for the graph, or None (``hosm-bringup
    --board-watchdog`` and the launch file's ``board_watchdog``): a finite number of
    seconds >= 0 (0: none), and only for ``fake_daq`` (``fake_board``; started by
    ``fake_board_how``), whose ``--watchdog`` models a board's own: a real board's is
    set on the board."""
    if not (math.isfinite(seconds) and seconds >= 0):
        return f"must be a finite number >= 0 s (0: none), got {seconds!r}"
    if seconds and not fake_board:
        return f"is fake_daq's ({fake_board_how}); a real board's watchdog is set on the board"
    return None


def loop_subscriptions(record: bool) -> str:
    """The simulator's ``wait_for_subscriptions`` for the graph of the simulator path (the
    controller and the reference, and the recorder if ``record``): their subscriptions of
    :data:`ENDPOINTS` and :data:`SIMULATOR_SUBSCRIPTIONS`, ``'NODE TOPIC, ...'``, the
    topics relative (the simulator resolves them in its namespace: a namespaced graph
    waits for its own); the launch file's too."""
    nodes = ("controller", "reference") + (("bag_recorder",) if record else ())
    pairs = [(node, topic) for node in nodes for kind, topic in ENDPOINTS[node] if kind == "sub"]
    pairs += [(node, topic) for node, topic in SIMULATOR_SUBSCRIPTIONS if node in nodes]
    return ", ".join(f"{node} {topic.lstrip('/')}" for node, topic in pairs)


def _command(name: str, params_files: list[Path], overrides: dict) -> list[str]:
    exe = Path(sys.executable).parent / name
    argv = ([str(exe)] if exe.is_file() and os.access(exe, os.X_OK)
            else [sys.executable, "-m", "hosm_ros.entry", name])
    if name == "fake_daq":  # not a ROS node: its own options
        for key, value in overrides.items():
            argv += [f"--{key.replace('_', '-')}", str(value)]
        return argv
    argv += ["--ros-args"]
    for path in params_files:
        argv += ["--params-file", str(path)]
    for key, value in overrides.items():
        argv += ["-p", f"{key}:={_value(value)}"]
    return argv


def _environment() -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; would override the range
    if not env.get("ROS_DOMAIN_ID"):
        lo, hi = DOMAIN_ID_RANGE
        env["ROS_DOMAIN_ID"] = str(lo + os.getpid() % (hi - lo + 1))
    if not env.get("AMENT_PREFIX_PATH"):
        env["AMENT_PREFIX_PATH"] = sys.prefix  # the venv is the ROS prefix
    env["PYTHONUNBUFFERED"] = "1"
    env["RCUTILS_COLORIZED_OUTPUT"] = "0"
    return env


# -- the run --------------------------------------------------------------------------
class Bringup:
    """Starts, watches and stops the children."""

    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.params_file = config_file(args.params)
        if not self.params_file.is_file():
            raise ParameterError("--params", f"no such parameter file: {str(self.params_file)!r}")
        params = _load_params(self.params_file)
        periods = {}
        for node, values in resolved_parameters(params, {}, RECORDED_PARAMETERS + ("hardware_driver",)).items():
            if "sampling_period" in values:
                try:
                    periods[node] = float(values["sampling_period"])  # YAML reads 1e-3 as a string
                except (TypeError, ValueError):
                    raise ParameterError("sampling_period", f"{node} in {str(self.params_file)!r}: not a number, "
                                                            f"{values['sampling_period']!r}") from None
        if len(set(periods.values())) > 1:
            raise ParameterError("sampling_period", f"differs between the nodes of {str(self.params_file)!r}: "
                                 + ", ".join(f"{node} {T:g} s" for node, T in periods.items())
                                 + "; the loop has one period")
        if not 0 < args.graph_timeout <= GRAPH_TIMEOUT_MAX:
            raise ParameterError("--graph-timeout", f"must be in (0, {GRAPH_TIMEOUT_MAX:g}] s, got {args.graph_timeout}")
        if args.duration is not None and not args.duration > 0:
            raise ParameterError("--duration", f"must be > 0 s, got {args.duration}")
        if args.rt_priority is not None and not 0 <= args.rt_priority <= 98:
            raise ParameterError("--rt-priority", f"must be in [0, 98], got {args.rt_priority}")
        if args.mass is not None and not args.mass > 0:
            raise ParameterError("--mass", f"must be > 0 kg, got {args.mass}")
        self.hardware = args.driver == "hardware"
        if self.hardware and args.timing != "realtime":
            raise ParameterError("--driver", "hardware runs in real time only (--timing realtime): the board "
                                             "keeps the wall clock")
        if args.daq is not None and not self.hardware:
            raise ParameterError("--daq", "a board is for --driver hardware")
        problem = board_watchdog_problem(args.board_watchdog, args.daq is not None, "--driver hardware --daq fake")
        if problem:
            raise ParameterError("--board-watchdog", problem)
        if self.hardware and args.daq is None and (args.seed is not None or args.mass is not None
                                                   or args.plant is not None):
            raise ParameterError("--seed/--mass/--plant", "set the simulated plant: with a real board (no --daq "
                                                          "fake) there is none")
        # The overlay, unless --rt-priority 0 turns every real-time setting off: in real time
        # the nodes apply it; in lock-step bring-up starts each at its priority (below).
        self.realtime = {} if args.rt_priority == 0 else realtime_settings(config_file(args.realtime),
                                                                            args.rt_priority)
        self.duration = args.duration if args.duration is not None else task_duration(params)
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        self.bag = None if args.no_bag else Path(args.bag or f"bags/{args.mode}-{args.timing}-{stamp}.mcap")
        if self.bag is not None:
            if self.bag.exists():
                raise ParameterError("--bag", f"{str(self.bag)!r} exists already")
            self.bag.parent.mkdir(parents=True, exist_ok=True)
        log = args.log or (str(self.bag.with_suffix(".log")) if self.bag else f"/tmp/hosm-bringup-{stamp}.log")
        self.log_path = Path(log)
        self.env = _environment()
        os.environ.update({k: self.env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID",
                                                       "AMENT_PREFIX_PATH")})
        os.environ.pop("ROS_LOCALHOST_ONLY", None)
        self.children = self._children(params)
        self._log_lock = threading.Lock()
        self._progress: tuple | None = None
        self._stopping = False
        self._status_line = False

    def _children(self, params: dict) -> dict[str, Child]:
        a = self.args
        lockstep = a.timing == "lockstep"
        # /actuator/state subscriptions before sample 0: the controller, the recorder, and
        # the reference (it publishes ahead of the states; in real time the first one
        # starts the task).
        state_subscribers = 2 + (not a.no_bag)
        sim = {"timing": a.timing, "duration": self.duration,
               "wait_for_subscribers": state_subscribers, "wait_for_subscriptions": loop_subscriptions(not a.no_bag),
               "graph_timeout": a.graph_timeout, "progress_period": PROGRESS_PERIOD}
        if a.seed is not None:
            sim["seed"] = a.seed
        if a.mass is not None:
            sim["mass_factor"] = a.mass / PlantParams.mass_nominal  # as hosm-sim --mass
        if a.plant is not None:
            sim["plant"] = a.plant
        sim_time = {"use_sim_time": True} if lockstep else {}
        overrides = {
            "bag_recorder": {**sim_time},
            "controller": {"mode": a.mode, **sim_time},
            # Real time: no reference goes out before the controller and the recorder
            # subscribe (a late subscription gets only the last 200 and counts the rest lost).
            "reference": {**sim_time, **({} if lockstep else {"wait_for_subscribers": 1 + (not a.no_bag)})},
            "plant_simulator": sim,
            "hardware_driver": {},
        }
        driver = DRIVERS[a.driver]
        # What each node starts with, recorded in the bag: the overlay's settings over the file's.
        resolved = resolved_parameters(params, {n: {**self._realtime_of(n), **o} for n, o in overrides.items()},
                                       ("controller", "reference", driver))
        if self.hardware:  # fake_daq: the plant of the simulator's options, on the driver's ports
            board = resolved["hardware_driver"]
            overrides["fake_daq"] = {"port": board["daq_port"], "driver_port": board["local_port"],
                                     "duration": self.duration, "period": board["sampling_period"],
                                     "watchdog": a.board_watchdog,
                                     **{k: v for k, v in (("seed", a.seed), ("mass", a.mass), ("plant", a.plant))
                                        if v is not None}}
        if self.bag is not None:
            controller = resolved["controller"]
            if self.hardware:
                simulated = a.daq is not None
                seed = (a.seed or 0) if simulated else None
                mass = (a.mass or PlantParams.mass_nominal) if simulated else None
            else:
                plant = resolved["plant_simulator"]
                seed = plant["seed"]
                mass = a.mass if a.mass is not None else PlantParams.mass_nominal * float(plant["mass_factor"])
            settings = {
                "mode": a.mode, "timing": a.timing, "driver": a.driver, "daq": a.daq,
                "board_watchdog_s": a.board_watchdog if a.daq is not None else None, "duration_s": self.duration,
                "seed": seed, "mass_kg": mass,
                "gains_file": controller["gains_file"],
                "params_file": str(self.params_file), "ros_domain_id": self.env["ROS_DOMAIN_ID"],
                "started": _dt.datetime.now().isoformat(timespec="seconds"),
                "gain_table": gain_table_settings(controller["gains_file"]),
                "parameters": resolved,
                "realtime": self.realtime,
            }
            overrides["bag_recorder"].update(path=str(self.bag), settings=json.dumps(settings))
        order = HARDWARE_NODES if self.hardware else NODES
        names = [n for n in order if not (n == "bag_recorder" and self.bag is None)
                 and not (n == "fake_daq" and a.daq is None)]
        return {n: self._child(n, overrides[n]) for n in names}

    def _realtime_of(self, name: str) -> dict:
        """The real-time parameters node ``name`` gets from the overlay (and ``--rt-priority``)."""
        if self.args.timing != "realtime" or name not in REALTIME_NODES:
            return {}
        return self.realtime.get(name, {})

    def _child(self, name: str, overrides: dict) -> Child:
        """The child ``name``: its command line (the parameter file, the real-time overlay
        for the nodes that declare its settings, the overrides) and start-up priority."""
        files = [self.params_file]
        priority = 0
        if self.args.timing == "lockstep":
            # Lock-step goes as fast as the loop's messages go round, and a node waiting for a
            # core holds up all: every node at the loop's priority, set on the process at start
            # (no memory locking, no pinning: the run is bounded); 1.1-1.2 x real time instead
            # of 0.2 x on a busy machine (docs/realtime.md). All at one: the loop never sleeps
            # here, and a recorder below it starved and lost 80 % of the states.
            priority = self.realtime.get("plant_simulator", {}).get("realtime_priority", 0)
        elif self.realtime:
            if name in REALTIME_NODES:
                files.append(config_file(self.args.realtime))
                if self.args.rt_priority is not None and name in LOOP_NODES:
                    overrides = {**overrides, "realtime_priority": self.args.rt_priority}
            elif name == "fake_daq":  # the board stands for hardware: the loop's priority
                overrides = {**overrides, "realtime_priority":
                             self.realtime.get("hardware_driver", {}).get("realtime_priority", 0)}
        return Child(name, _command(name, files, overrides), priority)

    # -- output ------------------------------------------------------------------------
    def _say(self, text: str) -> None:
        with self._log_lock:
            if self._status_line:
                sys.stderr.write("\r\033[K")
                self._status_line = False
            sys.stderr.write(text + "\n")
            sys.stderr.flush()

    def _status(self, text: str) -> None:
        with self._log_lock:
            if sys.stderr.isatty():
                sys.stderr.write("\r\033[K" + text)
                self._status_line = True
            else:
                sys.stderr.write(text + "\n")
            sys.stderr.flush()

    def _pump(self, child: Child, log) -> None:
        for raw in child.proc.stdout:
            line = raw.rstrip("\n")
            with self._log_lock:
                log.write(f"[{child.name}] {line}\n")
                log.flush()
            child.lines = (child.lines + [line])[-20:]
            m = _PROGRESS.search(line)
            if m:
                self._progress = (int(m.group(1)), m.group(2), float(m.group(3)), int(m.group(4)))
            elif _ECHO.search(line):
                self._say(f"[{child.name}] {line}")

    def _start(self, children: list[Child], log) -> None:
        """Start ``children``, all of them first, then each at its priority.

        The priority at once, while the child is still starting Python (it creates its
        first thread, the middleware's, at rclpy.init, ~0.4 s later): every thread it
        creates inherits the policy (and it survives the wheels' re-exec, as any execve).
        But only once all are started: a child at SCHED_FIFO keeps this process, at normal
        priority, off its core while it imports, so that on 2 cores starting one after the
        other made two children's imports hold back the third's start (0.7-0.8 s each)."""
        for child in children:
            child.proc = subprocess.Popen(
                child.argv, env=self.env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT, text=True, bufsize=1, start_new_session=True)
            threading.Thread(target=self._pump, args=(child, log), daemon=True).start()
        refused = {}
        for child in children:  # one tight loop: the first child raised competes with this one
            if child.priority:
                try:
                    os.sched_setscheduler(child.proc.pid, os.SCHED_FIFO, os.sched_param(child.priority))
                except (OSError, AttributeError) as exc:
                    refused[child.name] = exc
        for child in children:
            if child.name in refused:
                self._say(f"hosm-bringup: {child.name}: cannot set SCHED_FIFO priority {child.priority} "
                          f"({refused[child.name]}); running with normal scheduling")
            with self._log_lock:
                log.write(f"[bringup] started {child.name} (pid {child.proc.pid}"
                          + (f", SCHED_FIFO {child.priority}" if child.priority and child.name not in refused else "")
                          + f"): {' '.join(child.argv)}\n")

    def _failed(self) -> list[Child]:
        return [c for c in self.children.values()
                if c.returncode is not None and c.returncode != 0 and not c.signalled]

    # -- graph -------------------------------------------------------------------------
    def _wait_for_graph(self) -> None:
        """Until the controller, reference, recorder and driver show their :data:`ENDPOINTS`
        (rclpy query; the hardware path's: imported here, the simulator path runs without)."""
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        use_fastdds_profile()  # as the nodes' init_rclpy does: discovered as quickly
        rclpy.init(args=["--ros-args", "--disable-rosout-logs"],
                   signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node("_hosm_bringup", start_parameter_services=False)
        try:
            deadline = time.monotonic() + self.args.graph_timeout
            missing = ["(nothing queried yet)"]
            while True:
                missing = self._missing_endpoints(node)
                if not missing:
                    return
                if self._failed():
                    return  # reported by the caller
                if time.monotonic() > deadline:
                    raise HosmError(f"the graph did not connect within {self.args.graph_timeout:g} s "
                                    f"(ROS_DOMAIN_ID={self.env['ROS_DOMAIN_ID']}); missing: "
                                    + "; ".join(missing))
                time.sleep(GRAPH_POLL)
        finally:
            node.destroy_node()
            rclpy.try_shutdown()

    def _missing_endpoints(self, node) -> list[str]:
        """What the graph lacks yet, by topic: a node of each name among the endpoints of
        each topic it needs. (Asked by node, rcl answers for the first node of that name,
        and a stale one, a node of a process gone or another test's, left bring-up
        waiting a minute for an endpoint the live node had.)"""
        names = {n for n, ns in node.get_node_names_and_namespaces() if ns == "/"}
        missing = []
        for name, needs in ENDPOINTS.items():
            if name not in self.children:
                continue
            if name not in names:
                missing.append(f"node {name}")
                continue
            for kind, topic in needs:
                query = node.get_subscriptions_info_by_topic if kind == "sub" else node.get_publishers_info_by_topic
                if not any(e.node_name == name and e.node_namespace == "/" for e in query(topic)):
                    missing.append(f"{name} {'subscribed to' if kind == 'sub' else 'publishing'} {topic}")
        return missing

    # -- stop --------------------------------------------------------------------------
    def _interrupt(self, child: Child) -> None:
        if child.proc is not None and child.returncode is None:
            child.signalled = True
            try:
                os.killpg(child.proc.pid, signal.SIGINT)
            except ProcessLookupError:
                pass

    def _reap(self, children: list[Child], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        for child in children:
            if child.proc is None:
                continue
            try:
                child.proc.wait(timeout=max(deadline - time.monotonic(), 0.0))
            except subprocess.TimeoutExpired:
                self._say(f"hosm-bringup: {child.name} did not stop within {timeout:g} s of SIGINT; SIGKILL")
                try:
                    os.killpg(child.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                child.proc.wait()

    def stop(self, loop_ended: bool = False) -> None:
        """SIGINT the nodes still running; reap them. The recorder after the others have
        exited (their last messages sent; it takes what its subscriptions hold before it
        closes), or with ``loop_ended`` (the simulator ended the run) with them.

        At the simulator's end the loop's last messages are in the recorder's subscriptions
        already: the simulator exits once its subscribers have acknowledged its last
        samples (0.1 s and more after the last command came), and the controller
        publishes its last status just after that command; no node publishes on its way
        out. (Until 2026-12-24 the recorder was stopped 0.25 s after the others had
        exited: 0.35 s more of every run.) On the hardware path, or on Ctrl-C, the driver
        and the controller may still be answering: the recorder goes last."""
        self._stopping = True
        first = [c for n, c in self.children.items() if loop_ended or n != "bag_recorder"]
        for child in first:
            self._interrupt(child)
        self._reap(first, STOP_TIMEOUT)
        recorder = self.children.get("bag_recorder")
        if recorder is not None and not loop_ended:
            self._interrupt(recorder)
            self._reap([recorder], STOP_TIMEOUT)

    # -- main loop ---------------------------------------------------------------------
    def run(self) -> int:
        a = self.args
        driver = "simulator" if not self.hardware else "hardware driver, " + ("fake_daq" if a.daq else "a real board")
        realtime = (f", real-time settings {config_file(a.realtime)}" if self.realtime else "")
        self._say(f"hosm-bringup: {a.mode.upper()}, {a.timing}, {driver}, {self.duration:g} s, "
                  f"ROS_DOMAIN_ID={self.env['ROS_DOMAIN_ID']}, parameters {self.params_file}{realtime}, "
                  f"log {self.log_path}")
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "w") as log:
            try:
                return self._run(log)
            except KeyboardInterrupt:
                self._say("hosm-bringup: interrupted; stopping the nodes")
                self.stop()
                return 130
            finally:
                self.stop()

    def _run(self, log) -> int:
        # The child whose end is the run's: the simulator, or fake_daq; a real board: none
        # (bring-up waits --duration itself).
        clock = self.children.get("plant_simulator") or self.children.get("fake_daq")
        if self.hardware:
            self._start([child for child in self.children.values() if child is not clock], log)
            try:
                self._wait_for_graph()
            except HosmError as exc:
                self._say(f"hosm-bringup: error: {exc}")
                return self._report(1)
            if self._failed():
                return self._report(1)
            if clock is not None:
                self._start([clock], log)
        else:  # the simulator waits for the graph itself (wait_for_subscriptions)
            self._start(list(self.children.values()), log)
        start = time.monotonic()
        last_line = 0.0
        period = PROGRESS_PERIOD if sys.stderr.isatty() else NON_TTY_PROGRESS
        while clock.returncode is None if clock is not None else time.monotonic() - start < self.duration:
            if self._failed():
                return self._report(1)
            now = time.monotonic()
            if now - last_line >= period and (self._progress or clock is not self.children.get("plant_simulator")):
                last_line = now
                if self._progress:
                    k, total, t, rate = self._progress
                    self._status(f"hosm-bringup: sample {k}" + (f"/{total}" if total else "")
                                 + f", t = {t:.2f} s simulated, {rate} samples/s, {now - start:.1f} s wall")
                else:  # the board keeps the time: no progress log
                    self._status(f"hosm-bringup: {now - start:.1f} of {self.duration:g} s")
            if clock is not None:
                try:
                    clock.proc.wait(timeout=CHILD_POLL)
                except subprocess.TimeoutExpired:
                    pass
            else:
                time.sleep(CHILD_POLL)
        if clock is not None and clock.returncode != 0:
            return self._report(1)
        self.stop(loop_ended=clock is not None and clock.name == "plant_simulator")
        status = self._report(0)
        if self.bag is not None:
            self._say(f"hosm-bringup: bag {self.bag}" + ("" if self.bag.exists() else " (NOT WRITTEN)"))
        self._say(f"hosm-bringup: log {self.log_path}; done in {time.monotonic() - start:.1f} s")
        return status

    def _report(self, status: int) -> int:
        """Stop everything, name every node that failed; the exit status."""
        self.stop()
        for child in self.children.values():
            rc = child.returncode
            if rc not in (None, 0) and not (child.signalled and rc in (-signal.SIGINT, 130)):
                self._say(f"hosm-bringup: {child.name} exited with status {rc}; its last lines:")
                for line in child.lines[-8:]:
                    self._say(f"    {line}")
                status = 2 if rc == 2 else max(status, 1)
        return status


def _stop_signal(signum, frame):
    raise KeyboardInterrupt  # stop the nodes as on Ctrl-C, rather than orphan them


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # Explicitly: a background job starts with SIGINT ignored, and its children would
    # inherit that (the nodes then ignore our SIGINT until rclpy installs its handler).
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, _stop_signal)
    try:
        bringup = Bringup(args)
    except HosmError as exc:
        print(f"hosm-bringup: error: {exc}", file=sys.stderr)
        return 2
    return bringup.run()


if __name__ == "__main__":
    sys.exit(main())
