# SPDX-License-Identifier: Apache-2.0
"""The unit conversions of a bench: sensor volts to SI units, command volts to DAC counts.

A bench's I/O board reads four analog sensor voltages and drives two analog valve
inputs through DACs. This module holds the linear calibration of each channel, its
inverse (what :mod:`hosm_ros.drivers.fake_daq` needs to produce voltages from the
simulated plant), the ADC quantization a channel has, and the YAML loader that
validates a calibration file and names the faulty field.

Sensors (:class:`SensorChannel`), all linear:

.. math::

    x = \\text{offset} + \\text{gain}\\,V, \\qquad V \\in [v_{min}, v_{max}],

* ``position``: potentiometer, m (0 at mid-stroke, positive as chamber P grows);
* ``velocity``: the bench's analog differentiator, m/s;
* ``pressure_p``, ``pressure_n``: absolute pressure transmitters, Pa.

A voltage outside ``[v_min, v_max]`` (or not finite) is a sensor fault (a broken
wire, an unpowered transmitter): :meth:`SensorChannel.to_si` returns NaN for it.
An ADC of ``adc_bits`` bits over ``[v_min, v_max]`` has the step
:math:`q = (v_{max} - v_{min}) / 2^{bits}`, code 0 at ``v_min``.

Valves (:class:`DacChannel`): ``u_p``, ``u_n`` in V, to signed DAC counts,

.. math::

    c = \\text{zero} + \\operatorname{round}\\!\\left(\\frac{u}{\\text{full\\_scale}}\\,
        2^{bits - 1}\\right), \\qquad
    c \\in [\\text{zero} - 2^{bits-1},\\ \\text{zero} + 2^{bits-1} - 1],

clamped to the DAC's range: 16 bits, +-10 V full scale, zero 0 is two's
complement (-32768 .. 32767, 0.305 mV a count); zero 32768 is offset binary.

File format (YAML; every number in SI units or volts)::

    description: free text (optional)
    sensors:
      position:   {gain: 0.05, offset: -0.25, v_min: 0.0, v_max: 10.0, adc_bits: 16}
      velocity:   {gain: 0.2, offset: 0.0, v_min: -10.0, v_max: 10.0, adc_bits: 16}
      pressure_p: {gain: 1.0e+5, offset: 0.0, v_min: 0.0, v_max: 10.0, adc_bits: 16}
      pressure_n: {gain: 1.0e+5, offset: 0.0, v_min: 0.0, v_max: 10.0, adc_bits: 16}
    valves:
      u_p: {bits: 16, full_scale: 10.0, zero: 0}
      u_n: {bits: 16, full_scale: 10.0, zero: 0}

YAML 1.1 (PyYAML) reads ``1e5`` as text; such numeric strings are accepted.
Every error is a :class:`~hosm_ros.core.errors.ParameterError` whose name is the
field's path (``sensors.position.gain``).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, fields
from typing import Any, Mapping, Sequence

import yaml

from hosm_ros.core.errors import ParameterError

__all__ = [
    "SENSORS",
    "VALVES",
    "SensorChannel",
    "DacChannel",
    "Calibration",
    "calibration_from_dict",
    "load_calibration",
]

SENSORS = ("position", "velocity", "pressure_p", "pressure_n")  # ActuatorState's order
SENSOR_UNITS = {"position": "m", "velocity": "m/s", "pressure_p": "Pa", "pressure_n": "Pa"}
VALVES = ("u_p", "u_n")  # ValveCommand's order
ADC_BITS_MAX = 32
DAC_BITS_MIN, DAC_BITS_MAX = 2, 31  # counts travel as int32 (hosm_ros.drivers.udp)
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1


@dataclass(frozen=True)
class SensorChannel:
    """One analog sensor: ``value = offset + gain * volts`` over ``[v_min, v_max]``.

    Parameters
    ----------
    name : str
        ``position``, ``velocity``, ``pressure_p`` or ``pressure_n``.
    gain : float
        SI unit per volt (m/V, (m/s)/V, Pa/V); nonzero, negative for a reversed sensor.
    offset : float
        SI unit, the value at 0 V.
    v_min, v_max : float
        V, the valid output range (a reading outside it is a fault), also the ADC range.
    adc_bits : int
        Resolution of the ADC over ``[v_min, v_max]``; 0: no quantization.
    """

    name: str
    gain: float
    offset: float
    v_min: float
    v_max: float
    adc_bits: int = 0

    def __post_init__(self):
        _finite(f"{self.name}.gain", self.gain)
        if self.gain == 0.0:
            raise ParameterError(f"{self.name}.gain", f"must be nonzero ({self.unit}/V), got {self.gain!r}")
        _finite(f"{self.name}.offset", self.offset)
        _finite(f"{self.name}.v_min", self.v_min)
        _finite(f"{self.name}.v_max", self.v_max)
        if not self.v_min < self.v_max:
            raise ParameterError(f"{self.name}.v_max", f"must be above v_min = {self.v_min!r} V, "
                                                       f"got {self.v_max!r} V")
        _integer(f"{self.name}.adc_bits", self.adc_bits, 0, ADC_BITS_MAX)

    @property
    def unit(self) -> str:
        return SENSOR_UNITS.get(self.name, "SI")

    @property
    def quantum(self) -> float:
        """V, the ADC step (v_max - v_min) / 2**adc_bits; 0 without quantization."""
        return (self.v_max - self.v_min) / 2**self.adc_bits if self.adc_bits else 0.0

    @property
    def si_range(self) -> tuple[float, float]:
        """The values at ``v_min`` and ``v_max``, lowest first."""
        a, b = self.to_si(self.v_min), self.to_si(self.v_max)
        return (a, b) if a <= b else (b, a)

    def in_range(self, volts: float) -> bool:
        """True if ``volts`` is finite and within ``[v_min, v_max]``."""
        return self.v_min <= volts <= self.v_max  # False for NaN

    def to_si(self, volts: float) -> float:
        """The value (SI) of a reading; NaN if the reading is out of range or not finite."""
        if not self.in_range(volts):
            return math.nan
        return self.offset + self.gain * volts

    def to_volts(self, value: float) -> float:
        """The inverse of :meth:`to_si`: the sensor's output (V) for ``value`` (SI), unclamped."""
        return (value - self.offset) / self.gain

    def quantize(self, volts: float) -> float:
        """What the ADC reads for ``volts``: saturated at its range, rounded to its step.

        The codes are 0 .. 2**adc_bits - 1 from ``v_min``, so the highest reading is
        ``v_max - quantum``. Without quantization only the saturation applies.
        """
        if volts != volts:  # NaN: what a broken channel gives
            return volts
        q = self.quantum
        if q == 0.0:
            return min(max(volts, self.v_min), self.v_max)
        code = round((volts - self.v_min) / q)
        code = min(max(code, 0), 2**self.adc_bits - 1)
        return self.v_min + code * q


