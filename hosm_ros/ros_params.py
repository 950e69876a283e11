# SPDX-License-Identifier: Apache-2.0
"""Per-node parameter tables: each parameter declared once, with unit, range and text.

The pattern of ros2_controllers' ``*_parameter.yaml`` files (type, default,
description, read-only, validation), without the generator that no Jazzy
wheel ships: each node has a list of :class:`ParamSpec`, and :func:`declare`
builds the ``ParameterDescriptor`` of each (description with the unit,
``FloatingPointRange`` / ``IntegerRange``, the allowed choices as
``additional_constraints``), declares it and returns the values as a plain
dict. Anything invalid raises :class:`~hosm_ros.core.errors.ParameterError`
naming the parameter, its value and what is allowed; each node's ``main()``
turns that into a logged error and exit status 2.

Changes at run time (``set_parameters``) are refused with the reason
"read-only while running", unless the spec is marked ``dynamic``: those are
checked against their spec and then by the node's ``on_change`` hook, and
refused with the reason (naming the parameter and what is allowed) or applied.

Examples
--------
::

    SPECS = [
        ParamSpec("sampling_period", float, 1e-3, "s", "control period T", min=1e-5, max=0.1),
        ParamSpec("mode", str, "siso", "", "controller", choices=("siso", "mimo")),
    ]
    values = declare(node, SPECS)   # {'sampling_period': 0.001, 'mode': 'siso'}
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.exceptions import (
    InvalidParameterTypeException,
    InvalidParameterValueException,
)
from rclpy.node import Node
from rclpy.parameter import Parameter

from .core.errors import ParameterError

__all__ = ["ParamSpec", "declare", "exit_on_help", "format_values", "help_text", "unknown_overrides",
           "READ_ONLY_REASON"]

READ_ONLY_REASON = "read-only while running"

# Parameters every rclpy node may be given that no table declares.
_STANDARD = ("use_sim_time", "start_type_description_service")

_TYPES = {
    float: ParameterType.PARAMETER_DOUBLE,
    int: ParameterType.PARAMETER_INTEGER,
    bool: ParameterType.PARAMETER_BOOL,
    str: ParameterType.PARAMETER_STRING,
    list: ParameterType.PARAMETER_STRING_ARRAY,
}
_TYPE_NAMES = {float: "float", int: "integer", bool: "bool", str: "string", list: "list of strings"}


@dataclass(frozen=True)
class ParamSpec:
    """One parameter of a node.

    Parameters
    ----------
    name : str
        As on the command line (``-p name:=value``).
    type : type
        ``float``, ``int``, ``bool``, ``str`` or ``list`` (of strings).
    default : object
        Default value, of ``type``.
    unit : str
        SI unit ("s", "Pa", "m/s^3"), "" if dimensionless.
    description : str
        What it does, one sentence.
    min, max : float or int, optional
        Inclusive bounds (``float`` and ``int`` only).
    choices : sequence of str, optional
        Allowed values (``str`` only).
    read_only : bool
        Marked read-only in the descriptor (never settable, not even at start by
        a ``set_parameters`` call); start-up overrides still apply.
    dynamic : bool
        Accepted by ``set_parameters`` while running; all others are refused
        with :data:`READ_ONLY_REASON`.
    """

    name: str
    type: type
    default: Any
    unit: str
    description: str
    min: float | int | None = None
    max: float | int | None = None
    choices: Sequence[str] | None = None
    read_only: bool = False
    dynamic: bool = False

    def __post_init__(self):
        if self.type not in _TYPES:
            raise TypeError(f"ParamSpec {self.name}: unsupported type {self.type!r}")
        if (self.min is not None or self.max is not None) and self.type not in (float, int):
            raise TypeError(f"ParamSpec {self.name}: min/max need a float or int parameter")
        if self.choices is not None and self.type is not str:
            raise TypeError(f"ParamSpec {self.name}: choices need a str parameter")
        # The default itself must be valid: a table error is a programming error.
        _check(self, self.default)

    @property
    def text(self) -> str:
        """The descriptor's description: the sentence and the unit."""
        unit = f" [{self.unit}]" if self.unit else ""
        return f"{self.description}{unit}"

    def allowed(self) -> str:
        """The allowed values, as an error message says them."""
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        unit = f" {self.unit}" if self.unit else ""
        if self.min is not None and self.max is not None:
            return f"in [{self.min:g}, {self.max:g}]{unit}"
        if self.min is not None:
            return f">= {self.min:g}{unit}"
        if self.max is not None:
            return f"<= {self.max:g}{unit}"
        return f"a {_TYPE_NAMES[self.type]}"

    def descriptor(self) -> ParameterDescriptor:
        d = ParameterDescriptor(
            name=self.name,
            type=_TYPES[self.type],
            description=self.text,
            read_only=self.read_only,
        )
        lo = -math.inf if self.min is None else self.min
        hi = math.inf if self.max is None else self.max
        if self.type is float and (self.min is not None or self.max is not None):
            # rclpy's range check is inclusive at both ends (with a relative tolerance).
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
        elif self.type is int and (self.min is not None or self.max is not None):
            big = 2**63 - 1
            d.integer_range = [IntegerRange(
                from_value=int(max(lo, -big)), to_value=int(min(hi, big)), step=0)]
        if self.choices is not None or self.min is not None or self.max is not None:
            d.additional_constraints = self.allowed()
        return d


