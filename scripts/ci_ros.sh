#!/usr/bin/env bash
# The ROS 2 part of CI: builds the rclpy (Jazzy) venv with owas_msgs, then runs every test
# that speaks DDS inside a private network namespace that has only loopback, on a
# non-default ROS_DOMAIN_ID, so no DDS traffic can leave the machine.
#
#   scripts/ci_ros.sh [--bench]        (--bench also runs the node latency benchmark)
#
# Needs root or unprivileged user namespaces for `unshare -n` (with -r when not root).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
export OWAS_ROS_VENV="${OWAS_ROS_VENV:-/work/venvs/ros}"
"$ROOT/scripts/ros_venv.sh" "$OWAS_ROS_VENV"

cargo build --release
# Build the DDS tests outside the namespace (cargo may need the network for nothing, but
# compiling inside would hold the namespace for minutes).
cargo test --release --workspace --test node_rclpy --test node_dds --no-run

UNSHARE=(unshare -n)
[[ "$(id -u)" == 0 ]] || UNSHARE=(unshare -r -n)

run_in_netns() {
  "${UNSHARE[@]}" bash -c 'ip link set lo up && ip link set lo multicast on &&
    ip route add 224.0.0.0/4 dev lo && exec "$@"' netns "$@"
}

export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-73}"
export OWAS_REQUIRE_DDS=1
export ROS_DISTRO=jazzy
run_in_netns cargo test --release --workspace --test node_dds --test node_rclpy -- --test-threads=1

if [[ "${1:-}" == "--bench" ]]; then
  run_in_netns "${CARGO_TARGET_DIR:-$ROOT/target}/release/owas" bench node
fi
