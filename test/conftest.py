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
"""

import os
import sys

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
