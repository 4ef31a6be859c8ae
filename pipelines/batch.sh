#!/usr/bin/env bash
# Run `vifuse run` on every rig in a folder (one OUT per flight), then combine the summaries.
#
#   pipelines/batch.sh RIGS_DIR OUT_ROOT [extra `vifuse run` options...]
#
# RIGS_DIR holds one rig YAML per flight (*.yaml); flight NAME.yaml goes to OUT_ROOT/NAME/.
# Re-running skips flights and stages that are up to date. A failing flight does not stop the
# batch: its exit code and one-line error are in OUT_ROOT/batch.log; the batch exits 1 if any failed.
# Parallelism: each flight uses --workers (default: all cores); to run flights side by side on a big
# machine set JOBS=N (then give each flight --workers 1 or 2).
set -uo pipefail
if [ $# -lt 2 ]; then
  echo "usage: $0 RIGS_DIR OUT_ROOT [vifuse run options...]" >&2
  exit 2
fi
RIGS_DIR=$1
OUT_ROOT=$2
shift 2
VIFUSE=${VIFUSE:-vifuse}
JOBS=${JOBS:-1}
mkdir -p "$OUT_ROOT"
LOG="$OUT_ROOT/batch.log"
: > "$LOG"

run_one() {
  rig=$1
  name=$(basename "${rig%.*}")
  out="$OUT_ROOT/$name"
  if "$VIFUSE" --quiet run "$rig" --out "$out" --json "${@:2}" > "$out.run.json.tmp" 2> "$out.stderr"; then
    mv "$out.run.json.tmp" "$out.run.json"
    echo "ok $name" >> "$LOG"
  else
    code=$?
    rm -f "$out.run.json.tmp"
    echo "FAILED($code) $name: $(tail -n 1 "$out.stderr")" >> "$LOG"
  fi
}
export -f run_one
export VIFUSE OUT_ROOT LOG

shopt -s nullglob
rigs=("$RIGS_DIR"/*.yaml "$RIGS_DIR"/*.yml)
if [ ${#rigs[@]} -eq 0 ]; then
  echo "batch: no rig files (*.yaml) in $RIGS_DIR" >&2
  exit 2
fi
printf '%s\0' "${rigs[@]}" | xargs -0 -P "$JOBS" -I{} bash -c 'run_one "$@"' _ {} "$@"

outs=()
for rig in "${rigs[@]}"; do
  name=$(basename "${rig%.*}")
  [ -d "$OUT_ROOT/$name" ] && outs+=("$OUT_ROOT/$name")
done
if [ ${#outs[@]} -gt 0 ]; then
  "$VIFUSE" --quiet combine "${outs[@]}" --summary "$OUT_ROOT/summary.json"
fi
cat "$LOG" >&2
if grep -q '^FAILED' "$LOG"; then exit 1; fi
exit 0
