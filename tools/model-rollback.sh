#!/usr/bin/env bash
# A signed model rolled back by putting yesterday's release again, before and after an
# estimator restart: two releases of the shipped model signed one after the other, an estimator
# with --trust and a state file, both records published, the estimator restarted, both published
# again. Prints what the estimator swapped in and refused, and its state file (docs/trust.md).
#   tools/model-rollback.sh       # the debug binaries of the workspace build (WAKELINE_BIN_DIR)
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${WAKELINE_BIN_DIR:-${CARGO_TARGET_DIR:-target}/debug}
PORT=${PORT:-17492}
EP=tcp/127.0.0.1:$PORT
Z=(--mode peer --no-multicast-scouting)
DIR=$(mktemp -d)
trap 'kill -9 $(jobs -p) 2>/dev/null || true; rm -rf "$DIR"' EXIT
export RUST_LOG=info,zenoh=warn
T=$BIN/wakeline-trainer
"$T" keygen --out "$DIR/trainer.key" >/dev/null
"$T" sign --model models/paper-grid.wlm --key "$DIR/trainer.key" --out "$DIR/older.wlm" | sed -n 1p
sleep 1.1
"$T" sign --model models/paper-grid.wlm --key "$DIR/trainer.key" --out "$DIR/newer.wlm" | sed -n 1p
estimator() {
  "$BIN/wakeline-estimator" run --node est-demo --listen "$EP" "${Z[@]}" \
    --trust "$DIR/trainer.key.pub" --model-state "$DIR/state.json" 2>"$DIR/est$1.log" &
  est=$!
  sleep 3
}
publish() { "$T" publish --model "$DIR/$1.wlm" --connect "$EP" "${Z[@]}" 2>/dev/null | sed "s/^/  /"; sleep 1; }
echo "== estimator 1"
estimator 1
publish older; publish newer; publish older
kill -TERM "$est"; wait "$est" || true
echo "== estimator 2 (restarted, same state file)"
estimator 2
publish older; publish newer
kill -TERM "$est"; wait "$est" || true
for n in 1 2; do
  echo "== estimator $n said:"
  grep -E "model swapped|refused a published model|running the newest release" "$DIR/est$n.log" | sed -E 's/^.*(INFO|WARN|ERROR) //' | cut -c1-240
done
echo "== $DIR/state.json"
cat "$DIR/state.json"
