#!/usr/bin/env bash
# Mutation check: five deliberate breakages, each applied alone, the test that must catch it run,
# and the source restored. Prints, per breakage, whether its test failed (it must) and which test
# names failed. Needs a clean checkout of the mutated files (it refuses otherwise).
#   tools/mutation-check.sh            # CARGO_TARGET_DIR reuses a build
set -uo pipefail
cd "$(dirname "$0")/.."

# name | file | old text | new text (\n: a new line) | test command
mutations=(
  "x̂ constant|model/src/model.rs|            x_norm: xs[i],|            x_norm: 0.0 * xs[i],|cargo test -q -p wakeline-trainer --test shipped"
  "MS5837 second-order Ti 11 -> 12|sensors/src/ms5837.rs|                11 * dt * dt / (1i64 << 35),|                12 * dt * dt / (1i64 << 35),|cargo test -q -p wakeline-sensors"
  "storage ignores a write error|services/storage/src/record.rs|    fn fail(&mut self, e: &FileError) {|    fn fail(&mut self, e: &FileError) {\n        if true {\n            let _ = e;\n            return;\n        }|cargo test -q -p wakeline-storage --test bad_input"
  "the live chain fed host time|services/estimator/src/engine.rs|            let step = st.track.update(r.device_s, p, r.wake);|            let step = st.track.update(wakeline_common::unix_ns() as f64 * 1e-9, p, r.wake);|cargo test -q -p wakeline-tests --test estimator"
  "PSO velocity update halved|services/trainer/src/fit/optim.rs|                vel[i][j] = v.clamp(-vmax[j], vmax[j]);|                vel[i][j] = (0.5 * v).clamp(-vmax[j], vmax[j]);|cargo test -q -p wakeline-trainer --test optim"
)

status=0
for m in "${mutations[@]}"; do
  IFS='|' read -r name file old new cmd <<<"$m"
  if ! git diff --quiet -- "$file"; then
    echo "mutation-check: $file has local changes; commit or stash them first" >&2
    exit 2
  fi
  python3 - "$file" "$old" "$new" <<'PY' || { echo "mutation-check: '$old' not found once in $file" >&2; exit 2; }
import sys, pathlib
p, old, new = pathlib.Path(sys.argv[1]), sys.argv[2], sys.argv[3]
s = p.read_text()
if s.count(old) != 1:
    sys.exit(1)
p.write_text(s.replace(old, new.replace("\\n", "\n")))
PY
  log=$(mktemp)
  start=$(date +%s)
  $cmd >"$log" 2>&1
  rc=$?
  git checkout -q -- "$file"
  failed=$(grep -E '^    [a-z_0-9:]+$' "$log" | sed 's/^ *//' | sort -u | tr '\n' ' ')
  if [ $rc -ne 0 ]; then
    echo "CAUGHT  $name ($(( $(date +%s) - start )) s): \`$cmd\` failed: ${failed:-see $log}"
  else
    echo "MISSED  $name: \`$cmd\` passed with the breakage"
    status=1
  fi
done
# Rebuild the restored sources so later commands do not run stale binaries.
cargo build -q --workspace --bins >/dev/null 2>&1 || true
exit $status
