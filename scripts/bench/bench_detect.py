#!/usr/bin/env python3
"""Directed search (mapdelta-detect) vs OpenCV FLANN on identical inputs, side by side.

Usage: scripts/bench/bench_detect.py [--out DIR] [--reps N] [--skip-rust]

1. Runs the Rust bench binary (`cargo bench -p mapdelta-detect --bench detect_bench`), which
   builds the scenarios, times the per-frame chain single-threaded and writes, per scenario,
   the map descriptors, frame descriptors, ground truth and the directed-search matches.
2. On the same descriptors, runs cv2.FlannBasedMatcher with COLMAP 3.8's settings (KD-tree,
   4 trees, 128 checks, k = 2) over ALL map descriptors, single-threaded, with the same ratio
   test (0.8) and absolute limit (squared distance <= 358^2) as the directed search.
3. Prints a table: time and precision/recall of matches for both.

Precision = correct / (matches of features that have a true map point or are "new");
a match of a new feature (truth -1) counts as wrong. Features with unknown truth (chimney:
keypoints COLMAP never triangulated) are left out of both numbers.
"""

import argparse
import json
import os
import subprocess
import sys
import time

import cv2
import numpy as np

RATIO = 0.8
MAX_DISTANCE_SQ = 358 * 358


def run_rust(out, reps):
    env = dict(os.environ)
    env.setdefault("CARGO_TARGET_DIR", "/var/cache/mapdelta/target-detect")
    cmd = ["cargo", "bench", "-p", "mapdelta-detect", "--bench", "detect_bench", "--", out, str(reps)]
    print("+", " ".join(cmd), file=sys.stderr)
    subprocess.run(cmd, check=True, env=env, cwd=os.path.join(os.path.dirname(__file__), "..", ".."))


def load(out, name):
    m = np.fromfile(os.path.join(out, f"{name}_map.u8"), dtype=np.uint8).reshape(-1, 128)
    f = np.fromfile(os.path.join(out, f"{name}_feat.u8"), dtype=np.uint8).reshape(-1, 128)
    t = np.fromfile(os.path.join(out, f"{name}_truth.i32"), dtype="<i4")
    d = np.fromfile(os.path.join(out, f"{name}_directed.i32"), dtype="<i4")
    d1 = np.fromfile(os.path.join(out, f"{name}_directed_first.i32"), dtype="<i4")
    return m, f, t, d, d1


def flann(map_desc, feat_desc, reps):
    """Returns (timings dict in ms, matched map index per feature or -1)."""
    cv2.setNumThreads(1)
    md = map_desc.astype(np.float32)
    fd = feat_desc.astype(np.float32)
    build, query, build_cpu, query_cpu = [], [], [], []
    result = None
    for _ in range(reps):
        c0, t0 = time.thread_time(), time.perf_counter()
        matcher = cv2.FlannBasedMatcher(dict(algorithm=1, trees=4), dict(checks=128))
        matcher.add([md])
        matcher.train()
        c1, t1 = time.thread_time(), time.perf_counter()
        knn = matcher.knnMatch(fd, k=2)
        c2, t2 = time.thread_time(), time.perf_counter()
        build.append((t1 - t0) * 1e3)
        query.append((t2 - t1) * 1e3)
        build_cpu.append((c1 - c0) * 1e3)
        query_cpu.append((c2 - c1) * 1e3)
        out = np.full(len(fd), -1, dtype=np.int64)
        for i, ms in enumerate(knn):
            if not ms:
                continue
            best = ms[0]
            d1 = best.distance ** 2
            if d1 > MAX_DISTANCE_SQ:
                continue
            if len(ms) > 1 and not (d1 < RATIO * RATIO * ms[1].distance ** 2):
                continue
            out[i] = best.trainIdx
        # A map point matches at most one feature (same rule as the directed search).
        owner = {}
        for i in np.flatnonzero(out >= 0):
            j = out[i]
            d = float(np.sum((md[j] - fd[i]) ** 2))
            if j not in owner or d < owner[j][0]:
                owner[j] = (d, i)
        final = np.full(len(fd), -1, dtype=np.int64)
        for j, (_, i) in owner.items():
            final[i] = j
        result = final
    med = lambda v: float(np.median(v))
    return dict(build=med(build), query=med(query), build_cpu=med(build_cpu), query_cpu=med(query_cpu)), result


