#!/usr/bin/env bash
# Builds the message package in msg/ the ROS way, with `colcon build` (colcon-common-extensions
# over the ament wheels of the rclpy venv, no ROS install), sources the workspace's
# install/setup.bash and checks that rclpy imports owas_msgs from there and round-trips every
# message type through CDR.
#
#   scripts/ci_colcon.sh            (venv: $OWAS_ROS_VENV or /work/venvs/ros)
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${OWAS_ROS_VENV:-/work/venvs/ros}"
bash "$ROOT/scripts/ros_venv.sh" "$VENV" >/dev/null
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "colcon-common-extensions==0.3.0"

WS="$(mktemp -d)"
trap 'rm -rf "$WS"' EXIT
cd "$WS"
export AMENT_PREFIX_PATH="$VENV" CMAKE_PREFIX_PATH="$VENV" PATH="$VENV/bin:$PATH"
if ! colcon build --base-paths "$ROOT/msg" --build-base build --install-base install \
    --event-handlers console_direct- \
    --cmake-args -DPython3_EXECUTABLE="$VENV/bin/python" -DBUILD_TESTING=OFF >colcon.log 2>&1; then
  cat colcon.log
  cat log/latest_build/owas_msgs/stdout_stderr.log 2>/dev/null | tail -40
  exit 1
fi

# shellcheck disable=SC1091
set +u
source install/setup.bash
set -u
python - "$WS/install" <<'PY'
import sys
import owas_msgs
from owas_msgs import msg
from rclpy.serialization import deserialize_message, serialize_message

install = sys.argv[1]
assert owas_msgs.__file__.startswith(install), f"owas_msgs imported from {owas_msgs.__file__}"
names = ["Skeleton", "Object", "Objects", "FrameAction", "ActionSegmentation", "FrameLabel", "ActionSegment"]
for n in names:
    cls = getattr(msg, n)
    m = cls()
    assert deserialize_message(serialize_message(m), cls) == m, n
s = msg.Skeleton(joint_names=["a", "b"], confidence=[0.5, 1.0])
assert deserialize_message(serialize_message(s), msg.Skeleton).joint_names == ["a", "b"]
print(f"colcon: owas_msgs built and imported from {install} ({len(names)} types round-trip)")
PY
