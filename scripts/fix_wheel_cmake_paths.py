"""Point the CMake files exported by the ROS 2 wheels at this interpreter's include directories.

The wheels were built under /opt/python/cp311-cp311 and hard-code its paths; rosidl's Python generator
needs this interpreter's headers and NumPy's. Idempotent: files already fixed are left untouched.
Usage: python fix_wheel_cmake_paths.py VENV
"""

from __future__ import annotations

import sys
import sysconfig
from pathlib import Path

import numpy

BUILD_MACHINE_PYTHON_INCLUDE = "/opt/python/cp311-cp311/include/python3.11"
BUILD_MACHINE_NUMPY_INCLUDE = "/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include"


def main(venv: Path) -> int:
    replacements = {
        BUILD_MACHINE_PYTHON_INCLUDE: sysconfig.get_paths()["include"],
        BUILD_MACHINE_NUMPY_INCLUDE: numpy.get_include(),
    }
    fixed = 0
    for path in (venv / "share").rglob("*.cmake"):
        text = path.read_text(errors="surrogateescape")
        new_text = text
        for old, new in replacements.items():
            new_text = new_text.replace(old, new)
        if new_text != text:
            path.write_text(new_text, errors="surrogateescape")
            fixed += 1
    if fixed:
        print(f"[setup] fixed build-machine include paths in {fixed} CMake files")
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
