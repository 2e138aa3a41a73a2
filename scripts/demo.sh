#!/usr/bin/env bash
# Sets everything up (scripts/setup.sh) and runs the main job: the simulated eye-in-hand grasp loop with the
# shipped weights — bridge, detector and executor as separate ROS processes — then prints the success table.
# Extra arguments go to the trial runner, e.g. `scripts/demo.sh --trials 50 --scene clutter --seed 3`.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
# shellcheck disable=SC1091
source "$ROOT/scripts/env.sh"
cd "$ROOT"
exec ros2 run grasp_sim_bridge trials "$@"
