#!/usr/bin/env python3
"""Side-by-side: mapdelta-mav's .tlog reader vs pymavlink on the same file, same machine.

Builds a long tlog by repeating the chimney `change` flight (records unchanged), runs
the `mav_bench` bench target of mapdelta-mav on it and pymavlink's tlog reader
(CRC-checked decode of every message), and prints both throughputs and the ratio.

usage: CARGO_TARGET_DIR=... python3 scripts/bench/mav_bench.py [REPEATS]
"""

import json
import os
import subprocess
import sys
import tempfile
import time

from cargo_exe import cargo_exe

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FIX = os.path.join(ROOT, "..", "shared", "fixtures", "chimney")
FLIGHT = os.path.join(FIX, "flights", "change")


def pymavlink_read(path):
    best = float("inf")
    n = 0
    for _ in range(3):
        t = time.perf_counter()
        log = mavutil.mavlink_connection(path, dialect="common")
        n = 0
        while True:
            m = log.recv_match()
            if m is None:
                break
            if m.get_type() != "BAD_DATA":
                n += 1
        best = min(best, time.perf_counter() - t)
    return n, best


def main():
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 40
    with open(os.path.join(FLIGHT, "flight.tlog"), "rb") as f:
        one = f.read()
    with open(os.path.join(FIX, "geo_origin.json")) as f:
        o = json.load(f)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "long.tlog")
        with open(path, "wb") as f:
            f.write(one * repeats)
        out = subprocess.run(
            [cargo_exe("bench", "mapdelta-mav", "mav_bench"),
             path, os.path.join(FIX, "rig.toml"), os.path.join(FLIGHT, "frames.csv"),
             f"{o['lat_deg']},{o['lon_deg']},{o['h_ellipsoid_m']}"],
            cwd=ROOT, check=True, capture_output=True, text=True)
        ours = json.loads(out.stdout.strip().splitlines()[-1])
        n, secs = pymavlink_read(path)
    result = {
        "file_bytes": len(one) * repeats,
        "messages": ours["messages"],
        "pymavlink_messages": n,
        "mapdelta_read_msgs_per_s": ours["read_msgs_per_s"],
        "mapdelta_ingest_msgs_per_s": ours["ingest_msgs_per_s"],
        "pymavlink_read_msgs_per_s": round(n / secs),
        "read_speedup_vs_pymavlink": round(ours["read_msgs_per_s"] / (n / secs), 1),
        "pair_us_each": ours["pair_us_each"],
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
