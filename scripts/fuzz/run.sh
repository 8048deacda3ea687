#!/usr/bin/env bash
# Runs every fuzz harness (fuzz/fuzz_targets) for SECONDS from its seed corpus, one after the
# other, and prints a markdown table: executions, speed, coverage, crashes, hangs.
# Usage: scripts/fuzz/run.sh SECONDS [OUT_DIR] [TARGET...]
# Needs cargo-afl (`cargo install --locked cargo-afl`); builds the harnesses first.
# Crashes and hangs are kept in OUT_DIR/<target>/default/{crashes,hangs}; exits 1 if any.
set -euo pipefail
cd "$(dirname "$0")/../.."
secs=${1:?usage: scripts/fuzz/run.sh SECONDS [OUT_DIR] [TARGET...]}
out=${2:-/tmp/mapdelta-fuzz}
shift $(( $# >= 2 ? 2 : 1 ))
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-/var/cache/mapdelta/target}"
(cd fuzz && CARGO_TARGET_DIR="$CARGO_TARGET_DIR/fuzz" cargo afl build --release --locked >&2)
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
  for d in fuzz/corpus/*/; do targets+=("$(basename "$d")"); done
fi
mkdir -p "$out"
failed=0
echo "| target | executions | per second | edges covered | crashes | hangs |"
echo "| --- | --- | --- | --- | --- | --- |"
for t in "${targets[@]}"; do
  rm -rf "${out:?}/$t"
  AFL_NO_UI=1 AFL_SKIP_CPUFREQ=1 AFL_I_DONT_CARE_ABOUT_MISSING_CRASHES=1 AFL_NO_AFFINITY=1 \
    cargo afl fuzz -V "$secs" -i "fuzz/corpus/$t" -o "$out/$t" \
    "$CARGO_TARGET_DIR/fuzz/release/$t" >"$out/$t.log" 2>&1 || {
      echo "| $t | afl-fuzz failed: see $out/$t.log | | | | |"; failed=1; continue; }
  stats="$out/$t/default/fuzzer_stats"
  get() { awk -F: -v k="$1" '$1 ~ "^"k" *$" {gsub(/ /,"",$2); print $2}' "$stats"; }
  crashes=$(find "$out/$t/default/crashes" -type f ! -name README.txt | wc -l)
  hangs=$(find "$out/$t/default/hangs" -type f | wc -l)
  echo "| $t | $(get execs_done) | $(get execs_per_sec) | $(get bitmap_cvg) | $crashes | $hangs |"
  if [ "$crashes" -gt 0 ] || [ "$hangs" -gt 0 ]; then failed=1; fi
done
exit $failed
