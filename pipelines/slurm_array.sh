#!/usr/bin/env bash
#SBATCH --job-name=vifuse
#SBATCH --cpus-per-task=8
#SBATCH --mem=8G
#SBATCH --time=02:00:00
# Slurm array job: task i runs `vifuse run` on the i-th rig of RIGS_DIR (sorted).
#   sbatch --array=0-N pipelines/slurm_array.sh RIGS_DIR OUT_ROOT
set -euo pipefail
RIGS_DIR=$1
OUT_ROOT=$2
mapfile -t rigs < <(ls "$RIGS_DIR"/*.yaml | sort)
rig=${rigs[$SLURM_ARRAY_TASK_ID]}
name=$(basename "${rig%.*}")
mkdir -p "$OUT_ROOT"
exec vifuse run "$rig" --out "$OUT_ROOT/$name" --workers "${SLURM_CPUS_PER_TASK:-0}" --json > "$OUT_ROOT/$name.run.json"
