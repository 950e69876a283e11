# SPDX-License-Identifier: Apache-2.0
"""The hosm_ros graph for a ROS 2 install with ``launch_ros`` (``ros2 launch hosm_ros hosm.launch.py``).

    ros2 launch hosm_ros hosm.launch.py mode:=mimo timing:=lockstep bag:=bags/run.mcap

Without ``bag:=``, each launch records a new ``bags/run-<time>.mcap`` (the recorder
refuses to overwrite a bag).

The same four nodes and parameters as ``hosm-bringup``, which is what this
repository tests (launch is not installable from PyPI wheels, so this file is
not exercised by the test suite). Differences: no check that the graph is
connected before the simulator starts (its own wait covers its subscribers), and
the launch ends when the simulator exits (``duration`` > 0).
"""

import datetime

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.conditions import IfCondition
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution, PythonExpression
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare


def generate_launch_description():
    mode = LaunchConfiguration("mode")
    timing = LaunchConfiguration("timing")
    duration = LaunchConfiguration("duration")
    bag = LaunchConfiguration("bag")
    record = LaunchConfiguration("record")
    params = LaunchConfiguration("params")
    lockstep = PythonExpression(["'", timing, "' == 'lockstep'"])

    simulator = Node(
        package="hosm_ros", executable="plant_simulator", name="plant_simulator", output="screen",
        parameters=[params, {"timing": timing, "duration": duration, "graph_timeout": 60.0,
                             "settle_time": 0.5,
                             "wait_for_subscribers": PythonExpression(["3 if '", record, "' == 'true' else 2"])}],
    )
    return LaunchDescription([
        DeclareLaunchArgument("mode", default_value="siso", description="siso | mimo"),
        DeclareLaunchArgument("timing", default_value="realtime", description="lockstep | realtime"),
        DeclareLaunchArgument("duration", default_value="6.048", description="s of simulated time"),
        DeclareLaunchArgument("bag", default_value=f"bags/run-{datetime.datetime.now():%Y%m%d-%H%M%S}.mcap",
                              description="MCAP file to write (it must not exist)"),
        DeclareLaunchArgument("record", default_value="true", description="start the bag recorder"),
        DeclareLaunchArgument("params", description="parameter file",
                              default_value=PathJoinSubstitution([FindPackageShare("hosm_ros"), "config",
                                                                  "hosm.yaml"])),
        Node(package="hosm_ros", executable="bag_recorder", name="bag_recorder", output="screen",
             condition=IfCondition(record),
             parameters=[params, {"path": bag, "use_sim_time": lockstep}]),
        Node(package="hosm_ros", executable="controller", name="controller", output="screen",
             parameters=[params, {"mode": mode, "use_sim_time": lockstep}]),
        Node(package="hosm_ros", executable="reference", name="reference", output="screen",
             parameters=[params, {"use_sim_time": lockstep,
                                  "wait_for_subscribers": PythonExpression(["2 if '", record, "' == 'true' else 1"])}]),
        simulator,
        RegisterEventHandler(OnProcessExit(target_action=simulator,
                                           on_exit=[EmitEvent(event=Shutdown(reason="simulation done"))])),
    ])
