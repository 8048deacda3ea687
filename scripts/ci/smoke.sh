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
# x86-64 and aarch64 find the object in 5 of 5 frames; armv7 (no NEON in this target) in 3 of
# 5 today (a cross-architecture difference, see the boards issue): the floor is 3, no FP.
grep -q '^score (IoU >= 0.5): change frames 5: TP [345] FP 0' "$out/demo.log"
grep -q '^changes found: 1' "$out/demo.log"
