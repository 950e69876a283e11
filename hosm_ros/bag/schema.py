"""``ros2msg`` schema text of a ROS 2 message type, from the installed ``.msg`` files.

rclpy message classes carry no definition text, so the recorder builds it the way
rosbag2 does (``rosbag2_cpp/.../local_message_definition_source.cpp``): the root type's
``.msg`` file verbatim, then, depth first and each type once, every type it depends
on, introduced by a line of exactly 80 ``=`` and a line ``MSG: pkg/Type``. The
dependency is spelled as the field spells it (``std_msgs/Header``, never
``std_msgs/msg/Header``: Foxglove's parser rejects the latter); a bare type name
(``DiagnosticStatus``) means the field's own package. Dependencies of one type are
taken in sorted order, as rosbag2's ``std::set`` does, so the text is byte for byte
what ``ros2 bag record`` writes.

The ``.msg`` files are looked up as ``<prefix>/share/<pkg>/msg/<Type>.msg`` for each
prefix of ``AMENT_PREFIX_PATH`` (then ``sys.prefix``, the venv that serves as the ROS
prefix here). This module imports no ROS package.
"""

from __future__ import annotations

import functools
import os
import re
import sys
from pathlib import Path
from typing import Iterable, Sequence

__all__ = [
    "SEPARATOR",
    "SCHEMA_ENCODING",
    "SchemaNotFoundError",
    "ament_prefixes",
    "normalize_type",
    "find_msg_file",
    "msg_fields",
    "msg_dependencies",
    "message_definition",
    "has_header_and_sample",
]

SEPARATOR = "=" * 80  # the line between definitions, as rosbag2 and ROS 1 write it
SCHEMA_ENCODING = "ros2msg"  # MCAP schema encoding of .msg text

# Field types that are no message (rosbag2's list, plus wstring; bounds are stripped first).
PRIMITIVE_TYPES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
})
# rosbag2 stops at this depth; a deeper definition is a cycle or a mistake.
MAX_DEPTH = 50

_NAME = r"[A-Za-z][A-Za-z0-9_]*"
_TYPE_RE = re.compile(rf"^({_NAME})/(?:(msg)/)?({_NAME})$")
# "pkg/Type[<=3] name", "string<=10 name", "uint8 FOO=1": type token, then name token.
_FIELD_RE = re.compile(r"^\s*([A-Za-z0-9_/]+)(?:<=\d+)?(\[[^\]]*\])?\s+([A-Za-z0-9_]+)(.*)$")


class SchemaNotFoundError(LookupError):
    """No installed ``.msg`` file defines the type (or one of its dependencies)."""


def ament_prefixes() -> list[str]:
    """Install prefixes to search: ``AMENT_PREFIX_PATH`` in order, then ``sys.prefix``."""
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if sys.prefix not in prefixes:
        prefixes.append(sys.prefix)
    return prefixes


def normalize_type(type_name: str) -> tuple[str, str]:
    """``(package, Type)`` of ``pkg/msg/Type`` or ``pkg/Type``; ``ValueError`` otherwise."""
    match = _TYPE_RE.match(type_name)
    if match is None:
        raise ValueError(f"type_name: expected 'pkg/msg/Type' or 'pkg/Type', got {type_name!r}")
    return match.group(1), match.group(3)


def find_msg_file(type_name: str, prefixes: Sequence[str] | None = None) -> Path:
    """The installed ``.msg`` file of ``type_name`` (first prefix that has it)."""
    package, name = normalize_type(type_name)
    searched = list(ament_prefixes() if prefixes is None else prefixes)
    for prefix in searched:
        candidate = Path(prefix) / "share" / package / "msg" / f"{name}.msg"
        if candidate.is_file():
            return candidate
    raise SchemaNotFoundError(
        f"{package}/msg/{name}: no share/{package}/msg/{name}.msg under any of "
        f"{searched} (is AMENT_PREFIX_PATH set to the ROS install prefix?)")


def _strip_comment(line: str) -> str:
    return line.split("#", 1)[0]


def msg_fields(text: str) -> list[tuple[str, str]]:
    """``(type, name)`` of each field of ``.msg`` text, constants left out.

    The type keeps its array suffix (``float64[3]``) but not a string bound.
    """
    fields = []
    for line in text.splitlines():
        match = _FIELD_RE.match(_strip_comment(line))
        if match is None:
            continue
        base, array, name, rest = match.groups()
        if rest.lstrip().startswith("="):  # a constant: "uint8 FOO=1"
            continue
        fields.append((base + (array or ""), name))
    return fields


def msg_dependencies(text: str, package: str) -> list[str]:
    """Message types the fields of ``text`` use, spelled as written, sorted, each once.

    A bare type name is completed with ``package`` (``DiagnosticStatus`` in
    ``diagnostic_msgs`` gives ``diagnostic_msgs/DiagnosticStatus``).
    """
    found = set()
    for line in text.splitlines():
        match = _FIELD_RE.match(_strip_comment(line))
        if match is None:
            continue
        base = match.group(1)
        if base in PRIMITIVE_TYPES:
            continue
        found.add(base if "/" in base else f"{package}/{base}")
    return sorted(found)


@functools.lru_cache(maxsize=256)
def _read_msg(type_name: str, prefixes: tuple[str, ...]) -> str:
    return find_msg_file(type_name, prefixes).read_text(encoding="utf-8")


def message_definition(type_name: str, prefixes: Iterable[str] | None = None) -> str:
    """The full ``ros2msg`` schema text of ``type_name`` (``pkg/msg/Type`` or ``pkg/Type``).

    Raises
    ------
    SchemaNotFoundError
        If the ``.msg`` file of the type or of a dependency is not installed.
    """
    search = tuple(ament_prefixes() if prefixes is None else prefixes)
    seen: set[tuple[str, str]] = set()

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise SchemaNotFoundError(f"{type_name}: definitions nest deeper than {MAX_DEPTH}")
        package, _ = normalize_type(name)
        text = _read_msg(name, search)
        result = text
        for dep in msg_dependencies(text, package):
            key = normalize_type(dep)
            if key in seen:
                continue
            seen.add(key)
            result += f"\n{SEPARATOR}\nMSG: {dep}\n" + append(dep, depth - 1)
        return result

    return append(type_name, MAX_DEPTH)


def has_header_and_sample(type_name: str, prefixes: Iterable[str] | None = None) -> bool:
    """True if the type's first fields are ``std_msgs/Header header`` and ``uint64 sample``.

    Every hosm_ros_msgs type has this layout; for those the sample counter can be read
    from the serialized bytes (:func:`hosm_ros.bag.reader.sample_from_cdr`).
    """
    search = tuple(ament_prefixes() if prefixes is None else prefixes)
    try:
        fields = msg_fields(_read_msg(type_name, search))
    except (SchemaNotFoundError, ValueError):
        return False
    return fields[:2] == [("std_msgs/Header", "header"), ("uint64", "sample")]