@dataclass(frozen=True)
class DacChannel:
    """One valve input: volts to signed DAC counts, ``zero + round(u / full_scale * 2**(bits-1))``.

    Parameters
    ----------
    name : str
        ``u_p`` or ``u_n``.
    bits : int
        DAC resolution, 2-31.
    full_scale : float
        V, the voltage of 2**(bits-1) counts above ``zero`` (10 for a +-10 V DAC).
    zero : int
        Counts at 0 V: 0 for two's complement, 2**(bits-1) for offset binary.
    """

    name: str
    bits: int = 16
    full_scale: float = 10.0
    zero: int = 0

    def __post_init__(self):
        _integer(f"{self.name}.bits", self.bits, DAC_BITS_MIN, DAC_BITS_MAX)
        _finite(f"{self.name}.full_scale", self.full_scale)
        if not self.full_scale > 0.0:
            raise ParameterError(f"{self.name}.full_scale", f"must be > 0 V, got {self.full_scale!r}")
        half = 2 ** (self.bits - 1)
        _integer(f"{self.name}.zero", self.zero, INT32_MIN + half, INT32_MAX - half + 1)

    @property
    def count_min(self) -> int:
        return self.zero - 2 ** (self.bits - 1)

    @property
    def count_max(self) -> int:
        return self.zero + 2 ** (self.bits - 1) - 1

    @property
    def volts_per_count(self) -> float:
        return self.full_scale / 2 ** (self.bits - 1)

    def to_counts(self, volts: float) -> int:
        """DAC counts for ``volts`` (rounded, clamped to the DAC's range).

        Raises
        ------
        ValueError
            If ``volts`` is not finite (no NaN ever reaches a DAC).
        """
        if not math.isfinite(volts):
            raise ValueError(f"{self.name}: cannot convert {volts!r} V to DAC counts")
        counts = self.zero + round(volts / self.volts_per_count)
        return min(max(counts, self.count_min), self.count_max)

    def to_volts(self, counts: int) -> float:
        """The DAC's output (V) for ``counts``, clamped to its range (the inverse of :meth:`to_counts`)."""
        counts = min(max(int(counts), self.count_min), self.count_max)
        return (counts - self.zero) * self.volts_per_count


