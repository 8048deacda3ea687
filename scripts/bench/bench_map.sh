#!/usr/bin/env bash
# Map benchmarks (docs/benchmarks.md, "## Map"): criterion bench (chimney build vs TXT parse,
# open of 50k/1M/10M-point maps, checksum pass, frustum query) and peak RSS of open + one query
# (mmap vs reading the file into memory), each RSS figure in a fresh process.
# Synthetic maps go to $MAPDELTA_BENCH_DIR (default /tmp/mapdelta-bench; 10M points = 1.8 GB).
set -euo pipefail
cd "$(dirname "$0")/../.."
: "${CARGO_TARGET_DIR:=/work/targets/map}"
export CARGO_TARGET_DIR
DIR="${MAPDELTA_BENCH_DIR:-/tmp/mapdelta-bench}"
SIZES="${MAPDELTA_BENCH_SIZES:-50000,1000000,10000000}"
export MAPDELTA_BENCH_DIR="$DIR" MAPDELTA_BENCH_SIZES="$SIZES"
mkdir -p "$DIR"
GEN=$(python3 scripts/bench/cargo_exe.py bin mapdelta-tools gen_synthetic_map)
RSS=$(python3 scripts/bench/cargo_exe.py bench mapdelta-map map_rss)
for n in ${SIZES//,/ }; do
  [ -f "$DIR/synth_$n.mdm" ] || "$GEN" "$n" "$DIR/synth_$n.mdm"
done
cargo bench -p mapdelta-map --bench map
for n in ${SIZES//,/ }; do
  "$RSS" "$DIR/synth_$n.mdm" mmap
done
last="${SIZES##*,}"
"$RSS" "$DIR/synth_$last.mdm" read
