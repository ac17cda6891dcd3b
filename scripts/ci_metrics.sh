#!/usr/bin/env bash
# Recomputes the shipped model's evaluation metrics independently of owas: a replay of the
# sample test bags exports every decided frame (--export-frames), and scripts/score_frames.py
# scores that export, with the feature export for the ACC_OOD variants, with the reference
# metrics (shared/reference/metrics.py, on numpy, scipy and scikit-learn) and compares with
# report.json. The checker is also run on an export with one frame's prediction changed, and
# on a feature export with the flagged frames' features replaced by noise; both must fail.
# Exits non-zero on any mismatch.
#
#   scripts/ci_metrics.sh            (venv: $OWAS_METRICS_VENV or /work/venvs/metrics)
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${OWAS_METRICS_VENV:-/work/venvs/metrics}"
cd "$ROOT"

bash scripts/setup_metrics_venv.sh "$VENV"
PY="$VENV/bin/python"
SHARED="${OWAS_SHARED:-$ROOT/../shared}"
BIN="${CARGO_TARGET_DIR:-$ROOT/target}/release/owas"

WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
"$BIN" replay bags/bimacs/test --config config/bimacs.yaml --out "$WORK/out" --no-plots \
  --export-frames "$WORK/out/frames.csv" --export-features "$WORK/out/features.safetensors" >/dev/null
"$PY" scripts/score_frames.py "$WORK/out/frames.csv" "$WORK/out/report.json" --shared "$SHARED" \
  --features "$WORK/out/features.safetensors" | tee "$WORK/scored.txt"
# The clustering figures must have been recomputed, not skipped.
for k in acc_ood acc_ood_e2e h_score; do
  grep -q "^$k " "$WORK/scored.txt" || { echo "FAIL: $k was not recomputed"; exit 1; }
done

# Must fail: the first known-class frame's published label changed to another class.
"$PY" - "$WORK/out/frames.csv" "$WORK/altered.csv" <<'PY'
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1], newline="")))
for r in rows:
    if r["novel"] == "0" and int(r["truth"]) >= 0 and r["prediction_name"] == r["truth_name"]:
        r["prediction_name"] = "<altered>"
        break
w = csv.DictWriter(open(sys.argv[2], "w", newline=""), fieldnames=list(rows[0].keys()))
w.writeheader()
w.writerows(rows)
PY
if "$PY" scripts/score_frames.py "$WORK/altered.csv" "$WORK/out/report.json" --shared "$SHARED" >"$WORK/neg.log" 2>&1; then
  echo "FAIL: an altered export was accepted"; cat "$WORK/neg.log"; exit 1
fi
# Must fail too: the flagged frames' features replaced by noise (the clustering figures move).
"$PY" - "$WORK/out/features.safetensors" "$WORK/altered.safetensors" <<'PY'
import sys
import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file, save_file
meta = safe_open(sys.argv[1], "np").metadata()
t = load_file(sys.argv[1])
flagged = t["novel"].astype(bool)
t["feat"][flagged] = np.random.default_rng(0).normal(size=(int(flagged.sum()), t["feat"].shape[1]))
save_file(t, sys.argv[2], metadata=meta)
PY
if "$PY" scripts/score_frames.py "$WORK/out/frames.csv" "$WORK/out/report.json" --shared "$SHARED" \
  --features "$WORK/altered.safetensors" >"$WORK/neg2.log" 2>&1; then
  echo "FAIL: an altered feature export was accepted"; cat "$WORK/neg2.log"; exit 1
fi
echo "metrics: recomputed independently, and an altered frame or feature export is rejected"
