# SPDX-License-Identifier: Apache-2.0
"""The hosm_ros graph for a ROS 2 install with ``launch_ros`` (``ros2 launch hosm_ros hosm.launch.py``).

    ros2 launch hosm_ros hosm.launch.py mode:=mimo timing:=lockstep bag:=bags/run.mcap
    ros2 launch hosm_ros hosm.launch.py driver:=hardware daq:=fake     # the hardware path, fake_daq as board
    ros2 launch hosm_ros hosm.launch.py driver:=hardware daq:=fake board_watchdog:=0.05  # with a board watchdog
    ros2 launch hosm_ros hosm.launch.py plant:=paper                   # the paper's plant (model (1))

Without ``bag:=``, each launch records a new ``bags/run-<time>.mcap`` (the recorder
refuses to overwrite a bag).

The same nodes and parameters as ``hosm-bringup``: ``driver:=simulator`` (default)
starts ``plant_simulator``; ``driver:=hardware`` starts ``hardware_driver`` instead,
and with ``daq:=fake`` also ``fake_daq`` as the board (``daq:=none``, the default: a
real board on the parameter file's ``daq_address``/``daq_port``). In real time
(``timing:=realtime``, the default) the real-time overlay (``realtime:=``, default
the package's ``config/realtime.yaml``, which ``hosm-bringup`` reads too) is passed
after ``params`` to every node; ``fake_daq`` gets ``hardware_driver``'s priority.
In lock-step every node is started under ``chrt -f`` at the loop's priority (the
loop then goes as fast as its messages, not as the scheduler lets it). With the
simulator, as with ``hosm-bringup``, every node starts at once and the simulator waits
before sample 0 until the graph is connected (its subscribers, and the subscriptions
of ``hosm_ros.bringup.loop_subscriptions``: the controller's and the recorder's).
Differences from ``hosm-bringup``: on the hardware path no check that the graph is
connected before the board starts (``fake_daq`` starts with the rest and waits for
the driver's first command), and the launch ends when the simulator or ``fake_daq``
exits (``duration`` > 0; with a real board, on Ctrl-C).
"""

import datetime
import math
import os
import resource
import sys

import yaml
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, ExecuteProcess, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from hosm_ros.bringup import REALTIME_NODES, board_watchdog_problem, loop_subscriptions


def _may_set_fifo(priority: int) -> bool:
    return os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= priority


