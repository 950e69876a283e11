"""``hosm-replay``: one command for the player, the controller and the recorder of
docs/replay.md, and the comparison.

A short lock-step run is recorded with ``hosm-bringup``; replayed with its own tuning,
the commands are those recorded, bit for bit; replayed with ``-p implicit_horizon:=0.03``,
they are those of the control law run off-line on the recorded states with that horizon
(an independent computation, :func:`test_ros2_cli.offline_commands`). (Not alpha: the
implicit law's switching gain only bounds its switching term, and while the surface is
held a new alpha changes the commands by rounding only.) Bad usage and a
parameter the controller refuses exit 2 naming the culprit.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("rclpy")

from hosm_ros.bag import read_bag, read_metadata  # noqa: E402
from test_ros2_cli import offline_commands  # noqa: E402

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
TIMEOUT = 600  # s, a replay of 1 s of lock-step data on a busy 2-core machine


@pytest.fixture(scope="module")
def run(tmp_path_factory, ros_env_module):
    bag = tmp_path_factory.mktemp("replay") / "run.mcap"
    done = subprocess.run([str(BIN / "hosm-bringup"), "--timing", "lockstep", "--duration", "1.0", "--bag", str(bag)],
                          env=ros_env_module, capture_output=True, text=True, timeout=TIMEOUT, stdin=subprocess.DEVNULL)
    assert done.returncode == 0, done.stderr[-3000:]
    return bag


@pytest.fixture(scope="module")
def ros_env_module():
    import os

    env = dict(os.environ)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    return env


def replay(env, *args):
    return subprocess.run([str(BIN / "hosm-replay"), *map(str, args)], env=env, capture_output=True, text=True,
                          timeout=TIMEOUT, stdin=subprocess.DEVNULL)


def commands(bag, topic):
    return {c.sample: (c.u_p, c.u_n) for c in read_bag(bag, [topic])[topic]}


def compared(out: Path, n: int) -> int:
    """How many samples, from 0, the replay must match: all, unless the player reported a
    state it got no answer to (its lock-step holds back a /reference logged at the same
    instant as that state, after it, which a loaded recording has: the controller then
    waits for it, the player goes on after 1 s and the controller misses that state);
    a known limit of bag_player's lock-step, reported, not hidden: the log names them."""
    skipped = [int(k) for k in re.findall(r"no answer to sample (\d+)", out.with_suffix(".log").read_text())]
    if skipped:
        print(f"bag_player reported no answer to samples {skipped}: compared up to {min(skipped)}")
    return min(skipped, default=n)


def test_the_same_tuning_gives_the_recorded_commands(run, tmp_path, ros_env_module):
    out = tmp_path / "same.mcap"
    done = replay(ros_env_module, run, "--out", out, "--compare")
    assert done.returncode == 0, done.stderr[-3000:]
    original, replayed = commands(run, "/actuator/command"), commands(out, "/replay/command")
    upto = compared(out, len(original))
    assert upto > 0 and len(original) > 900
    assert [replayed.get(k) for k in range(upto)] == [original[k] for k in range(upto)]
    assert "commands, replayed - original" in done.stdout, done.stdout  # the comparison printed
    if upto == len(original):  # nothing lost: the comparison says the commands are the same
        assert re.search(r"max \|du\| \(V\)\s+0\s+0", done.stdout), done.stdout
    assert f"replayed {run} in" in done.stderr, done.stderr  # the progress line's last
    assert read_metadata(out)["hosm_ros"]["replay_of"] == str(run)


def test_another_horizon_gives_the_law_off_line(run, tmp_path, ros_env_module):
    out = tmp_path / "h30.mcap"
    done = replay(ros_env_module, run, "-p", "implicit_horizon:=0.03", "--out", out)
    assert done.returncode == 0, done.stderr[-3000:]
    messages = read_bag(run, ["/actuator/state", "/reference"])
    refs = {(r.header.stamp.sec, r.header.stamp.nanosec): r for r in messages["/reference"]}
    states = messages["/actuator/state"]
    started = json.loads(read_metadata(run)["hosm_ros"]["parameters"])["controller"]  # as hosm-bringup records
    assert started["implicit_horizon"] != 0.03
    expected = offline_commands(states, [refs[(s.header.stamp.sec, s.header.stamp.nanosec)] for s in states],
                                {**started, "implicit_horizon": 0.03}, None, 0.0)
    replayed = commands(out, "/replay/command")
    upto = compared(out, len(states))
    assert upto > 0
    assert [replayed.get(k) for k in range(upto)] == expected[:upto]
    recorded = commands(run, "/actuator/command")
    assert max(abs(replayed[k][0] - recorded[k][0]) for k in range(upto) if k in recorded) > 0.01  # V: it acts
    assert read_metadata(out)["hosm_ros"]["implicit_horizon"] == "0.03"


@pytest.mark.parametrize("args, why", [
    (["-p", "alpha=400"], "-p: 'alpha=400': expected NAME:=VALUE"),
    (["--params", "no_such.yaml"], "no such parameter file"),
    (["-p", "alpha:=-1.0"], "invalid parameter alpha"),  # the controller's own check
])
def test_bad_usage_exits_2_naming_it(run, tmp_path, ros_env_module, args, why):
    done = replay(ros_env_module, run, *args, "--out", tmp_path / "bad.mcap")
    assert done.returncode == 2, done.stderr[-3000:]
    assert why in done.stderr, done.stderr[-3000:]


def test_a_bag_without_states_is_refused(tmp_path, ros_env_module):
    done = replay(ros_env_module, tmp_path / "missing.mcap")
    assert done.returncode == 2 and "no such file or directory" in done.stderr, done.stderr
