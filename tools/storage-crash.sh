#!/usr/bin/env bash
# Storage SIGKILLed during trial t1; t1's Stop and t2's Start are lost while it is down; it comes
# back during t2. Every service is a process: simulated edges (one per trial, listening), storage
# connecting to them. Prints what storage holds afterwards: each file, whether it is a trial,
# its configuration and its message count (docs/trust.md, "Trials continue by identity").
#   tools/storage-crash.sh          # the debug binaries of the workspace build (WAKELINE_BIN_DIR)
#   tools/storage-crash.sh --train  # then `wakeline-trainer train --storage` on what it holds
#                                   # (one short epoch): its table of trials used and left out
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${WAKELINE_BIN_DIR:-${CARGO_TARGET_DIR:-target}/debug}
PORT=${PORT:-17491}
EP=tcp/127.0.0.1:$PORT
Z=(--mode peer --no-multicast-scouting)
DIR=$(mktemp -d)
[ -z "${KEEP:-}" ] || echo "keeping $DIR"
trap 'kill -9 $(jobs -p) 2>/dev/null || true; [ -n "${KEEP:-}" ] || rm -rf "$DIR"' EXIT
export RUST_LOG=warn
edge() { exec "$BIN/wakeline-edge" --simulate --rate 10 --robot r1 --repetitions 1 --listen "$EP" "${Z[@]}" "$@"; }
storage() { exec "$BIN/wakeline-storage" run --dir "$DIR/data" --connect "$EP" "${Z[@]}"; }

edge --y 250 --speed 800 --seed 1 2>"$DIR/edge1.log" & e1=$!
storage 2>"$DIR/storage1.log" >/dev/null & s1=$!
sleep 4
kill -9 "$s1"                       # storage dies during t1
echo "storage SIGKILLed during t1"
wait "$e1" || true                  # t1 ends: its Stop is lost
edge --y 300 --speed 600 --seed 2 2>"$DIR/edge2.log" & e2=$!
sleep 3.5                           # t2's Start is lost (the edge waits 2 s for a subscriber)
storage 2>"$DIR/storage2.log" >"$DIR/storage2.out" & s2=$!
echo "storage restarted during t2"
wait "$e2" || true
sleep 1
kill -TERM "$s2"; wait "$s2" || true
echo "storage's counters at its stop: $(cat "$DIR/storage2.out")"
echo
"$BIN/wakeline-storage" list --dir "$DIR/data"
if [ "${1:-}" = "--train" ]; then
  echo
  "$BIN/wakeline-storage" run --dir "$DIR/data" --listen "$EP" "${Z[@]}" 2>"$DIR/storage3.log" >/dev/null &
  sleep 2
  "$BIN/wakeline-trainer" train --storage lab --connect "$EP" "${Z[@]}" --split random --epochs 1 \
    --max-windows 2000 --out "$DIR/m.wlm" 2>"$DIR/train.log" | sed -n '1,/left out$/p' ||
    { echo "the trainer failed:"; grep -v "^\s*$" "$DIR/train.log" | tail -5; }
fi
