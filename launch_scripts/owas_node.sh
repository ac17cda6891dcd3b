#!/usr/bin/env bash
# Starts the owas ROS 2 node with a runtime config.
#
#   launch_scripts/owas_node.sh CONFIG.yaml [--model M] [--name N] [--namespace NS]
#                               [--remap from:=to ...] [--domain-id D]
#
# The node honours ROS_DOMAIN_ID (or node.domain_id in the config, or --domain-id). It stops
# cleanly on SIGINT/SIGTERM (Ctrl-C): the pipeline is flushed and the last decisions are
# published. OWAS_BIN overrides the binary (default: `owas` on PATH, else the release build
# of this checkout); OWAS_LOG sets the log filter (default: owas at info, dependencies at
# warn). Arguments after --ros-args go to ROS (-p NAME:=VALUE, --params-file FILE, -r A:=B).
set -euo pipefail

if [[ $# -lt 1 || "$1" == -h || "$1" == --help ]]; then
  sed -n '2,11p' "$0" | sed 's/^# \{0,1\}//'
  exit 2
fi
CONFIG="$1"
shift
[[ -f "$CONFIG" ]] || { echo "owas_node.sh: no such config: $CONFIG" >&2; exit 2; }

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BIN="${OWAS_BIN:-}"
if [[ -z "$BIN" ]]; then
  if command -v owas >/dev/null 2>&1; then
    BIN="$(command -v owas)"
  else
    BIN="$ROOT/target/release/owas"
  fi
fi
[[ -x "$BIN" ]] || { echo "owas_node.sh: $BIN not found; run cargo build --release" >&2; exit 2; }
# ros2-client warns when ROS_DISTRO is unset; it speaks the Jazzy wire format.
export ROS_DISTRO="${ROS_DISTRO:-jazzy}"
# exec: signals from the shell or a service manager reach the node itself.
exec "$BIN" node --config "$CONFIG" "$@"
