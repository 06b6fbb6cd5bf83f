"""Point the ros-jazzy wheels' exported CMake files at this venv's Python and numpy headers.

The wheels were built in a container whose Python lived in /opt/python/cp311-cp311; about
twenty `*__rosidl_generator_pyExport.cmake` files still name that builder's include dirs, and
CMake refuses imported targets with non-existent include paths. Idempotent: run it after every
(re)install of the wheels.  Usage: python fix_ros_wheel_cmake.py VENV
"""
import pathlib
import re
import sys
import sysconfig

import numpy


def main(venv: str) -> int:
    python_include = sysconfig.get_paths()["include"]
    if not pathlib.Path(python_include, "Python.h").exists():
        print(f"[setup] Python headers missing in {python_include}: install them "
              "(Debian: apt-get install python3-dev)", file=sys.stderr)
        return 1
    numpy_include = numpy.get_include()
    python_pattern = re.compile(r"/opt/python/cp\d+-cp\d+/include/python3\.\d+")
    numpy_pattern = re.compile(r"[^\";]*/site-packages/numpy/(?:_core|core)/include")
    fixed = 0
    for path in pathlib.Path(venv, "share").glob("*/cmake/*.cmake"):
        text = path.read_text()
        if "/opt/python/" not in text:
            continue
        new = python_pattern.sub(python_include, text)
        new = numpy_pattern.sub(numpy_include, new)
        if new != text:
            path.write_text(new)
            fixed += 1
    print(f"[setup] rewrote builder include paths in {fixed} CMake files", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
