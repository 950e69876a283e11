"""Shared pytest set-up for hosm_ros.

At import time (before any test or subprocess starts) every process of this pytest
run is kept on this machine and on a DDS domain of its own:

* ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``: no discovery traffic leaves the host;
* ``ROS_DOMAIN_ID`` derived from this process's PID (1-100, inside the 0-101 range
  Fast DDS accepts on Linux), so parallel test runs do not see each other's nodes.
  ``HOSM_TEST_ROS_DOMAIN_ID`` overrides it, e.g. to watch a test from another shell;
* ``AMENT_PREFIX_PATH`` starting with this interpreter's prefix (the venv is the ROS
  install prefix), so ``ament_index_python`` finds the packages even without make.

Subprocesses inherit ``os.environ``; the :func:`ros_env` fixture returns a copy of it
for ``subprocess`` calls that want to add variables of their own. :func:`node` is an
rclpy node of the test process on a context of its own.

After each test module, :func:`no_node_outlives_its_module` looks for processes of this
run's domain that are still alive (a node a test started and did not stop): such a node
answers the next module's states, or publishes on its topics, so it is killed and the
module fails with its name.
"""

import os
import signal
import sys
import time

import pytest

ROS_DOMAIN_ID = int(os.environ.get('HOSM_TEST_ROS_DOMAIN_ID', os.getpid() % 100 + 1))
if not 0 <= ROS_DOMAIN_ID <= 101:
    raise pytest.UsageError(f'HOSM_TEST_ROS_DOMAIN_ID={ROS_DOMAIN_ID} is outside 0-101')

os.environ['ROS_DOMAIN_ID'] = str(ROS_DOMAIN_ID)
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.pop('ROS_LOCALHOST_ONLY', None)  # deprecated in Jazzy; would override the range
_ament = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
if sys.prefix not in _ament:
    os.environ['AMENT_PREFIX_PATH'] = os.pathsep.join([sys.prefix] + _ament)


def pytest_report_header(config):
    return (f'ROS_DOMAIN_ID={ROS_DOMAIN_ID} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST '
            f'AMENT_PREFIX_PATH={os.environ["AMENT_PREFIX_PATH"]}')


@pytest.fixture
def ros_env():
    """A fresh copy of the isolated ROS environment, for ``subprocess`` ``env=``."""
    env = dict(os.environ)
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert env['ROS_DOMAIN_ID'] == str(ROS_DOMAIN_ID)
    return env


@pytest.fixture(scope='module')
def node(request):
    """A node of this process, named after the test module, on its own context (so that
    rclpy's signal handlers and other modules' contexts stay out of it)."""
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    n = rclpy.create_node(request.module.__name__.rpartition('.')[2], context=context)
    yield n
    n.destroy_node()
    rclpy.shutdown(context=context)


@pytest.fixture(scope='module')
def node_executor(node):
    """:func:`node` with a single-threaded executor for the test to spin: ``(node, executor)``."""
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    yield node, executor
    executor.shutdown()


# The executables that join the domain (setup.py's nodes and the commands that start them).
_NODE_EXECUTABLES = {'plant_simulator', 'controller', 'reference', 'bag_recorder', 'bag_player',
                     'hardware_driver', 'fake_daq', 'hosm-bringup', 'hosm-replay'}
LEAK_GRACE = 10.0  # s a stopped node may take to exit before it counts as left running


def _domain_nodes() -> dict[int, str]:
    """pid -> command line of the processes on this run's ROS_DOMAIN_ID that run one of
    our executables (from /proc: their environment and argv), this process excluded."""
    mark = f'ROS_DOMAIN_ID={ROS_DOMAIN_ID}'.encode()
    found = {}
    for entry in os.listdir('/proc'):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            with open(f'/proc/{entry}/environ', 'rb') as f:
                if mark not in f.read().split(b'\0'):
                    continue
            with open(f'/proc/{entry}/cmdline', 'rb') as f:
                argv = [a.decode(errors='replace') for a in f.read().split(b'\0') if a]
        except OSError:  # gone meanwhile, or not ours to read
            continue
        names = {os.path.basename(a) for a in argv[:3]}
        if names & _NODE_EXECUTABLES or (
                len(argv) > 2 and os.path.basename(argv[1]) == 'ros2' and argv[2] in ('launch', 'run')):
            found[int(entry)] = ' '.join(argv)[:200]
    return found


@pytest.fixture(scope='module', autouse=True)
def no_node_outlives_its_module(request):
    yield
    deadline = time.monotonic() + LEAK_GRACE
    while (left := _domain_nodes()) and time.monotonic() < deadline:
        time.sleep(0.25)
    if left:
        for pid in left:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        pytest.fail(f'{request.module.__name__} left nodes running on ROS_DOMAIN_ID={ROS_DOMAIN_ID} '
                    f'(killed now): ' + '; '.join(f'{pid}: {cmd}' for pid, cmd in left.items()), pytrace=False)
