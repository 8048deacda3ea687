#!/usr/bin/env python3
"""DBSCAN speed, side by side: mapdelta-dbscan (Rust, release) vs scikit-learn on identical inputs.

For each case the same float32 points go to both; the script times scikit-learn's DBSCAN
(algorithm="auto", n_jobs=1, median of REPS fits) and the Rust bench binary (median of REPS runs
of a warmed-up runner, measured inside the binary), and checks that the labels are identical.

Usage: python3 scripts/bench/bench_dbscan.py [--reps N]
Needs CARGO_TARGET_DIR (default /work/targets/cluster); builds the `dbscan_bench` bench
target (crates/dbscan/benches/) with the bench (= release) profile.
"""
import argparse
import os
import subprocess
import tempfile
import time

from cargo_exe import cargo_exe

import numpy as np
from sklearn.cluster import DBSCAN

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")


def cases(rng):
    # Unmatched-feature-like input: uniform clutter plus a few dense blobs (new objects).
    def frame(n_bg, blobs):
        pts = [rng.uniform([0, 0], [1280, 720], size=(n_bg, 2))]
        pts += [rng.normal(c, s, size=(k, 2)) for c, s, k in blobs]
        p = np.concatenate(pts).astype(np.float32)
        rng.shuffle(p)
        return p
    yield "1k_unmatched", frame(900, [((400, 300), 12, 100)]), 15.0, 5
    yield "5k_unmatched", frame(4500, [((400, 300), 12, 300), ((900, 200), 20, 200)]), 15.0, 5
    yield "10k_features", frame(9000, [((400, 300), 15, 600), ((900, 500), 25, 400)]), 12.0, 5
    yield "50k_dense", frame(48000, [((640, 360), 30, 2000)]), 6.0, 8


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=15)
    args = ap.parse_args()
    target = os.environ.get("CARGO_TARGET_DIR", "/work/targets/cluster")
    env = dict(os.environ, CARGO_TARGET_DIR=target)
    exe = cargo_exe("bench", "mapdelta-dbscan", "dbscan_bench", env=env)
    rng = np.random.default_rng(7)
    print(f"{'case':14} {'n':>6} {'eps':>5} {'min':>4} {'clusters':>8} "
          f"{'sklearn_ms':>10} {'rust_ms':>8} {'speedup':>8} labels")
    with tempfile.TemporaryDirectory() as tmp:
        for name, pts, eps, m in cases(rng):
            pin = os.path.join(tmp, f"{name}.f32")
            lout = os.path.join(tmp, f"{name}.i32")
            pts.astype("<f4").tofile(pin)
            x = pts.astype(np.float64)
            times = []
            for _ in range(args.reps):
                t = time.perf_counter()
                labels = DBSCAN(eps=eps, min_samples=m, n_jobs=1).fit(x).labels_
                times.append(time.perf_counter() - t)
            sk_ms = float(np.median(times)) * 1e3
            out = subprocess.run([exe, pin, str(eps), str(m), str(args.reps), lout],
                                 check=True, capture_output=True, text=True).stdout
            fields = dict(kv.split("=") for kv in out.split())
            rust_ms = float(fields["median_us"]) / 1e3
            rust_labels = np.fromfile(lout, dtype="<i4")
            same = "identical" if np.array_equal(rust_labels, labels) else "DIFFERENT"
            print(f"{name:14} {len(pts):6d} {eps:5.1f} {m:4d} {int(labels.max()) + 1:8d} "
                  f"{sk_ms:10.2f} {rust_ms:8.3f} {sk_ms / rust_ms:7.1f}x {same}")


if __name__ == "__main__":
    main()
