#!/usr/bin/env bash
# Cross-build the mapdelta binaries: cross/build.sh TARGET [PROFILE]
set -euo pipefail
target=${1:?usage: cross/build.sh TARGET [PROFILE]}
profile=${2:-release}
cd "$(dirname "$0")/.."
cargo build --locked --workspace --profile "$profile" --target "$target"
dir=${CARGO_TARGET_DIR:-target}/$target/$profile
[ "$profile" = dev ] && dir=${CARGO_TARGET_DIR:-target}/$target/debug
ls -l "$dir/mapdelta"
