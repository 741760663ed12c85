#!/usr/bin/env bash
# A real recording through the live system, judged twice: `wakeline-storage import` makes it a
# trial file, `wakeline-storage replay` plays it to a live `wakeline-estimator` (every sample,
# the model file's own chain), `wakeline-monitor` scores what the estimator published against
# the laser; beside it `wakeline-trainer eval --csv` judges the same model on the same file.
# Every service is a process. The single-window figures are of the same windows and should be
# the same to the window; the fused and per-pass ones differ where the live chain starts
# earlier (at the first window, eval at its lead-in) or steps every sample (eval's per-pass
# replay every PASS_HOP).
#   tools/recording-live.sh MODEL.wlm FILE.csv [LABELS.json]   # default examples/leg-kick-labels.json
#   RATE=10 (replay speed-up), WAKELINE_BIN_DIR, WAKELINE_MONITOR (default: the CI venv's)
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 2 ] || { sed -n '2,12p' "$0"; exit 2; }
MODEL=$1 CSV=$2 LABELS=${3:-examples/leg-kick-labels.json}
BIN=${WAKELINE_BIN_DIR:-${CARGO_TARGET_DIR:-target}/debug}
MON=${WAKELINE_MONITOR:-$HOME/.cache/wakeline/venv/bin/wakeline-monitor}
RATE=${RATE:-10}
PORT=${PORT:-17493}
EP=tcp/127.0.0.1:$PORT
Z=(--mode peer --no-multicast-scouting)
DIR=$(mktemp -d)
trap 'kill -9 $(jobs -p) 2>/dev/null || true; [ -n "${KEEP:-}" ] || rm -rf "$DIR"' EXIT
export RUST_LOG=warn
echo "== wakeline-trainer eval --model $MODEL --labels $LABELS --csv $CSV"
"$BIN/wakeline-trainer" eval --model "$MODEL" --labels "$LABELS" --csv "$CSV" 2>/dev/null >"$DIR/eval.txt"
sed -n '1,3p' "$DIR/eval.txt"
grep -E '^\| per pass \| [0-9.]+ \|' "$DIR/eval.txt" | tail -1 |
  awk -F'|' '{printf "  per pass (RMSE, class, direction): %s %s %s\n", $3, $4, $5}'
echo "== wakeline-storage import"
"$BIN/wakeline-storage" import --labels "$LABELS" --csv "$CSV" --robot rec1 --dir "$DIR/data" | sed -n 1p
TRIAL=$(ls "$DIR"/data/rec1/*.mcap)
"$BIN/wakeline-estimator" run --node est-rec --model "$MODEL" --no-follow --every 1 \
  --listen "$EP" "${Z[@]}" 2>"$DIR/est.log" & est=$!
"$MON" --connect "$EP" --key 'wakeline/rec1/**' --plain --interval 30 \
  --summary-json "$DIR/summary.json" >"$DIR/monitor.log" 2>&1 & mon=$!
sleep 4
echo "== wakeline-storage replay (--rate $RATE) → wakeline-estimator --every 1 → wakeline-monitor"
"$BIN/wakeline-storage" replay "$TRIAL" --rate "$RATE" --connect "$EP" "${Z[@]}" 2>"$DIR/replay.log" >/dev/null
sleep 3
kill -INT "$mon"; wait "$mon" || true
kill -TERM "$est"; wait "$est" || true
python3 - "$DIR/summary.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))["robots"].get("rec1")
if not r or not r["scored"]:
    sys.exit(f"the monitor scored nothing: {r}")
f = lambda v: "-" if v is None else f"{v:.3f}"
print(f"  monitor: {r['samples']} samples, {r['estimates']} estimates, {r['scored']} scored "
      f"(unpaired {r['unpaired']})")
print(f"  single-window: x̂ RMSE {r['single_rmse_mm']:.1f} mm, class accuracy {f(r['single_speed_acc'])}, "
      f"direction accuracy {f(r['single_dir_acc'])}, n {r['scored']}")
print(f"  fused:         x̂ RMSE {r['rmse_mm']:.1f} mm, class accuracy {f(r['fused_speed_acc'])}, "
      f"direction accuracy {f(r['fused_dir_acc'])}")
print(f"  per pass:      class accuracy {f(r['pass_speed_acc'])}, direction accuracy {f(r['pass_dir_acc'])}")
PY