def _check(spec: ParamSpec, value: Any) -> Any:
    """``value`` converted to ``spec.type``; :class:`ParameterError` if invalid."""
    t = spec.type
    if t is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(spec.name, f"must be a float ({spec.allowed()}), got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ParameterError(spec.name, f"must be finite ({spec.allowed()}), got {value!r}")
    elif t is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParameterError(spec.name, f"must be an integer ({spec.allowed()}), got {value!r}")
    elif t is bool:
        if not isinstance(value, bool):
            raise ParameterError(spec.name, f"must be true or false, got {value!r}")
    elif t is str:
        if not isinstance(value, str):
            raise ParameterError(spec.name, f"must be a string ({spec.allowed()}), got {value!r}")
    elif t is list:
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ParameterError(spec.name, f"must be a list of strings, got {value!r}")
        value = list(value)
    if spec.min is not None and value < spec.min or spec.max is not None and value > spec.max:
        raise ParameterError(spec.name, f"must be {spec.allowed()}, got {value!r}")
    if spec.choices is not None and value not in spec.choices:
        raise ParameterError(spec.name, f"must be {spec.allowed()}, got {value!r}")
    return value


def declare(node: Node, specs: Iterable[ParamSpec],
            on_change: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Declare every parameter of ``specs`` on ``node``; return ``{name: value}``.

    Start-up overrides (``-p``, ``--params-file``) are taken into account; an
    integer given for a float parameter (``-p duration:=6``) is accepted as that
    float. Registers the callback that checks run-time changes
    (``set_parameters``): a non-dynamic parameter is refused with
    :data:`READ_ONLY_REASON`; a dynamic one is checked as at start (type, range,
    choices), then handed to ``on_change`` as ``{name: value}``, which applies it
    or raises :class:`ParameterError` to refuse it. Refused changes leave every
    value as it was and name the reason in the ``SetParametersResult``; accepted
    ones are written into the returned dict too.

    Raises
    ------
    ParameterError
        Naming the first parameter whose value is of the wrong type, out of its
        range or not one of its choices, with the value and what is allowed.
    """
    specs = list(specs)
    overrides = getattr(node, "_parameter_overrides", {})  # rclpy keeps them here; no public getter
    values: dict[str, Any] = {}
    for spec in specs:
        given = overrides.get(spec.name)
        if given is not None:
            value = given.value
            # rclpy refuses an int for a double parameter: convert first, then check.
            if spec.type is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
                overrides[spec.name] = Parameter(spec.name, Parameter.Type.DOUBLE, value)
            elif spec.type is list and isinstance(value, (list, tuple)) and len(value) == 0:
                overrides[spec.name] = Parameter(spec.name, Parameter.Type.STRING_ARRAY, [])
            _check(spec, value)  # our message, before rclpy's less specific one
        default = spec.default
        if spec.type is list and not default and given is not None:
            # rclpy types a parameter by its default and takes [] for a byte array,
            # which would refuse a string-list override: declare the type instead.
            default = Parameter.Type.STRING_ARRAY
        try:
            param = node.declare_parameter(spec.name, default, spec.descriptor())
        except InvalidParameterTypeException as exc:
            raise ParameterError(spec.name, f"must be {spec.allowed()} ({exc})") from None
        except InvalidParameterValueException as exc:
            raise ParameterError(spec.name, f"must be {spec.allowed()} ({exc})") from None
        values[spec.name] = _check(spec, param.value)

    dynamic = {s.name: s for s in specs if s.dynamic}

    def _on_set(params: list[Parameter]) -> SetParametersResult:
        # All or nothing: the first parameter refused refuses the call, and the node
        # keeps every old value (rclpy sets none of them then).
        changes: dict[str, Any] = {}
        for p in params:
            spec = dynamic.get(p.name)
            if spec is None:
                return SetParametersResult(successful=False, reason=f"{p.name}: {READ_ONLY_REASON}")
            try:  # (an int for a float parameter never gets here: rclpy refuses its type first)
                changes[p.name] = _check(spec, p.value)
            except ParameterError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        if on_change is not None:
            try:
                on_change(changes)
            except ParameterError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        values.update(changes)
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(_on_set)
    return values


def unknown_overrides(node: Node, specs: Iterable[ParamSpec]) -> list[str]:
    """Overrides given to ``node`` that no spec declares (a typo, most often)."""
    known = {s.name for s in specs} | set(_STANDARD)
    overrides = getattr(node, "_parameter_overrides", {})
    return sorted(n for n in overrides if n not in known and not n.startswith("qos_overrides."))


def format_values(values: dict[str, Any], specs: Iterable[ParamSpec]) -> str:
    """``name=value unit`` for each parameter, one line, for the start-up log."""
    units = {s.name: s.unit for s in specs}
    parts = []
    for name, value in values.items():
        unit = units.get(name, "")
        parts.append(f"{name}={value!r}" + (f" {unit}" if unit else ""))
    return ", ".join(parts)


def help_text(name: str, doc: str, specs: Iterable[ParamSpec]) -> str:
    """What ``NAME --help`` prints: usage, the module docstring's first line, and every
    parameter with its type, default, unit, range and sentence."""
    summary = (doc or "").strip().split("\n", 1)[0].replace("``", "")
    lines = [f"usage: {name} [--ros-args [-p NAME:=VALUE ...] [--params-file FILE] [-r FROM:=TO ...]]",
             "", summary, "",
             "parameters (-p NAME:=VALUE at start; those marked 'run time' also by set_parameters):"]
    for spec in specs:
        default = repr(spec.default) if spec.type is str else f"{spec.default:g}" if spec.type is float else spec.default
        unit = f" {spec.unit}" if spec.unit else ""
        limits = spec.min is not None or spec.max is not None or spec.choices is not None
        allowed = f", {spec.allowed()}" if limits else ""
        extra = ", run time" if spec.dynamic else ""
        lines.append(f"  {spec.name} ({_TYPE_NAMES[spec.type]}): default {default}{unit}{allowed}{extra}")
        lines.append(f"      {spec.description}")
    return "\n".join(lines)


def exit_on_help(name: str, doc: str, specs: Iterable[ParamSpec], args: Sequence[str] | None = None) -> None:
    """``-h`` or ``--help`` before any ``--ros-args``: print :func:`help_text` and exit 0
    (rclpy would ignore the flag and start the node). ``args`` as ``rclpy.init`` takes
    them, the program first (None: ``sys.argv``)."""
    argv = list(sys.argv if args is None else args)[1:]
    own = argv[:argv.index("--ros-args")] if "--ros-args" in argv else argv
    if "-h" in own or "--help" in own:
        try:
            print(help_text(name, doc, specs))
        except BrokenPipeError:  # | head: the reader has gone
            pass
        sys.exit(0)
