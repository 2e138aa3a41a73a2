# Source this file: the environment every process of the workspace needs (ROS_ON_PIP.md).
# shellcheck shell=bash
_aegdn_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export VIRTUAL_ENV="${AEGDN_VENV:-$_aegdn_root/.venv}"
export PATH="$VIRTUAL_ENV/bin:$PATH"
# ament_index finds the wheel packages through the venv prefix; install/setup.bash then adds the workspace.
export AMENT_PREFIX_PATH="$VIRTUAL_ENV"
# REQUIRED here: DDS discovery stays on loopback, never multicast onto the machine's network.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# Shared-memory segments large enough for 640x480 image pairs, UDP only on 127.0.0.1.
export FASTRTPS_DEFAULT_PROFILES_FILE="$_aegdn_root/config/fastdds_profile.xml"
export ROS_LOG_DIR="${ROS_LOG_DIR:-${TMPDIR:-/tmp}/aegdn-ros-log}"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-42}"
export PYTHONUNBUFFERED=1
# OpenMP threads sleep instead of spinning while they wait: on a shared 2-core machine spinning made
# inference 2-20x slower whenever another process was busy (measured by `aegdn benchmark`). On a machine
# the process has to itself, GOMP_SPINCOUNT=10000 (libgomp prefers it to this) makes small operators
# about 3x faster (aegdn_core/threads.py).
export OMP_WAIT_POLICY="${OMP_WAIT_POLICY:-PASSIVE}"
if [ -f "$_aegdn_root/install/setup.bash" ]; then
    # shellcheck disable=SC1091
    set +u; source "$_aegdn_root/install/setup.bash"; set -u 2>/dev/null || true
fi
case ":$AMENT_PREFIX_PATH:" in
    *":$VIRTUAL_ENV:"*) ;;
    *) export AMENT_PREFIX_PATH="$AMENT_PREFIX_PATH:$VIRTUAL_ENV" ;;
esac
# `aegdn` (the core's command line) lives in the layout ros2 run expects; put it on PATH too.
export PATH="$_aegdn_root/install/aegdn_core/lib/aegdn_core:$PATH"
unset _aegdn_root
