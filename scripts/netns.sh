#!/usr/bin/env bash
# Runs a command inside a private network namespace that has only loopback (with multicast
# routed to it), so that DDS discovery and traffic cannot leave this machine.
#
#   scripts/netns.sh COMMAND [ARGS...]
#
# Needs root, or unprivileged user namespaces (then `unshare -r` maps the user to root).
set -euo pipefail
UNSHARE=(unshare -n)
[[ "$(id -u)" == 0 ]] || UNSHARE=(unshare -r -n)
exec "${UNSHARE[@]}" bash -c 'ip link set lo up && ip link set lo multicast on &&
  ip route add 224.0.0.0/4 dev lo && export OWAS_IN_NETNS=1 && exec "$@"' netns "$@"
