#!/usr/bin/env python3
"""Alternating A/B runs of two or more `detect_bench` binaries (synthetic50k only).

Usage: scripts/bench/ab_detect.py [--all] ROUNDS BIN [BIN ...]

Each round runs every binary once (`BIN OUTDIR 7 synthetic`: 7 repetitions per stage, median
thread-CPU time), in a fresh random order each round, so that a change in machine load hits all
of them alike. Prints,
per chain stage, the median over the rounds and (in brackets) the best round, milliseconds;
the sum of the stages without refinement; and the whole chain as one call (refinement
included): `FrameDetector::detect` with its scratch space kept from call to call, as the service
runs it, and `detect_frame` (fresh scratch space each call; binaries that measure it).
With `--all`, the chimney leave-one-out scenarios too, one table per scenario.

Build a binary of another revision with, e.g.:
  git worktree add /tmp/old <rev> && (cd /tmp/old && CARGO_TARGET_DIR=/var/cache/mapdelta/target-detect \\
    cargo bench -p mapdelta-detect --bench detect_bench --no-run)
and copy the `Executable` it prints before building the next one (same target dir, same name).
"""

import json
import os
import random
import statistics
import subprocess
import sys
import tempfile

STAGES = [
    "projection",
    "first_match_subset",
    "reprojection",
    "second_match",
    "regions",
    "refinement",
    "first_match_subset_reference",
    "second_match_reference",
]


def main():
    args = sys.argv[1:]
    every = "--all" in args
    args = [a for a in args if a != "--all"]
    if len(args) < 2:
        sys.exit(__doc__)
    rounds = int(args[0])
    bins = args[1:]
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        rng = random.Random(1)
        for _ in range(rounds):
            order = list(enumerate(bins))
            rng.shuffle(order)
            for k, b in order:
                out = os.path.join(tmp, str(k))
                os.makedirs(out, exist_ok=True)
                cmd = [b, out, "7"] + ([] if every else ["synthetic"])
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                with open(os.path.join(out, "results.json")) as f:
                    scenarios = json.load(f)["scenarios"]
                for sc in scenarios:
                    per = res.setdefault(sc["name"], {}).setdefault(b, {})
                    for name, v in sc["chain_stages_us"].items():
                        per.setdefault(name, []).append(v["cpu"] / 1e3)
                    per.setdefault("detect_frame (whole chain)", []).append(
                        sc["stage_us"]["chain"]["cpu"] / 1e3
                    )
                    fresh = sc["stage_us"].get("chain_fresh")
                    if fresh:
                        per.setdefault("  with fresh scratch space", []).append(
                            fresh["cpu"] / 1e3
                        )
    keys = ["projection", "first_match_subset", "reprojection", "second_match", "regions"]
    for scenario, per in res.items():
        print(f"== {scenario}")
        print("stage".ljust(30), *[os.path.basename(b)[:18].rjust(20) for b in bins])
        for name in STAGES + [
            "sum (proj+match+regions)",
            "detect_frame (whole chain)",
            "  with fresh scratch space",
        ]:
            cells = []
            for b in bins:
                if name.startswith("sum"):
                    v = [sum(x) for x in zip(*[per[b][k] for k in keys])]
                elif name in per[b]:
                    v = per[b][name]
                else:
                    cells.append("-".rjust(20))
                    continue
                cells.append(f"{statistics.median(v):7.2f} ({min(v):6.2f})".rjust(20))
            print(name.ljust(30), *cells)


if __name__ == "__main__":
    main()
