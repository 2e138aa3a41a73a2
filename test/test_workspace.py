"""The workspace as a user meets it: the ros2 entry points, the environment, the refusal to leak DDS."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(*command: str, env: dict[str, str] | None = None, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run(command, capture_output=True, text=True, timeout=120, env=env, cwd=cwd, check=False)


def test_ros2_run_starts_the_aegdn_command_through_the_ament_index() -> None:
    result = _run("ros2", "run", "aegdn_core", "aegdn", "model-info", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["parameters"] == 1_381_578
    assert 1.8e9 < summary["macs"] < 2.2e9


def test_ros2_run_names_a_package_that_does_not_exist() -> None:
    result = _run("ros2", "run", "no_such_package", "node")
    assert result.returncode == 1
    assert "Package 'no_such_package' not found" in result.stderr


def test_ros2_run_names_a_missing_executable() -> None:
    result = _run("ros2", "run", "aegdn_core", "no_such_executable")
    assert result.returncode == 1
    assert "No executable found" in result.stderr


def test_ros2_pkg_prefix_points_into_the_install_space() -> None:
    result = _run("ros2", "pkg", "prefix", "aegdn_ros")
    assert result.returncode == 0
    assert Path(result.stdout.strip()) == ROOT / "install" / "aegdn_ros"


def test_the_environment_keeps_dds_on_loopback_with_the_shipped_profile() -> None:
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    profile = Path(os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"])
    assert profile.is_file()
    text = profile.read_text()
    assert "<address>127.0.0.1</address>" in text
    assert "<useBuiltinTransports>false</useBuiltinTransports>" in text


def test_the_suite_refuses_to_run_without_loopback_discovery(tmp_path: Path) -> None:
    (tmp_path / "test_trivial.py").write_text("def test_nothing():\n    assert True\n")
    env = {k: v for k, v in os.environ.items() if k != "ROS_AUTOMATIC_DISCOVERY_RANGE"}
    result = _run(sys.executable, "-m", "pytest", "-c", str(ROOT / "pytest.ini"), str(tmp_path), env=env, cwd=tmp_path)
    assert result.returncode != 0
    assert "ROS_AUTOMATIC_DISCOVERY_RANGE must be LOCALHOST" in result.stdout + result.stderr


@pytest.mark.parametrize("package", ["aegdn_core", "aegdn_ros", "grasp_sim_bridge", "aegdn_interfaces"])
def test_every_package_is_format_3_and_registered_in_the_ament_index(package: str) -> None:
    manifest = (ROOT / "src" / package / "package.xml").read_text()
    assert '<package format="3">' in manifest
    marker = ROOT / "install" / package / "share" / "ament_index" / "resource_index" / "packages" / package
    assert marker.exists()
