#!/usr/bin/env bash
# Cross-checks owas bags against an independent implementation, both directions:
#   1. owas writes bags (examples/bag_interop.rs) with a JSON dump of their content; Python
#      `mcap` + `mcap-ros2-support` (decoding with the schema stored in the bag) and rclpy's
#      deserialize_message read them and compare field by field.
#   2. mcap-ros2-support writes bags with the owas_msgs schemas of the built ROS package; owas
#      reads them and compares with the Python-side dump.
#   3. A bag that owas damaged and then repaired (`bag::repair`, as `owas bag repair` does) is
#      read by Python `mcap`, by `rosbags` and by owas, and must hold exactly the messages of
#      its intact chunks.
#   4. rosbag2 directories that `owas synth --rosbag2` and `owas replay --rosbag2` write are
#      opened by `rosbags`' rosbag2 reader: metadata version 9, counts, QoS, and type
#      description hashes equal to the RIHS01 hashes rosbags computes.
# Each checker is also run once against a deliberately altered dump and must fail, so a
# checker that silently passes everything is caught. Exits non-zero on any mismatch.
#
#   scripts/ci_interop.sh            (venv: $OWAS_ROS_VENV or /work/venvs/ros)
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${OWAS_ROS_VENV:-/work/venvs/ros}"
cd "$ROOT"

bash scripts/ros_venv.sh "$VENV"
PY="$VENV/bin/python"
cargo build --release --example bag_interop
BIN="${CARGO_TARGET_DIR:-$ROOT/target}/release/examples/bag_interop"

WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
passed=0
failed=0
run() {
  local name="$1"; shift
  if "$@"; then passed=$((passed + 1)); echo "PASS $name"; else failed=$((failed + 1)); echo "FAIL $name"; fi
}
# Must fail: the checker is given a dump with one value changed.
run_must_fail() {
  local name="$1"; shift
  if "$@" >"$WORK/neg.log" 2>&1; then
    failed=$((failed + 1)); echo "FAIL $name (an altered dump was accepted)"; cat "$WORK/neg.log"
  else
    passed=$((passed + 1)); echo "PASS $name"
  fi
}
alter() {  # alter IN OUT: changes one float32 of the first message (a skeleton)
  "$PY" - "$1" "$2" <<'PY'
import json, sys
d = json.load(open(sys.argv[1], encoding="utf-8"))
m = d["messages"][0]["msg"]
m["confidence"][-1] = m["confidence"][-1] + 0.25
json.dump(d, open(sys.argv[2], "w", encoding="utf-8"))
PY
}

"$BIN" write "$WORK/rust"
for b in owas_take owas_outputs owas_repaired; do
  run "python reads $b.mcap" "$PY" scripts/check_bags.py read "$WORK/rust/$b.mcap" "$WORK/rust/$b.json"
done
alter "$WORK/rust/owas_take.json" "$WORK/rust/altered.json"
run_must_fail "python rejects an altered dump" "$PY" scripts/check_bags.py read "$WORK/rust/owas_take.mcap" "$WORK/rust/altered.json"
for b in owas_take owas_repaired; do
  run "rosbags reads $b.mcap" "$PY" scripts/check_rosbags.py "$WORK/rust/$b.mcap" "$WORK/rust/$b.json"
done
alter "$WORK/rust/owas_repaired.json" "$WORK/rust/altered_repaired.json"
run_must_fail "rosbags rejects an altered dump" "$PY" scripts/check_rosbags.py "$WORK/rust/owas_repaired.mcap" "$WORK/rust/altered_repaired.json"
run "owas reads owas_repaired.mcap" "$BIN" check "$WORK/rust/owas_repaired.mcap" "$WORK/rust/owas_repaired.json" --take

"$PY" scripts/check_bags.py write "$WORK/py"
run "owas reads python_take.mcap" "$BIN" check "$WORK/py/python_take.mcap" "$WORK/py/python_take.json" --take
run "owas reads python_outputs.mcap" "$BIN" check "$WORK/py/python_outputs.mcap" "$WORK/py/python_outputs.json"
alter "$WORK/py/python_take.json" "$WORK/py/altered.json"
run_must_fail "owas rejects an altered dump" "$BIN" check "$WORK/py/python_take.mcap" "$WORK/py/altered.json" --take

OWAS="${CARGO_TARGET_DIR:-$ROOT/target}/release/owas"
cargo build --release -p owas-cli
"$OWAS" synth --layout bimacs --out "$WORK/rb2/synth" --subjects 2 --takes-per-task 1 --tasks pouring --rosbag2 >/dev/null 2>&1
"$OWAS" synth --layout h2o --out "$WORK/rb2/synth_h2o" --subjects 2 --set test_subject=2 --takes-per-task 1 --tasks milk --rosbag2 >/dev/null 2>&1
"$OWAS" replay "$WORK/rb2/synth/test" --config config/bimacs.yaml --no-plots --rosbag2 -o "$WORK/rb2/replay" >/dev/null 2>&1
mapfile -t DIRS < <(find "$WORK/rb2" -name metadata.yaml -printf '%h\n' | sort)
run "rosbags opens ${#DIRS[@]} rosbag2 directories of synth and replay" "$PY" scripts/check_rosbag2.py "${DIRS[@]}"
cp -r "${DIRS[0]}" "$WORK/rb2/altered"
sed -i '0,/type_description_hash: RIHS01_/s//type_description_hash: RIHS01_0/' "$WORK/rb2/altered/metadata.yaml"
run_must_fail "rosbags check rejects a wrong type hash" "$PY" scripts/check_rosbag2.py "$WORK/rb2/altered"

echo "interop: $passed passed, $failed failed"
[[ "$failed" -eq 0 ]]
