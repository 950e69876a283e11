# SPDX-License-Identifier: Apache-2.0
"""The hardware side: calibration, the DAQ wire format and I/O backends (no ROS here).

* :mod:`~hosm_ros.drivers.calibration`: the unit conversions of a bench (sensor
  volts to SI, command volts to DAC counts) and their inverses, loaded from YAML.
* :mod:`~hosm_ros.drivers.udp`: the datagrams between the driver and the DAQ, and
  the sockets of both ends (127.0.0.1 by default).
* :mod:`~hosm_ros.drivers.backend`: the pluggable :class:`DaqBackend` interface
  the ``hardware_driver`` node talks to, and the registry selecting one by name.
* :mod:`~hosm_ros.drivers.fake_daq`: a stand-in I/O board running the simulated
  plant in real time (the ``fake_daq`` executable).

The node itself is :mod:`hosm_ros.nodes.hardware_driver`; the contract it keeps is
``docs/hardware-contract.md``.
"""
