#!/usr/bin/env bash
# The README's recorded result: `reproduce fusion` then `reproduce ablation` on the quickstart's
# SYNTHETIC data (6 subjects, 5 train / 1 validation, 13 motions x 4 s, a 40 x 30 mat of 5 cm
# cells), size small. Usage: benchmarks/reproduce_synthetic.sh WORKDIR [STEPS] [SEEDS]
# Prints the wall time of each phase; the tables land in WORKDIR/{fusion,ablation}.md / .json.
set -euo pipefail
W=${1:?usage: $0 WORKDIR [STEPS] [SEEDS]}
STEPS=${2:-150}
SEEDS=${3:-3}
t0=$(date +%s)
if [ ! -f "$W/data/frappe_synthetic.json" ]; then
  frappe-jax synth --out "$W/data" --subjects 6 --seconds 4 --geometry 40x30@0.05 --no-frames
fi
t1=$(date +%s)
echo "phase synth: $((t1 - t0)) s"
for table in fusion ablation; do
  ts=$(date +%s)
  frappe-jax reproduce "$table" --data "$W/data" --workdir "$W" --size small --steps "$STEPS" \
    --seeds "$SEEDS"
  echo "phase reproduce $table: $(($(date +%s) - ts)) s"
done
echo "{\"steps\": $STEPS, \"seeds\": $SEEDS, \"wall_s\": $(($(date +%s) - t0))}"
