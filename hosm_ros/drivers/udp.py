# SPDX-License-Identifier: Apache-2.0
"""The wire between the driver and the DAQ: two fixed little-endian UDP datagrams.

Sample (DAQ to driver, one per sampling period), :data:`SAMPLE_FORMAT`, 56 bytes::

    offset  type      field
    0       char[4]   magic b"HSMS"
    4       uint16    version (1)
    6       uint16    flags (reserved, 0)
    8       uint64    seq: the DAQ's sample counter, +1 per period (a jump = samples skipped)
    16      int64     t_ns: the sample instant, ns since the Unix epoch, on the DAQ's
                      clock (the host's system clock, or one synchronized to it)
    24      float64   position sensor, V
    32      float64   velocity sensor, V
    40      float64   chamber-P pressure sensor, V
    48      float64   chamber-N pressure sensor, V

Command (driver to DAQ), :data:`COMMAND_FORMAT`, 24 bytes::

    0       char[4]   magic b"HSMC"
    4       uint16    version (1)
    6       uint16    flags: bit 0 FLAG_SAFE, the driver's safe command (watchdog, start, exit)
    8       uint64    seq: the DAQ sample this command answers (for a safe command, the
                      last sample the driver read)
    16      int32     chamber-P valve DAC counts
    20      int32     chamber-N valve DAC counts

A datagram of another size, magic or version is not decoded (:class:`WireError`);
the sockets count and drop it. Both ends bind to a fixed port and send to the
other's; by default everything stays on 127.0.0.1.

:class:`DriverSocket` is the driver's end (``read() -> RawSample | None``,
``write(command)``), :class:`DaqSocket` the board's (the fake DAQ's). Both are
non-blocking; :meth:`UdpEndpoint.wait` blocks until a datagram is readable or a
timeout. Each datagram read carries its reception time (kernel time stamp,
``SO_TIMESTAMPNS``, on the system clock).
"""

from __future__ import annotations

import errno
import ipaddress
import select
import socket
import struct
import sys
import time
from dataclasses import dataclass

from hosm_ros.core.errors import HosmError, ParameterError

__all__ = [
    "SAMPLE_FORMAT",
    "COMMAND_FORMAT",
    "SAMPLE_SIZE",
    "COMMAND_SIZE",
    "VERSION",
    "FLAG_SAFE",
    "WireError",
    "RawSample",
    "RawCommand",
    "pack_sample",
    "unpack_sample",
    "pack_command",
    "unpack_command",
    "UdpEndpoint",
    "DriverSocket",
    "DaqSocket",
    "bind_address_for",
]

SAMPLE_MAGIC = b"HSMS"
COMMAND_MAGIC = b"HSMC"
VERSION = 1
FLAG_SAFE = 0x0001
SAMPLE_FORMAT = struct.Struct("<4sHHQq4d")
COMMAND_FORMAT = struct.Struct("<4sHHQ2i")
SAMPLE_SIZE = SAMPLE_FORMAT.size  # 56
COMMAND_SIZE = COMMAND_FORMAT.size  # 24
RECV_BUFFER = 2048  # bytes: larger than any datagram of the format, so an odd one is seen whole
_TIMESPEC = struct.Struct("@ll")  # struct timespec of SCM_TIMESTAMPNS
# SO_TIMESTAMPNS (= SCM_TIMESTAMPNS) is 35 on Linux; Python's socket module does not name it.
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
_ANC_SIZE = socket.CMSG_SPACE(_TIMESPEC.size) if _SO_TIMESTAMPNS is not None else 0


class WireError(HosmError):
    """A datagram that is not a sample or command of this format."""


@dataclass(frozen=True, slots=True)
class RawSample:
    """One DAQ sample: four sensor voltages (V) at ``t_ns``, counter ``seq``."""

    seq: int
    t_ns: int
    volts: tuple[float, float, float, float]  # position, velocity, pressure_p, pressure_n
    flags: int = 0
    received_ns: int = 0  # system clock at reception (filled by the receiving socket)


@dataclass(frozen=True, slots=True)
class RawCommand:
    """DAC counts for the two valves, answering DAQ sample ``seq``."""

    seq: int
    counts: tuple[int, int]  # u_p, u_n
    flags: int = 0
    received_ns: int = 0

    @property
    def safe(self) -> bool:
        return bool(self.flags & FLAG_SAFE)


def pack_sample(sample: RawSample) -> bytes:
    return SAMPLE_FORMAT.pack(SAMPLE_MAGIC, VERSION, sample.flags, sample.seq, sample.t_ns, *sample.volts)


def unpack_sample(data: bytes, received_ns: int = 0) -> RawSample:
    """Decode a sample datagram; :class:`WireError` if it is not one."""
    if len(data) != SAMPLE_SIZE:
        raise WireError(f"sample datagram of {len(data)} bytes, expected {SAMPLE_SIZE}")
    magic, version, flags, seq, t_ns, p, v, pp, pn = SAMPLE_FORMAT.unpack(data)
    if magic != SAMPLE_MAGIC:
        raise WireError(f"sample datagram with magic {magic!r}, expected {SAMPLE_MAGIC!r}")
    if version != VERSION:
        raise WireError(f"sample datagram of version {version}, expected {VERSION}")
    return RawSample(seq, t_ns, (p, v, pp, pn), flags, received_ns)


def pack_command(command: RawCommand) -> bytes:
    return COMMAND_FORMAT.pack(COMMAND_MAGIC, VERSION, command.flags, command.seq, *command.counts)


