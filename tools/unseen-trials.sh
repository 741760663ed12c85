#!/usr/bin/env bash
# Estimates on trials the model never saw (issue 11): trains the models, calibrates their
# per-pass stage on calibration trials (seed 8), scores them on fresh trials (seed 991: 20 per
# configuration and case), and runs the fingerprint probe. Writes $OUT (default
# results/unseen). Resumable: a model or report that exists is reused.
#
#   tools/unseen-trials.sh            # the shipped model's recipe + Table I (3 splits × 3 seeds)
#   SEEDS="1" SPLITS="trial" tools/unseen-trials.sh   # a subset
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${WAKELINE_BIN_DIR:-${CARGO_TARGET_DIR:-target}/release}
[ -n "${WAKELINE_BIN_DIR:-}" ] || cargo build --release -p wakeline-trainer --bins
T=$BIN/wakeline-trainer
OUT=${OUT:-results/unseen}
SEEDS=${SEEDS:-1 2 3}
SPLITS=${SPLITS:-trial round-trip random}
FRESH=${FRESH:-20}
mkdir -p "$OUT/models" "$OUT/reports"
# The corpus: both cases, 5 speeds, 8 independent trials per configuration of 3 round trips.
DATA=(--y 250,300 --repetitions 3 --trials-per-config 8 --data-seed 7)
[ -s "$OUT/fingerprint.md" ] || "$T" fingerprint > "$OUT/fingerprint.md"
for split in $SPLITS; do
  for seed in $SEEDS; do
    m=$OUT/models/$split-s$seed
    # The training, then its per-pass stage calibrated: each reused where it exists (delete the
    # calibrated model and the report to recalibrate and rescore a trained one).
    if [ ! -s "$m.raw.wlm" ]; then
      "$T" train "${DATA[@]}" --seed "$seed" --split "$split" --lr 1e-3 --stride 16 \
        --eval-stride 8 --epochs 10 --patience 4 --name "t1-$split-s$seed" --out "$m.raw.wlm" \
        > "$m.train.txt"
    fi
    if [ ! -s "$m.wlm" ]; then
      "$T" calibrate --model "$m.raw.wlm" --out "$m.wlm" --reset --seed 8 > "$m.calibrate.txt"
    fi
    r=$OUT/reports/$split-s$seed.md
    [ -s "$r" ] || "$T" passes --model "$m.wlm" --per-config "$FRESH" --hop 4 --out "$r" > /dev/null
  done
done
echo "done: $OUT"
