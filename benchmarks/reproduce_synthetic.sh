#!/usr/bin/env bash
# The README's recorded result: `reproduce fusion` then `reproduce ablation` on the quickstart's
# SYNTHETIC data (6 subjects, 5 train / 1 validation, 13 motions x 4 s, a 40 x 30 mat of 5 cm
# cells), size small.
# Usage: benchmarks/reproduce_synthetic.sh WORKDIR [STEPS] [FUSION_SEEDS] [ABLATION_SEEDS]
# Prints the wall time of each phase and a final JSON line; the tables land in
# WORKDIR/{fusion,ablation}.md / .json / _curves.png. The ablation reuses the fusion's FRAPPE runs;
# 0 seeds skips a table (the README's pose-budget run: `reproduce_synthetic.sh W 1600 1 0`).
set -euo pipefail
W=${1:?usage: $0 WORKDIR [STEPS] [FUSION_SEEDS] [ABLATION_SEEDS]}
STEPS=${2:-150}
FUSION_SEEDS=${3:-2}
ABLATION_SEEDS=${4:-1}
t0=$(date +%s)
if [ ! -f "$W/data/frappe_synthetic.json" ]; then
  frappe-jax synth --out "$W/data" --subjects 6 --seconds 4 --geometry 40x30@0.05 --no-frames
fi
echo "phase synth: $(($(date +%s) - t0)) s"
for spec in "fusion $FUSION_SEEDS" "ablation $ABLATION_SEEDS"; do
  set -- $spec
  [ "$2" -gt 0 ] || continue
  ts=$(date +%s)
  frappe-jax reproduce "$1" --data "$W/data" --workdir "$W" --size small --steps "$STEPS" \
    --seeds "$2"
  echo "phase reproduce $1: $(($(date +%s) - ts)) s"
done
echo "{\"steps\": $STEPS, \"fusion_seeds\": $FUSION_SEEDS, \"ablation_seeds\": $ABLATION_SEEDS, \"wall_s\": $(($(date +%s) - t0))}"