@dataclass(frozen=True)
class Calibration:
    """The four sensor channels and two valve channels of a bench.

    ``source`` is where it was loaded from (for messages), ``description`` the
    file's free text.
    """

    position: SensorChannel
    velocity: SensorChannel
    pressure_p: SensorChannel
    pressure_n: SensorChannel
    u_p: DacChannel
    u_n: DacChannel
    description: str = ""
    source: str = ""

    @property
    def sensors(self) -> tuple[SensorChannel, SensorChannel, SensorChannel, SensorChannel]:
        """The sensor channels in :data:`SENSORS` order (ActuatorState's)."""
        return (self.position, self.velocity, self.pressure_p, self.pressure_n)

    @property
    def valves(self) -> tuple[DacChannel, DacChannel]:
        return (self.u_p, self.u_n)

    def to_si(self, volts: Sequence[float]) -> tuple[float, float, float, float]:
        """(position m, velocity m/s, pressure_p Pa, pressure_n Pa) of four readings (V).

        A reading out of its channel's range gives NaN in its place.
        """
        p, v, pp, pn = volts
        return (self.position.to_si(p), self.velocity.to_si(v),
                self.pressure_p.to_si(pp), self.pressure_n.to_si(pn))

    def to_volts(self, values: Sequence[float]) -> tuple[float, float, float, float]:
        """The inverse of :meth:`to_si`: the four sensor outputs (V) for SI values, unquantized."""
        p, v, pp, pn = values
        return (self.position.to_volts(p), self.velocity.to_volts(v),
                self.pressure_p.to_volts(pp), self.pressure_n.to_volts(pn))

    def quantize(self, volts: Sequence[float]) -> tuple[float, float, float, float]:
        """What each channel's ADC reads for the four voltages."""
        return tuple(ch.quantize(x) for ch, x in zip(self.sensors, volts))  # type: ignore[return-value]

    def command_to_counts(self, u_p: float, u_n: float) -> tuple[int, int]:
        """DAC counts of a valve command (V)."""
        return self.u_p.to_counts(u_p), self.u_n.to_counts(u_n)

    def counts_to_command(self, c_p: int, c_n: int) -> tuple[float, float]:
        """The valve voltages (V) the DACs output for the counts."""
        return self.u_p.to_volts(c_p), self.u_n.to_volts(c_n)

    @property
    def safe_counts(self) -> tuple[int, int]:
        """The counts of 0 V on both valves: the safe command (valves centred)."""
        return self.command_to_counts(0.0, 0.0)


# --- loading -----------------------------------------------------------------------

def _finite(name: str, value: Any) -> float:
    if not math.isfinite(value):
        raise ParameterError(name, f"must be finite, got {value!r}")
    return value