def _graph(context):
    value = {name: LaunchConfiguration(name).perform(context)
             for name in ("mode", "timing", "duration", "bag", "record", "params", "realtime", "driver", "daq",
                          "plant", "board_watchdog")}
    if value["driver"] not in ("simulator", "hardware") or value["daq"] not in ("none", "fake"):
        raise ValueError(f"driver:={value['driver']} daq:={value['daq']}: driver is simulator or hardware, "
                         "daq none or fake")
    lockstep = value["timing"] == "lockstep"
    hardware = value["driver"] == "hardware"
    if hardware and lockstep:
        raise ValueError("driver:=hardware runs in real time only (timing:=realtime)")
    try:
        board_watchdog = float(value["board_watchdog"])
    except ValueError:
        board_watchdog = math.nan
    problem = board_watchdog_problem(board_watchdog, hardware and value["daq"] == "fake", "driver:=hardware daq:=fake")
    if problem:
        raise ValueError(f"board_watchdog:={value['board_watchdog']} {problem}")
    record = value["record"] == "true"
    params = value["params"]
    with open(value["realtime"]) as f:
        realtime = {node: entry["ros__parameters"] for node, entry in (yaml.safe_load(f) or {}).items()}
    files = {name: [params] + ([] if lockstep else [value["realtime"]]) for name in REALTIME_NODES}

    # Lock-step: every node at the loop's priority (it never sleeps: a node below it would
    # starve); real time: none (each node applies its section of the overlay itself).
    loop_priority = realtime.get("plant_simulator", {}).get("realtime_priority", 0) if lockstep else 0
    prefix = f"chrt -f {loop_priority}" if loop_priority and _may_set_fifo(loop_priority) else None

    sim_time = {"use_sim_time": lockstep}
    def node(name, **options):
        """Node ``name`` of hosm_ros, its process labelled after it in the output (not
        after ``chrt``, the first word of its command line in lock-step)."""
        return Node(package="hosm_ros", executable=name, name=name, exec_name=name, output="screen", **options)

    actions = []
    if record:
        actions.append(node("bag_recorder", prefix=prefix,
                            parameters=files["bag_recorder"] + [{"path": value["bag"], **sim_time}]))
    actions += [
        node("controller", prefix=prefix, parameters=files["controller"] + [{"mode": value["mode"], **sim_time}]),
        node("reference", prefix=prefix,
             parameters=files["reference"] + [{**sim_time, "wait_for_subscribers": 2 if record else 1}]),
    ]
    if hardware:
        actions.append(node("hardware_driver", parameters=files["hardware_driver"]))
        if value["daq"] == "none":
            return actions
        with open(params) as f:
            board = {"daq_port": 61100, "local_port": 61101,
                     **(yaml.safe_load(f) or {}).get("hardware_driver", {}).get("ros__parameters", {})}
        priority = realtime.get("hardware_driver", {}).get("realtime_priority", 0)
        clock = ExecuteProcess(cmd=[sys.executable, "-m", "hosm_ros.entry", "fake_daq", "--port",
                                    str(board["daq_port"]), "--driver-port", str(board["local_port"]),
                                    "--duration", value["duration"], "--realtime-priority", str(priority),
                                    "--watchdog", value["board_watchdog"]]
                               + (["--plant", value["plant"]] if value["plant"] else []),
                               name="fake_daq", output="screen")
    else:
        clock = node("plant_simulator", prefix=prefix, parameters=files["plant_simulator"] + [{
            "timing": value["timing"], "duration": float(value["duration"]), "graph_timeout": 60.0,
            "wait_for_subscribers": 3 if record else 2, "wait_for_subscriptions": loop_subscriptions(record),
            **({"plant": value["plant"]} if value["plant"] else {})}])
    return actions + [clock, RegisterEventHandler(OnProcessExit(
        target_action=clock, on_exit=[EmitEvent(event=Shutdown(reason="run done"))]))]


def generate_launch_description():
    share = FindPackageShare("hosm_ros")
    return LaunchDescription([
        DeclareLaunchArgument("mode", default_value="siso", description="siso | mimo"),
        DeclareLaunchArgument("timing", default_value="realtime", description="lockstep | realtime"),
        DeclareLaunchArgument("duration", default_value="6.048", description="s of simulated time"),
        DeclareLaunchArgument("bag", default_value=f"bags/run-{datetime.datetime.now():%Y%m%d-%H%M%S}.mcap",
                              description="MCAP file to write (it must not exist)"),
        DeclareLaunchArgument("record", default_value="true", description="start the bag recorder"),
        DeclareLaunchArgument("params", description="parameter file",
                              default_value=PathJoinSubstitution([share, "config", "hosm.yaml"])),
        DeclareLaunchArgument("realtime", description="real-time overlay (its priorities in lock-step too)",
                              default_value=PathJoinSubstitution([share, "config", "realtime.yaml"])),
        DeclareLaunchArgument("driver", default_value="simulator", description="simulator | hardware"),
        DeclareLaunchArgument("plant", default_value="",
                              description="plant preset of the simulator or fake_daq: bench | paper (default: the "
                              "parameter file's, bench)"),
        DeclareLaunchArgument("daq", default_value="none",
                              description="with driver:=hardware: fake (start fake_daq as the board) | none"),
        DeclareLaunchArgument("board_watchdog", default_value="0.0",
                              description="with daq:=fake: s without any command after which the board applies "
                              "0 V itself (fake_daq --watchdog; 0: none)"),
        OpaqueFunction(function=_graph),
    ])
