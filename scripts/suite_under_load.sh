#!/usr/bin/env bash
# Runs the whole Rust test suite N times in a row (as scripts/test.sh does: inside the
# loopback-only namespace, one test at a time, DDS tests required) while a parallel cargo
# build loads the CPU, and reports the passes out of N with the tests that failed. The load
# is a release build of the workspace into its own target directory, cleaned and restarted
# in a loop for as long as the runs last.
#
#   scripts/suite_under_load.sh [N]        (default 10; build the workspace first)
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
N="${1:-10}"
export OWAS_ROS_VENV="${OWAS_ROS_VENV:-$ROOT/.venv-ros}"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-73}"
export ROS_DISTRO=jazzy
OUT="${OWAS_LOAD_LOGS:-$(mktemp -d)}"
LOAD_TARGET="$(mktemp -d)"

setsid bash -c "while true; do CARGO_TARGET_DIR='$LOAD_TARGET' cargo build --release --offline \
  --workspace -j 2 >/dev/null 2>&1; rm -rf '$LOAD_TARGET/release'; done" &
LOADER=$!
trap 'kill -- -"$LOADER" 2>/dev/null || true; rm -rf "$LOAD_TARGET"' EXIT

passes=0
for i in $(seq 1 "$N"); do
  log="$OUT/run$i.log"
  start=$(date +%s)
  if OWAS_REQUIRE_DDS=1 RUST_TEST_THREADS=1 bash scripts/netns.sh \
      cargo test --release --offline --workspace --no-fail-fast >"$log" 2>&1; then
    passes=$((passes + 1))
    echo "run $i: pass ($(( $(date +%s) - start )) s, load average $(cut -d' ' -f1 /proc/loadavg))"
  else
    echo "run $i: FAIL ($(( $(date +%s) - start )) s): $(grep -E '^test .* FAILED$' "$log" | sed 's/^test //; s/ \.\.\. FAILED//' | tr '\n' ' ')"
  fi
done
echo "passes: $passes/$N (logs in $OUT)"
[[ "$passes" == "$N" ]]
