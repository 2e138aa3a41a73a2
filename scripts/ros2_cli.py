"""AEGDN-ROS2-STAND-IN (scripts/setup.sh recognises the stand-in by this marker).

A minimal `ros2` command for machines where ROS 2 comes from wheels and ros2cli is not available.

Written here because the package registry has no ros2cli for Jazzy; where a real `ros2` exists the
setup does not install this. It resolves executables exactly like `ros2 run`: the package's prefix from
the ament index, then an executable file in `<prefix>/lib/<package>/`.

  ros2 run [--prefix CMD] <package> <executable> [args...]
  ros2 pkg prefix <package>
  ros2 pkg executables [<package>]
  ros2 bag play <bag> [-r RATE] [-l] [--topics T ...] [--clock [HZ]] [-d DELAY]
  ros2 bag info <bag>

`ros2 bag` delegates to the bag player of this workspace (`ros2 run aegdn_ros replay`), which reads and
plays standard rosbag2 bags through the `rosbags` library (rosbag2 itself is not on the package registry).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from pathlib import Path

from ament_index_python.packages import PackageNotFoundError, get_package_prefix, get_packages_with_prefixes


def _executables(package: str) -> list[Path]:
    lib_dir = Path(get_package_prefix(package)) / "lib" / package
    if not lib_dir.is_dir():
        return []
    return sorted(p for p in lib_dir.iterdir() if p.is_file() and os.access(p, os.X_OK))


def _run(args: argparse.Namespace) -> int:
    try:
        candidates = [p for p in _executables(args.package) if p.name == args.executable]
    except PackageNotFoundError:
        print(f"Package '{args.package}' not found", file=sys.stderr)
        return 1
    if not candidates:
        print("No executable found", file=sys.stderr)
        return 1
    command = [str(candidates[0]), *args.argv]
    if args.prefix:
        command = [*shlex.split(args.prefix), *command]
    os.execvp(command[0], command)
    return 0  # not reached: exec replaces this process, so signals reach the node directly


BAG_PLAYER = ("aegdn_ros", "replay")
"""The executable behind `ros2 bag play` and `ros2 bag info`."""


def _bag(args: argparse.Namespace) -> int:
    package, executable = BAG_PLAYER
    try:
        candidates = [p for p in _executables(package) if p.name == executable]
    except PackageNotFoundError:
        candidates = []
    if not candidates:
        print(
            f"ros2 bag needs '{executable}' of package '{package}': build the workspace (scripts/setup.sh)",
            file=sys.stderr,
        )
        return 1
    extra = ["--info"] if args.verb == "info" else []
    command = [str(candidates[0]), *args.argv, *extra]
    os.execvp(command[0], command)
    return 0  # not reached: the player receives Ctrl-C itself


def _pkg(args: argparse.Namespace) -> int:
    try:
        if args.verb == "prefix":
            print(get_package_prefix(args.package))
        else:
            packages = [args.package] if args.package else sorted(get_packages_with_prefixes())
            for package in packages:
                for exe in _executables(package):
                    print(f"{package} {exe.name}")
    except PackageNotFoundError:
        print("Package not found", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ros2", description="ros2 stand-in (run, pkg, bag) for wheel-based ROS 2")
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="run an executable of a package")
    run.add_argument("--prefix", help="prefix command, e.g. 'gdb -ex run --args'")
    run.add_argument("package")
    run.add_argument("executable")
    run.add_argument("argv", nargs=argparse.REMAINDER)
    run.set_defaults(handler=_run)
    pkg = commands.add_parser("pkg", help="package information")
    pkg.add_argument("verb", choices=["prefix", "executables"])
    pkg.add_argument("package", nargs="?")
    pkg.set_defaults(handler=_pkg)
    bag = commands.add_parser("bag", help="play or describe a rosbag2 bag")
    bag.add_argument("verb", choices=["play", "info"])
    bag.add_argument("argv", nargs=argparse.REMAINDER, help="the bag, then the player's options")
    bag.set_defaults(handler=_bag)
    args = parser.parse_args(argv)
    if args.command == "pkg" and args.verb == "prefix" and not args.package:
        parser.error("ros2 pkg prefix needs a package name")
    if args.command == "bag" and not args.argv:
        parser.error(f"ros2 bag {args.verb} needs a bag")
    return int(args.handler(args))


if __name__ == "__main__":
    sys.exit(main())