def _integer(name: str, value: Any, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ParameterError(name, f"must be an integer in [{low}, {high}], got {value!r}")
    if not low <= value <= high:
        raise ParameterError(name, f"must be in [{low}, {high}], got {value!r}")
    return value


def _number(name: str, value: Any) -> float:
    """``value`` as a float: a YAML number, or numeric text such as ``1e5`` (YAML 1.1)."""
    if isinstance(value, bool):
        raise ParameterError(name, f"must be a number, got {value!r}")
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            pass
    raise ParameterError(name, f"must be a number, got {value!r}")


def _mapping(name: str, value: Any, allowed: Sequence[str], required: Sequence[str]) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ParameterError(name, f"must be a mapping with {', '.join(required)}, got {value!r}")
    for key in value:
        if key not in allowed:
            path = f"{name}.{key}" if name else str(key)
            raise ParameterError(path, f"unknown field; expected one of {', '.join(allowed)}")
    for key in required:
        if key not in value:
            path = f"{name}.{key}" if name else key
            raise ParameterError(path, "missing")
    return value


_SENSOR_FLOATS = ("gain", "offset", "v_min", "v_max")
_SENSOR_FIELDS = _SENSOR_FLOATS + ("adc_bits",)
_DAC_FIELDS = tuple(f.name for f in fields(DacChannel) if f.name != "name")


def _prefixed(prefix: str, exc: ParameterError) -> ParameterError:
    return ParameterError(f"{prefix}.{exc.name}", exc.message)


def calibration_from_dict(data: Any, source: str = "") -> Calibration:
    """Build and validate a :class:`Calibration` from the parsed YAML document.

    Raises
    ------
    ParameterError
        Naming the field's path (``sensors.pressure_p.v_max``): missing, unknown,
        not a number, out of range, or inconsistent (``v_max <= v_min``).
    """
    top = _mapping("", data, ("description", "sensors", "valves"), ("sensors", "valves"))
    description = top.get("description", "")
    if not isinstance(description, str):
        raise ParameterError("description", f"must be text, got {description!r}")
    sensors = _mapping("sensors", top["sensors"], SENSORS, SENSORS)
    valves = _mapping("valves", top["valves"], VALVES, VALVES)
    channels: dict[str, Any] = {}
    for name in SENSORS:
        path = f"sensors.{name}"
        entry = _mapping(path, sensors[name], _SENSOR_FIELDS, _SENSOR_FLOATS)
        kwargs = {key: _number(f"{path}.{key}", entry[key]) for key in _SENSOR_FLOATS}
        kwargs["adc_bits"] = entry.get("adc_bits", 0)
        try:
            channels[name] = SensorChannel(name=name, **kwargs)
        except ParameterError as exc:
            raise _prefixed("sensors", exc) from None
    for name in VALVES:
        path = f"valves.{name}"
        entry = _mapping(path, valves[name], _DAC_FIELDS, ())
        kwargs = dict(entry)
        if "full_scale" in kwargs:
            kwargs["full_scale"] = _number(f"{path}.full_scale", kwargs["full_scale"])
        try:
            channels[name] = DacChannel(name=name, **kwargs)
        except ParameterError as exc:
            raise _prefixed("valves", exc) from None
    return Calibration(description=description, source=source, **channels)


def load_calibration(path: str | os.PathLike) -> Calibration:
    """Read and validate a calibration YAML file (see the module docstring for the format).

    Raises
    ------
    ParameterError
        A field is invalid (named by its path), or the file cannot be read or parsed
        (named ``calibration``).
    """
    source = os.fspath(path)
    try:
        with open(source, encoding="utf-8") as stream:
            data = yaml.safe_load(stream)
    except OSError as exc:
        raise ParameterError("calibration", f"cannot read {source!r}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise ParameterError("calibration", f"{source!r} is not valid YAML: {exc}") from None
    return calibration_from_dict(data, source)
