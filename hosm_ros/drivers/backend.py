# SPDX-License-Identifier: Apache-2.0
"""The I/O backend interface of ``hardware_driver``: how raw samples come in and counts go out.

The ros2_control split (``hardware_interface::SystemInterface``: ``read`` /
``write``) in miniature: the node knows calibration, topics and the watchdog; a
backend knows only the board. One is chosen by the node's ``backend`` parameter
from :data:`BACKENDS`:

``udp`` (:class:`UdpBackend`)
    The board (or :mod:`hosm_ros.drivers.fake_daq`) sends one
    :class:`~hosm_ros.drivers.udp.RawSample` datagram per period to
    ``local_port`` and receives :class:`~hosm_ros.drivers.udp.RawCommand`
    datagrams on ``daq_address:daq_port`` (:mod:`hosm_ros.drivers.udp`).

A new board (comedi, EtherCAT, a vendor SDK) is a subclass of :class:`DaqBackend`
registered in :data:`BACKENDS`; the node and its contract stay as they are.

Threading: :meth:`DaqBackend.read` is called from one thread (the driver's
sample loop) and :meth:`DaqBackend.write` from others (the command callback, the
watchdog), never concurrently with each other for ``write`` (the node holds a
lock); an implementation must allow ``read`` and ``write`` to overlap.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable

from hosm_ros.core.errors import ParameterError

from .udp import DriverSocket, RawCommand, RawSample

__all__ = ["DaqBackend", "UdpBackend", "BACKENDS", "create_backend", "RawSample", "RawCommand"]


class DaqBackend(ABC):
    """A data-acquisition board as the driver sees it: samples of volts in, DAC counts out."""

    #: The name the ``backend`` parameter selects it by.
    name: str = ""

    @abstractmethod
    def open(self) -> None:
        """Acquire the board (sockets, device files). Raises :class:`ParameterError` on a bad setting."""

    @abstractmethod
    def read(self, timeout: float) -> RawSample | None:
        """The next raw sample, waiting at most ``timeout`` s (0: do not wait); None if none came.

        Samples are returned oldest first; ``RawSample.received_ns`` is the system
        clock at their reception.
        """

    @abstractmethod
    def write(self, command: RawCommand) -> bool:
        """Send DAC counts to the valves at once; False if it could not be sent."""

    @abstractmethod
    def close(self) -> None:
        """Release the board. Idempotent."""

    def counters(self) -> dict[str, int]:
        """Transport counters for the driver's summary (invalid datagrams, send errors ...)."""
        return {}

    def describe(self) -> str:
        """One line for the start-up log."""
        return self.name

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()


class UdpBackend(DaqBackend):
    """The UDP board of :mod:`hosm_ros.drivers.udp` (the shipped backend).

    Parameters
    ----------
    daq_address : str
        IPv4 address of the board (default 127.0.0.1).
    daq_port : int
        UDP port the board receives commands on (and sends samples from).
    local_port : int
        UDP port the driver receives samples on.
    """

    name = "udp"

    def __init__(self, daq_address: str, daq_port: int, local_port: int):
        self.socket = DriverSocket(daq_address, daq_port, local_port)

    def open(self) -> None:
        self.socket.open()

    def read(self, timeout: float) -> RawSample | None:
        sample = self.socket.read()
        if sample is None and timeout > 0.0 and self.socket.wait(timeout):
            sample = self.socket.read()
        return sample

    def write(self, command: RawCommand) -> bool:
        return self.socket.write(command)

    def close(self) -> None:
        self.socket.close()

    def counters(self) -> dict[str, int]:
        s = self.socket
        return {"invalid_datagrams": s.invalid, "foreign_datagrams": s.foreign, "send_errors": s.send_errors}

    def describe(self) -> str:
        s = self.socket
        return (f"udp: samples on {s.local_address}:{s.local_port}, commands to "
                f"{s.peer[0]}:{s.peer[1]}")


#: Backend name -> factory taking the node's ``daq_address``, ``daq_port``, ``local_port``.
BACKENDS: dict[str, Callable[..., DaqBackend]] = {"udp": UdpBackend}


def create_backend(name: str, **options) -> DaqBackend:
    """The backend called ``name``, built with ``options``; :class:`ParameterError` (``backend``) if unknown."""
    factory = BACKENDS.get(name)
    if factory is None:
        raise ParameterError("backend", f"must be one of {', '.join(repr(n) for n in BACKENDS)}, got {name!r}")
    return factory(**options)