def unpack_command(data: bytes, received_ns: int = 0) -> RawCommand:
    """Decode a command datagram; :class:`WireError` if it is not one."""
    if len(data) != COMMAND_SIZE:
        raise WireError(f"command datagram of {len(data)} bytes, expected {COMMAND_SIZE}")
    magic, version, flags, seq, c_p, c_n = COMMAND_FORMAT.unpack(data)
    if magic != COMMAND_MAGIC:
        raise WireError(f"command datagram with magic {magic!r}, expected {COMMAND_MAGIC!r}")
    if version != VERSION:
        raise WireError(f"command datagram of version {version}, expected {VERSION}")
    return RawCommand(seq, (c_p, c_n), flags, received_ns)


def bind_address_for(peer: str) -> str:
    """The local address to bind for talking to ``peer``: loopback for a loopback peer.

    A peer elsewhere (a real board on a network) needs the wildcard address.
    Raises :class:`ParameterError` (``daq_address``) if ``peer`` is not an IPv4 address.
    """
    try:
        address = ipaddress.IPv4Address(peer)
    except ValueError:
        raise ParameterError("daq_address", f"must be an IPv4 address such as '127.0.0.1', got {peer!r}") \
            from None
    return "127.0.0.1" if address.is_loopback else "0.0.0.0"


def _check_port(name: str, port: int) -> int:
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise ParameterError(name, f"must be a UDP port in [1, 65535], got {port!r}")
    return port


class UdpEndpoint:
    """A non-blocking UDP socket bound to ``(local_address, local_port)``, talking to one peer.

    Datagrams from any other source address are dropped (counted in
    ``foreign``); undecodable ones are counted in ``invalid``; failed sends in
    ``send_errors``.
    """

    # How errors name the two ports (the driver's parameters; the fake DAQ's options).
    PORT_NAMES = ("peer_port", "local_port")

    def __init__(self, peer_address: str, peer_port: int, local_port: int, local_address: str | None = None):
        self.local_address = bind_address_for(peer_address) if local_address is None else local_address
        self.peer = (peer_address, _check_port(self.PORT_NAMES[0], peer_port))
        self.local_port = _check_port(self.PORT_NAMES[1], local_port)
        self.sock: socket.socket | None = None
        self._timestamps = False  # kernel reception stamps (SO_TIMESTAMPNS) enabled
        self.invalid = 0
        self.foreign = 0
        self.send_errors = 0

    # -- life cycle ----------------------------------------------------------------
    def open(self) -> None:
        if self.sock is not None:
            return
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            if _SO_TIMESTAMPNS is not None:
                try:
                    sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                    self._timestamps = True
                except OSError:
                    self._timestamps = False
            sock.bind((self.local_address, self.local_port))
        except OSError as exc:
            sock.close()
            if exc.errno == errno.EADDRINUSE:
                raise ParameterError(self.PORT_NAMES[1], f"UDP port {self.local_port} on {self.local_address} "
                                                   "is in use") from None
            raise
        self.sock = sock

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()

    def fileno(self) -> int:
        return self.sock.fileno()

    # -- I/O -----------------------------------------------------------------------
    def wait(self, timeout: float) -> bool:
        """Block up to ``timeout`` s until a datagram is readable; True if one is."""
        readable, _, _ = select.select([self.sock], [], [], max(timeout, 0.0))
        return bool(readable)

    def _recv(self) -> tuple[bytes, int] | None:
        """The next datagram from the peer and its reception time (ns), or None."""
        while True:
            try:
                if self._timestamps:
                    data, ancdata, _, source = self.sock.recvmsg(RECV_BUFFER, _ANC_SIZE)
                    received = 0
                    for level, kind, payload in ancdata:
                        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                            sec, nsec = _TIMESPEC.unpack(payload[:_TIMESPEC.size])
                            received = sec * 1_000_000_000 + nsec
                    received = received or time.time_ns()
                else:
                    data, source = self.sock.recvfrom(RECV_BUFFER)
                    received = time.time_ns()
            except (BlockingIOError, InterruptedError):
                return None
            except ConnectionRefusedError:  # an ICMP error of an earlier send: nothing to read
                continue
            if source[0] != self.peer[0] or source[1] != self.peer[1]:
                self.foreign += 1
                continue
            return data, received

    def _send(self, data: bytes) -> bool:
        try:
            self.sock.sendto(data, self.peer)
            return True
        except OSError:  # ENOBUFS, EAGAIN, an unreachable network: counted, never raised at 1 kHz
            self.send_errors += 1
            return False


class DriverSocket(UdpEndpoint):
    """The driver's end: reads samples from the DAQ, writes commands to it."""

    PORT_NAMES = ("daq_port", "local_port")

    def read(self) -> RawSample | None:
        """The next sample received (oldest first), or None if none is waiting."""
        while (got := self._recv()) is not None:
            try:
                return unpack_sample(*got)
            except WireError:
                self.invalid += 1
        return None

    def write(self, command: RawCommand) -> bool:
        """Send the DAC counts; False if the send failed (counted in ``send_errors``)."""
        return self._send(pack_command(command))


class DaqSocket(UdpEndpoint):
    """The board's end (the fake DAQ): reads commands, writes samples."""

    PORT_NAMES = ("--driver-port", "--port")

    def read(self) -> RawCommand | None:
        """The next command received (oldest first), or None if none is waiting."""
        while (got := self._recv()) is not None:
            try:
                return unpack_command(*got)
            except WireError:
                self.invalid += 1
        return None

    def write(self, sample: RawSample) -> bool:
        return self._send(pack_sample(sample))
