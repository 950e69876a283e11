"""What the recording tests share: a ``bag_recorder`` process (test_bag_recorder,
test_bag_directory, test_bag_tools), started as a user starts it, its log (stdout +
stderr) in a file; and the hosm topics with their types as the tests write them into
bags (test_analyze, test_bag_player), spelled out here independently of
``hosm_ros.analysis.EXPECTED_TYPES``, which the analysis checks them against."""

import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

RECORDER = Path(sys.prefix) / 'bin' / 'bag_recorder'
MATCH_TIMEOUT = 30.0  # s: recorder start (~1-2 s) and its graph poll on a busy 2-core machine
STOP_TIMEOUT = 20.0  # s, SIGINT/SIGTERM to exit
TYPES = {
    '/actuator/state': 'hosm_ros_msgs/msg/ActuatorState',
    '/reference': 'hosm_ros_msgs/msg/Reference',
    '/actuator/command': 'hosm_ros_msgs/msg/ValveCommand',
    '/controller/status': 'hosm_ros_msgs/msg/ControllerStatus',
    '/plant/truth': 'hosm_ros_msgs/msg/PlantTruth',
}


class Recorder:
    """``bag_recorder -p path:=PATH ROS_ARGS...`` (default path ``tmp_path/x.mcap``).

    ``file_size_limit`` (bytes): RLIMIT_FSIZE of the process, with SIGXFSZ ignored, so
    that a write past it fails with EFBIG as on a full disk.
    """

    def __init__(self, tmp_path, *ros_args, path=None, file_size_limit=None):
        self.path = path or tmp_path / 'x.mcap'
        self.log_path = tmp_path / f'recorder_{os.getpid()}_{time.monotonic_ns()}.log'
        self._log = open(self.log_path, 'wb')

        def limit_file_size():
            resource.setrlimit(resource.RLIMIT_FSIZE, (file_size_limit, file_size_limit))
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of a kill
        env = dict(os.environ)
        assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
        self.proc = subprocess.Popen([str(RECORDER), '--ros-args', '-p', f'path:={self.path}', *ros_args],
                                     env=env, stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True,
                                     preexec_fn=None if file_size_limit is None else limit_file_size)

    def wait_matched(self, publishers):
        """Until every publisher of ``publishers`` has a subscription (the recorder's)."""
        deadline = time.monotonic() + MATCH_TIMEOUT
        while any(p.get_subscription_count() == 0 for p in publishers):
            assert self.proc.poll() is None, f'recorder exited early:\n{self.log}'
            assert time.monotonic() < deadline, f'recorder never subscribed:\n{self.log}'
            time.sleep(0.05)

    def stop(self, sig=signal.SIGINT, timeout=STOP_TIMEOUT):
        """Send ``sig`` and return the exit status (SIGKILL after ``timeout`` s)."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            self._log.close()

    @property
    def log(self):
        return self.log_path.read_text(errors='replace')
