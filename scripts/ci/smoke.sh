#!/usr/bin/env bash
# Smoke-run a (cross-built) mapdelta binary under qemu-user: the main job (`mapdelta demo`:
# build, verify and inspect the bundled map, then replay the bundled recorded flight through
# the real pipeline and score it).
# Usage: smoke.sh BIN TARGET OUTDIR
set -euo pipefail
bin=$1; target=$2; out=$3
case "$target" in
  aarch64-*) run=(qemu-aarch64 -cpu cortex-a72 -L /usr/aarch64-linux-gnu) ;;
  armv7-*) run=(qemu-arm -cpu cortex-a15 -L /usr/arm-linux-gnueabihf) ;;
  *) run=() ;;
esac
"${run[@]}" "$bin" --version
"${run[@]}" "$bin" demo --out "$out" | tee "$out/demo.log"
grep -q '^score (IoU >= 0.5): change frames 5: TP [45] FP 0' "$out/demo.log"
grep -q '^changes found: 1' "$out/demo.log"