def score(matched, truth, known):
    """precision, recall over features with known truth."""
    m = (matched >= 0) & known
    correct = int(np.sum(m & (matched == truth)))
    n_match = int(np.sum(m))
    n_true = int(np.sum(known & (truth >= 0)))
    prec = correct / n_match if n_match else float("nan")
    rec = correct / n_true if n_true else float("nan")
    return prec, rec, n_match, correct


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="/tmp/bench_detect")
    ap.add_argument("--reps", type=int, default=21)
    ap.add_argument("--flann-reps", type=int, default=3)
    ap.add_argument("--skip-rust", action="store_true")
    a = ap.parse_args()
    if not a.skip_rust:
        run_rust(a.out, a.reps)
    res = json.load(open(os.path.join(a.out, "results.json")))
    print(f"kernels (ns per 128-byte squared L2): {json.dumps(res['kernel'])}")
    rows = []
    for s in res["scenarios"]:
        name = s["name"]
        m, f, t, d, d1 = load(a.out, name)
        # chimney: untriangulated keypoints have unknown truth; synthetic: all known.
        known = np.ones(len(t), bool) if name.startswith("synthetic") else (t >= 0)
        fl, fm = flann(m, f, a.flann_reps)
        st = s["stage_us"]
        cs = s["chain_stages_us"]
        p_d, r_d, n_d, _ = score(d, t, known)
        p_d1, r_d1, n_d1, _ = score(d1, t, known)
        p_f, r_f, n_f, _ = score(fm, t, known)
        one = (st["projection"]["cpu"] + st["matching"]["cpu"]) / 1e3
        chain_core = (cs["projection"]["cpu"] + cs["first_match_subset"]["cpu"] + cs["reprojection"]["cpu"]
                      + cs["second_match"]["cpu"]) / 1e3
        chain_all = chain_core + (cs["refinement"]["cpu"] + cs["regions"]["cpu"]) / 1e3
        rows.append((name, s, one, chain_core, chain_all, fl, (p_d1, r_d1), (p_d, r_d), (p_f, r_f)))
        print(f"\n== {name}: {s['map_points']} map points, {s['features']} features, "
              f"{s['projected']} projected, mean first-pass radius {s['mean_radius_px_first']:.1f} px")
        print(f"  single pass, all features (CPU): projection {st['projection']['cpu'] / 1e3:.2f} ms + match "
              f"{st['matching']['cpu'] / 1e3:.2f} ms ({s['distances_first']} distances); "
              f"precision {p_d1:.4f} recall {r_d1:.4f} ({n_d1} matches)")
        print("  chain stages (CPU ms): " + ", ".join(f"{k} {v['cpu'] / 1e3:.2f}" for k, v in cs.items())
              + f"; projection+matching {chain_core:.2f}, + refinement + regions {chain_all:.2f}; "
              f"detect_frame CPU {st['chain']['cpu'] / 1e3:.2f} (wall {st['chain']['wall'] / 1e3:.2f})")
        if "second_match_reference" in cs:
            print(f"  straightforward matcher (same results, checked): first pass "
                  f"{cs['first_match_subset_reference']['cpu'] / 1e3:.2f} ms, second pass "
                  f"{cs['second_match_reference']['cpu'] / 1e3:.2f} ms (CPU)")
        print(f"  chain result: precision {p_d:.4f} recall {r_d:.4f} ({n_d} matches); pose error "
              f"{[round(x, 4) for x in s['pose_error_reported']]} -> {[round(x, 4) for x in s['pose_error_final']]} "
              f"(m, deg; {s['refine_outcome']})")
        print(f"  FLANN (KD-tree 4 trees, 128 checks, k=2, 1 thread, CPU): build {fl['build_cpu']:.1f} ms + "
              f"query {fl['query_cpu']:.1f} ms (wall {fl['build']:.1f} + {fl['query']:.1f}); "
              f"precision {p_f:.4f} recall {r_f:.4f} ({n_f} matches)")
    print("\n| scenario | directed single pass: proj + match CPU ms | prec / rec | chain proj + match CPU ms (+ refine + regions) | chain prec / rec | FLANN query CPU ms (+ build) | FLANN prec / rec | query speed-up |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, s, one, core, allc, fl, first, chain, flp in rows:
        print(f"| {name} | {one:.2f} | {first[0]:.3f} / {first[1]:.3f} | {core:.2f} ({allc:.2f}) | "
              f"{chain[0]:.3f} / {chain[1]:.3f} | {fl['query_cpu']:.1f} (+{fl['build_cpu']:.1f}) | "
              f"{flp[0]:.3f} / {flp[1]:.3f} | {fl['query_cpu'] / core:.0f}x |")

if __name__ == "__main__":
    main()
