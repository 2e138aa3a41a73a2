"""aegdn_core must import and work where no ROS is installed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

PACKAGE_ROOT = Path(__file__).resolve().parents[1]

_BLOCK_ROS_AND_IMPORT_EVERYTHING = """
import importlib, importlib.abc, pkgutil, sys

class BlockRos(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        top = name.split('.')[0]
        if top in ('rclpy', 'rosidl_runtime_py', 'ament_index_python') or top.endswith('_msgs') \\
                or top.endswith('_interfaces'):
            raise ImportError('ROS is not available in this process: ' + name)
        return None

sys.meta_path.insert(0, BlockRos())
import aegdn_core
for module in pkgutil.walk_packages(aegdn_core.__path__, 'aegdn_core.'):
    importlib.import_module(module.name)
print('imported', len(sys.modules))
"""


def test_every_core_module_imports_in_a_process_where_ros_cannot_be_found() -> None:
    result = subprocess.run(
        [sys.executable, "-c", _BLOCK_ROS_AND_IMPORT_EVERYTHING],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=PACKAGE_ROOT,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("imported")
