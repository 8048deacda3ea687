#!/usr/bin/env bash
# Smoke-run a (cross-built) mapdelta binary under qemu-user: the main job (`mapdelta demo`:
# build, verify and inspect the bundled map, then simulate a flight over it).
# Usage: smoke.sh BIN TARGET OUTDIR
set -euo pipefail
bin=$1; target=$2; out=$3
case "$target" in
  aarch64-*) run=(qemu-aarch64 -cpu cortex-a72 -L /usr/aarch64-linux-gnu) ;;
  armv7-*) run=(qemu-arm -cpu cortex-a15 -L /usr/arm-linux-gnueabihf) ;;
  *) run=() ;;
esac
"${run[@]}" "$bin" --version
"${run[@]}" "$bin" demo --out "$out" --frames 3 | tee "$out/demo.log"
grep -q '^precision=' "$out/demo.log"
