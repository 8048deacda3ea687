#!/usr/bin/env python3
"""Side-by-side load timings: mapdelta-colmap (Rust, release) vs a plain Python/numpy peer.

Both load the same chimney model as TXT and as BIN, and gather the descriptors of every 3D
point's track from database.db (each image blob read once). Prints a markdown table for
docs/benchmarks.md. The Python peer is the struct reader of gen_colmap_small_fixture.py, a
straightforward split()/float() TXT reader, and sqlite3 + numpy fancy indexing.

Usage: python3 scripts/bench/gen_colmap_bench.py [--map ../shared/fixtures/chimney/map] [--repeats 5]
       (builds and runs the `colmap_load_timing` bench target of mapdelta-colmap;
        set CARGO_TARGET_DIR as usual)
"""
import argparse
import json
import os
import sqlite3
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "vectors"))
from gen_colmap_small_fixture import read_model  # noqa: E402
from cargo_exe import cargo_exe  # noqa: E402


def read_text(d):
    cams, imgs, pts = {}, {}, {}
    with open(os.path.join(d, "cameras.txt")) as f:
        for line in f:
            if line.strip() and not line.startswith("#"):
                e = line.split()
                cams[int(e[0])] = (e[1], int(e[2]), int(e[3]), [float(x) for x in e[4:]])
    with open(os.path.join(d, "images.txt")) as f:
        lines = iter(f)
        for line in lines:
            if not line.strip() or line.startswith("#"):
                continue
            e = line.split()
            p = next(lines).split()
            imgs[int(e[0])] = ([float(x) for x in e[1:8]], int(e[8]), e[9],
                               [(float(p[i]), float(p[i + 1]), int(p[i + 2])) for i in range(0, len(p), 3)])
    with open(os.path.join(d, "points3D.txt")) as f:
        for line in f:
            if line.strip() and not line.startswith("#"):
                e = line.split()
                pts[int(e[0])] = ([float(x) for x in e[1:4]], [int(x) for x in e[4:7]], float(e[7]),
                                  [(int(e[i]), int(e[i + 1])) for i in range(8, len(e), 2)])
    return cams, imgs, pts


def track_descriptors(db_path, points):
    by_image = {}
    slot = 0
    for pid in sorted(points):
        for image_id, idx in points[pid][3]:
            by_image.setdefault(image_id, ([], []))
            by_image[image_id][0].append(slot)
            by_image[image_id][1].append(idx)
            slot += 1
    out = np.zeros((slot, 128), dtype=np.uint8)
    con = sqlite3.connect("file:" + db_path + "?immutable=1", uri=True)
    for image_id, (slots, idxs) in by_image.items():
        rows, cols, data = con.execute("SELECT rows, cols, data FROM descriptors WHERE image_id = ?", (image_id,)).fetchone()
        d = np.frombuffer(data, dtype=np.uint8).reshape(rows, cols)
        out[np.array(slots)] = d[np.array(idxs)]
    con.close()
    return out


def best(repeats, f):
    t = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        v = f()
        t = min(t, time.perf_counter() - t0)
    return t, v


def main():
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    ap = argparse.ArgumentParser()
    ap.add_argument("--map", default=os.path.join(root, "..", "shared", "fixtures", "chimney", "map"))
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    m = os.path.abspath(args.map)

    out = subprocess.run(
        [cargo_exe("bench", "mapdelta-colmap", "colmap_load_timing"), m, str(args.repeats)],
        cwd=root, check=True, capture_output=True, text=True).stdout
    rust = {r["step"]: r for r in map(json.loads, out.splitlines())}

    t_txt, (_, _, pts_txt) = best(args.repeats, lambda: read_text(os.path.join(m, "sparse_txt")))
    t_bin, (_, _, pts_bin) = best(args.repeats, lambda: read_model(os.path.join(m, "sparse")))
    t_db, desc = best(args.repeats, lambda: track_descriptors(os.path.join(m, "database.db"), pts_bin))
    assert len(pts_txt) == len(pts_bin) == rust["read_text_model"]["items"] == rust["read_binary_model"]["items"]
    assert len(desc) == rust["track_descriptors"]["items"]

    print("| step | mapdelta-colmap (Rust, release) | Python peer | ratio Python / Rust |")
    print("| --- | --- | --- | --- |")
    for step, py in [("read_text_model", t_txt), ("read_binary_model", t_bin), ("track_descriptors", t_db)]:
        r = rust[step]["best_s"]
        print(f"| {step} ({rust[step]['items']} items) | {r * 1e3:.1f} ms | {py * 1e3:.1f} ms | {py / r:.1f}x |")


if __name__ == "__main__":
    main()
