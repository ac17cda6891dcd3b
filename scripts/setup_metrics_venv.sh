#!/usr/bin/env bash
# Creates the Python environment of scripts/make_metric_fixtures.py (pinned versions).
# Usage: scripts/setup_metrics_venv.sh [VENV_DIR]   (default /work/venvs/metrics)
set -euo pipefail
venv="${1:-/work/venvs/metrics}"
here="$(cd "$(dirname "$0")" && pwd)"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install -q -r "$here/requirements-metrics.txt"
