#!/usr/bin/env bash
# The demo's own verdict over several seeds: runs `wakeline demo` (testbed → edge → zenoh →
# estimator, no storage) once per seed and sums its closing line, "at the end of each pass, the
# per-pass estimate had the speed right in A of B passes and the direction in C". The demo judges
# a pass at its PassEnd event, when the carriage reaches the guide's end: the estimate that
# stands after the leader has left the range (issue 37's target: ≥ 19 of 20 at y = 300 mm,
# 800 mm/min, five seeds of two round trips).
#
#   tools/demo-seeds.sh                          # y 300, 800 mm/min, seeds 1–5, the shipped model
#   tools/demo-seeds.sh --model /tmp/m.wlm       # any further flags go to `wakeline demo`
#
#   Y=250 SPEED=600 SEEDS="1 2 3" REPS=2 PORT=17601 WAKELINE_BIN_DIR=target/release
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${WAKELINE_BIN_DIR:-${CARGO_TARGET_DIR:-target}/debug}
[ -x "$BIN/wakeline" ] || { echo "$0: no $BIN/wakeline (cargo build --workspace --bins, or set WAKELINE_BIN_DIR)" >&2; exit 2; }
export PATH="$BIN:$PATH"
Y=${Y:-300} SPEED=${SPEED:-800} SEEDS=${SEEDS:-1 2 3 4 5} REPS=${REPS:-2} PORT=${PORT:-17601}
log=$(mktemp)
trap 'rm -f "$log"' EXIT
v_total=0 d_total=0 n_total=0
for s in $SEEDS; do
  if ! wakeline demo --y "$Y" --speed "$SPEED" --repetitions "$REPS" --seed "$s" --no-record \
      --port "$PORT" "$@" > "$log" 2>&1; then
    echo "$0: demo seed $s failed:" >&2; tail -20 "$log" >&2; exit 1
  fi
  line=$(grep -E "at the end of each pass, the per-pass estimate had the speed right in [0-9]+ of [0-9]+ passes and the direction in [0-9]+" "$log" | tail -1 || true)
  [ -n "$line" ] || { echo "$0: demo seed $s printed no verdict:" >&2; tail -20 "$log" >&2; exit 1; }
  read -r v n d < <(sed -E 's/.*speed right in ([0-9]+) of ([0-9]+) passes and the direction in ([0-9]+).*/\1 \2 \3/' <<<"$line")
  printf 'seed %s: speed right %s of %s, direction %s\n' "$s" "$v" "$n" "$d"
  grep "end of pass" "$log" | sed 's/^ */  /' || true
  v_total=$((v_total + v)) d_total=$((d_total + d)) n_total=$((n_total + n))
done
echo "y $Y mm, $SPEED mm/min, seeds $SEEDS: speed right after $v_total of $n_total passes, direction $d_total of $n_total"
