#!/usr/bin/env python3
# Copyright 2026 hosm_ros contributors
# Licensed under the Apache License, Version 2.0
"""Point the ROS wheels' exported CMake files at this interpreter's headers.

The ``ros-*`` wheels from PyPI were built in a manylinux container, and about
twenty exported ``share/**/*.cmake`` files (the ``*__rosidl_generator_pyExport``
targets) still name that container's Python include directory
(``/opt/python/cp311-cp311/include/python3.11``) and its NumPy include directory.
CMake then refuses to configure any interface package that depends on them:
"Imported target ... includes non-existent path".

Run with the venv's interpreter: it rewrites those two kinds of path, in place,
to ``sysconfig.get_paths()['include']`` and ``numpy.get_include()`` of the
running interpreter. The rewrite is idempotent; it prints how many files changed.

Usage::

    .venv/bin/python tools/fix_wheel_cmake.py [PREFIX]

PREFIX defaults to ``sys.prefix`` (the venv).
"""

import argparse
import pathlib
import re
import sys
import sysconfig

# A wheel builder's CPython include directory, e.g. /opt/python/cp311-cp311/include/python3.11
_PYTHON_INCLUDE = re.compile(r'/opt/python/cp3\d+-cp3\d+t?/include/python3\.\d+t?')
# A wheel builder's NumPy include directory (numpy 2: numpy/_core/include, 1.x: numpy/core/include)
_NUMPY_INCLUDE = re.compile(
    r'/opt/python/cp3\d+-cp3\d+t?/lib/python3\.\d+t?/site-packages/numpy/_?core/include')


def fix_file(path, python_include, numpy_include):
    """Rewrite one file; return True if it changed."""
    text = path.read_text(encoding='utf-8')
    # NumPy first: its pattern is not a prefix of the Python one, but be explicit.
    new = _NUMPY_INCLUDE.sub(lambda _m: numpy_include, text)
    new = _PYTHON_INCLUDE.sub(lambda _m: python_include, new)
    if new == text:
        return False
    path.write_text(new, encoding='utf-8')
    return True


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('prefix', nargs='?', default=sys.prefix,
                        help='install prefix whose share/ to fix (default: sys.prefix)')
    args = parser.parse_args(argv)

    import numpy  # the venv's numpy; imported here so --help works without it

    python_include = sysconfig.get_paths()['include']
    numpy_include = numpy.get_include()
    for needed in (python_include, numpy_include):
        if not pathlib.Path(needed, 'Python.h' if needed == python_include
                            else 'numpy').exists():
            print(f'fix_wheel_cmake: {needed} does not hold the expected headers',
                  file=sys.stderr)
            return 2

    share = pathlib.Path(args.prefix, 'share')
    if not share.is_dir():
        print(f'fix_wheel_cmake: {share} is not a directory', file=sys.stderr)
        return 2
    changed = [p for p in sorted(share.rglob('*.cmake'))
               if fix_file(p, python_include, numpy_include)]
    print(f'fix_wheel_cmake: rewrote include paths in {len(changed)} file(s) under {share}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
