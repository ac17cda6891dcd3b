#!/usr/bin/env bash
# Runs every test of owas:
#   1. the Rust test suite, inside a loopback-only network namespace on a non-default
#      ROS_DOMAIN_ID (the node and DDS tests speak real DDS there; nothing leaves the machine);
#   2. the independent-reader checks of the bags (Python mcap + mcap-ros2-support, rclpy);
#   3. among those, the rclpy (ROS 2 Jazzy, PyPI wheels) harness against the owas node;
#   4. the shipped model's metrics recomputed from a replay's per-frame export by the
#      reference metrics (numpy, scipy, scikit-learn; scripts/ci_metrics.sh);
#   5. `colcon build` of the message package in msg/, imported by rclpy from its install
#      space (scripts/ci_colcon.sh);
#   6. a 2-minute soak of the node with faults injected (`owas bench soak`).
# The Python environment is created on first use (scripts/ros_venv.sh). OWAS_REQUIRE_DDS=1
# makes the DDS tests fail, rather than skip, if they find no namespace or no rclpy.
#
#   bash scripts/test.sh
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
export OWAS_ROS_VENV="${OWAS_ROS_VENV:-$ROOT/.venv-ros}"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-73}"
export ROS_DISTRO=jazzy

echo "== build"
cargo build --release --workspace --all-targets

echo "== python environment (rclpy Jazzy wheels, owas_msgs, mcap readers)"
bash scripts/ros_venv.sh "$OWAS_ROS_VENV"

echo "== bag interop with an independent reader"
bash scripts/ci_interop.sh

echo "== colcon build of msg/ (owas_msgs), imported by rclpy"
bash scripts/ci_colcon.sh

echo "== metrics recomputed independently from an exported replay"
export OWAS_METRICS_VENV="${OWAS_METRICS_VENV:-$ROOT/.venv-metrics}"
bash scripts/ci_metrics.sh

echo "== rust tests, DDS and rclpy harness included (inside a loopback-only network namespace)"
# One test at a time: the DDS tests share the loopback network and the two cores, and a test
# that loads the machine must not delay another one's discovery.
OWAS_REQUIRE_DDS=1 RUST_TEST_THREADS=1 bash scripts/netns.sh cargo test --release --offline --workspace --no-fail-fast

echo "== soak: the node for 2 minutes, faults injected (the 1-hour figures are in README)"
# The shipped model at 15 fps; a 10x burst, a publisher that dies and comes back, a
# QoS-incompatible peer and garbage CDR; fails if a check fails (FAIL lines).
ROS_DOMAIN_ID=$((ROS_DOMAIN_ID + 40)) bash scripts/netns.sh target/release/owas bench soak --seconds 120 --block 30
