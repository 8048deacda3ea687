#!/usr/bin/env python3
"""Generate DBSCAN test vectors with scikit-learn for crates/dbscan/tests/vectors/.

Each vector is a JSON file {name, eps, min_samples, points: [[x, y], ...], labels, core,
sklearn_version}. Coordinates are float32 values (stored exactly as decimal float64 numbers), so
the Rust side, which takes f32 pixels and computes in f64, sees the same numbers as scikit-learn.
Ties at exactly eps are built from small integers / dyadic fractions whose squared distances are
exact in float64, so every neighbour algorithm of scikit-learn agrees on them; the script checks
that kd_tree, ball_tree and brute give the same labels as the default ("auto") before writing.

Usage: python3 scripts/vectors/dbscan_gen_vectors.py [OUT_DIR]
"""
import json
import os
import sys

import numpy as np
import sklearn
from sklearn.cluster import DBSCAN

OUT = sys.argv[1] if len(sys.argv) > 1 else os.path.join(
    os.path.dirname(__file__), "..", "..", "crates", "dbscan", "tests", "vectors")


def f32(a):
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def vectors():
    rng = np.random.default_rng(20261214)
    # Uniform noise over a 1280x720 frame.
    yield "uniform_frame", f32(rng.uniform([0, 0], [1280, 720], size=(2000, 2))), 12.0, 4
    # Gaussian blobs (change-object-like clusters) plus uniform background.
    blobs = [rng.normal(c, s, size=(k, 2)) for c, s, k in
             [((300, 200), 15, 300), ((900, 500), 25, 400), ((640, 360), 6, 120), ((1000, 100), 40, 200)]]
    bg = rng.uniform([0, 0], [1280, 720], size=(1500, 2))
    pts = np.concatenate(blobs + [bg])
    rng.shuffle(pts)
    yield "blobs_and_background", f32(pts), 15.0, 5
    # Dense frame (many features, small eps) to exercise the grid at scale.
    yield "dense_10k", f32(rng.uniform([0, 0], [1280, 720], size=(10000, 2))), 8.0, 6
    # Integer lattice with spacing == eps: every neighbour is a tie at exactly eps.
    xs, ys = np.meshgrid(np.arange(0, 40, 2.0), np.arange(0, 30, 2.0))
    lattice = np.stack([xs.ravel(), ys.ravel()], axis=1)
    lattice = lattice[rng.permutation(len(lattice))]
    for m in (3, 5, 6):
        yield f"lattice_ties_min{m}", f32(lattice), 2.0, m
    # 3-4-5 triangles: distance exactly 5, eps 5 (in) ...
    tri = []
    for k in range(60):
        bx, by = float(rng.integers(0, 200)) * 8, float(rng.integers(0, 100)) * 8
        tri += [(bx, by), (bx + 3, by + 4), (bx + 6, by + 8), (bx - 4, by + 3)]
    tri = np.array(tri)
    yield "pythagorean_ties_eps5", f32(tri), 5.0, 3
    # ... and dyadic fractions: 0.75^2 + 1^2 = 1.5625 = 1.25^2 exactly.
    dy = []
    for k in range(200):
        bx, by = float(rng.integers(0, 400)) * 4, float(rng.integers(0, 200)) * 4
        dy += [(bx, by), (bx + 0.75, by + 1.0), (bx + 1.5, by + 2.0), (bx + 1.25, by)]
    yield "dyadic_ties_eps1.25", f32(np.array(dy)), 1.25, 3
    # Border points shared by two clusters (chains of cores, a bridge point that is not core).
    chain = []
    for k in range(40):
        bx, by = float(k % 8) * 100, float(k // 8) * 100
        chain += [(bx + i, by) for i in range(0, 5)]          # left core chain
        chain += [(bx + 10 + i, by) for i in range(0, 5)]     # right core chain
        chain += [(bx + 7, by)]                               # bridge: within 3 of both chains
    chain = np.array(chain)
    chain = chain[rng.permutation(len(chain))]
    yield "shared_borders", f32(chain), 3.0, 4
    # Duplicated points (distance 0) and min_samples 1 (every point core).
    dup = rng.integers(0, 50, size=(300, 2)).astype(np.float64)
    dup = np.concatenate([dup, dup[:100]])
    yield "duplicates_min1", f32(dup), 1.0, 1
    yield "duplicates_min3", f32(dup), 1.0, 3
    # Sub-pixel random clusters with ties broken by float32 rounding.
    sub = rng.normal(0, 0.7, size=(600, 2)) + rng.integers(0, 20, size=(600, 1)) * 5
    yield "subpixel", f32(sub), 0.5, 4
    # Large min_samples: everything is noise or a single huge cluster.
    yield "all_noise", f32(rng.uniform(0, 1000, size=(500, 2))), 5.0, 50
    yield "single_point", f32([[3.5, 7.25]]), 1.0, 1
    yield "empty", np.zeros((0, 2)), 1.0, 2


def run(pts, eps, m, algorithm):
    if len(pts) == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=bool)
    db = DBSCAN(eps=eps, min_samples=m, algorithm=algorithm).fit(pts)
    core = np.zeros(len(pts), dtype=bool)
    core[db.core_sample_indices_] = True
    return db.labels_, core


def main():
    os.makedirs(OUT, exist_ok=True)
    for name, pts, eps, m in vectors():
        labels, core = run(pts, eps, m, "auto")
        for alg in ("kd_tree", "ball_tree", "brute"):
            l2, c2 = run(pts, eps, m, alg)
            assert (l2 == labels).all() and (c2 == core).all(), (name, alg)
        doc = {
            "name": name,
            "eps": eps,
            "min_samples": m,
            "sklearn_version": sklearn.__version__,
            "points": [[float(x), float(y)] for x, y in pts],
            "labels": [int(v) for v in labels],
            "core": [bool(v) for v in core],
        }
        path = os.path.join(OUT, f"{name}.json")
        with open(path, "w") as f:
            json.dump(doc, f, separators=(",", ":"))
        n_clusters = int(labels.max()) + 1 if len(labels) else 0
        print(f"{name}: n={len(pts)} eps={eps} min_samples={m} clusters={n_clusters} "
              f"noise={int((labels == -1).sum())} core={int(core.sum())}")


if __name__ == "__main__":
    main()
