#!/usr/bin/env bash
# Regenerate sample_data/ (the bundled two-drone recording) with the simulator: same bytes every time
# (on the same numpy / OpenCV / zstd / pyarrow versions, see constraints.txt).
#   bash pipelines/make_sample_data.sh   (uses .venv/bin/vifuse; override with e.g. VIFUSE="python -m vifuse_cli")
# 12 s of two quadrotors flying horizontal loops and facing each other, 1.5 s static before take-off,
# six static red landmark tags where the cameras look, EuRoC-like IMU noise and random initial biases.
# The cameras run at 20 Hz with JPEG quality 80 (instead of 30 Hz / 90) to keep the folder under 15 MB.
# sample_data/README.md is kept; every other file in sample_data/ is replaced.
set -euo pipefail
cd "$(dirname "$0")/.."
VIFUSE=${VIFUSE:-.venv/bin/vifuse}
NEW=sample_data.new
rm -rf "$NEW"
$VIFUSE simulate --out "$NEW" --scenario loops --agents 2 --duration 12 --seed 0 \
  --landmarks 6 --camera-rate 20 --jpeg-quality 80 --static 1.5 --yaw face
mkdir -p sample_data
find sample_data -mindepth 1 -maxdepth 1 ! -name README.md -exec rm -rf {} +
mv "$NEW"/* sample_data/
rmdir "$NEW"
du -sh sample_data
