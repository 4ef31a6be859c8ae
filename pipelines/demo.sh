#!/usr/bin/env bash
# `make demo`: the whole pipeline on the bundled sample recording, ending with the evaluation table.
set -euo pipefail
cd "$(dirname "$0")/.."
VIFUSE=${VIFUSE:-.venv/bin/vifuse}
OUT=${OUT:-demo_out}
if [ -f sample_data/rig.yaml ] && "$VIFUSE" run --help >/dev/null 2>&1 && python3 - <<'PY' 2>/dev/null
import importlib.util, sys
sys.exit(0 if importlib.util.find_spec("vifuse_cli.pipeline") else 1)
PY
then
  # every method side by side, with plots (the defaults solve with the most accurate method only)
  "$VIFUSE" run sample_data/rig.yaml --out "$OUT" --config pipelines/compare_methods.toml
else
  echo "demo: pipeline stages not all implemented yet; showing the CLI" >&2
  "$VIFUSE" --version
  "$VIFUSE" --help
fi
