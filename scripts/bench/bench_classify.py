#!/usr/bin/env python3
"""tract (mapdelta-classify) vs onnxruntime, side by side, interleaved rounds.

Usage: python3 scripts/bench/bench_classify.py [--rounds 3] [--runs 50] [--warmup 10] [VARIANT ...]

Builds the `bench_classify` bench target (crates/classify/benches/, bench = release profile)
unless BENCH_CLASSIFY_BIN names a built one. The Rust side stays loaded in one process; each round runs
`warmup` + `runs` inferences of one variant there, then the matching onnxruntime configuration
here (1 intra-op thread unless the variant is multithreaded), alternating. Reported: per variant
the median over rounds of the per-round median wall time, the same for the on-CPU time of the
calling thread (CLOCK_THREAD_CPUTIME_ID in Rust, time.thread_time() here), and tract / ORT.
"""
import argparse
import json
import os
import pathlib
import platform
import statistics
import subprocess
import time

from cargo_exe import cargo_exe

import numpy as np
import onnxruntime as ort
from PIL import Image

ROOT = pathlib.Path(__file__).resolve().parents[2]
FIX = ROOT / "tests" / "fixtures" / "classify"
MODEL = ROOT / "models" / "mobilenet_v2_imagenet1k_v1.onnx"
INT8 = ROOT.parent / "shared" / "models" / "mobilenet_v2" / "mobilenet_v2_imagenet1k_v1_int8.onnx"
MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)

# variant -> (onnxruntime model, threads, images)
ONE = ["chelsea_ref224.png"]
FOUR = ["chelsea_ref224.png", "coffee_ref224.png", "chelsea_crop_ref224.png", "coffee_crop_ref224.png"]
VARIANTS = {
    "fixed1": (MODEL, 1, ONE, False),
    "fixed1raw": (MODEL, 1, ONE, False),
    "symbolic1": (MODEL, 1, ONE, False),
    "fixed1x4": (MODEL, 1, FOUR, True),   # ORT: 4 single-image runs
    "batch4": (MODEL, 1, FOUR, False),    # ORT: one batch of 4
    "mt2_1": (MODEL, 2, ONE, False),
    "mt2_batch4": (MODEL, 2, FOUR, False),
    "int8_1": (INT8, 1, ONE, False),
    "nnef1": (MODEL, 1, ONE, False),
    "nhwc1": (MODEL, 1, ONE, False),
    "f16_1": (MODEL, 1, ONE, False),
}


def tensor(names):
    xs = []
    for n in names:
        x = np.asarray(Image.open(FIX / n).convert("RGB"), dtype=np.float32) / 255.0
        xs.append(((x - MEAN) / STD).transpose(2, 0, 1))
    return np.ascontiguousarray(np.stack(xs))


def ort_round(sess, x, singles, warmup, runs):
    def once():
        if singles:
            for i in range(x.shape[0]):
                sess.run(["logits"], {"input": x[i:i + 1]})
        else:
            sess.run(["logits"], {"input": x})
    for _ in range(warmup):
        once()
    wall, cpu = [], []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.thread_time()
        once()
        cpu.append((time.thread_time() - c0) * 1e3)
        wall.append((time.perf_counter() - t0) * 1e3)
    return wall, cpu


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("variants", nargs="*")
    args = ap.parse_args()
    names = args.variants or list(VARIANTS)
    binary = os.environ.get("BENCH_CLASSIFY_BIN") or cargo_exe(
        "bench", "mapdelta-classify", "bench_classify")
    proc = subprocess.Popen([binary, "serve", *names], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True, bufsize=1)
    ready = json.loads(proc.stdout.readline())
    sessions = {}
    for name in names:
        model, threads, images, singles = VARIANTS[name]
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        t0 = time.perf_counter()
        sess = ort.InferenceSession(str(model), so, providers=["CPUExecutionProvider"])
        sessions[name] = (sess, tensor(images), singles, (time.perf_counter() - t0) * 1e3)
    per = {n: {"tract_wall": [], "tract_cpu": [], "ort_wall": [], "ort_cpu": []} for n in names}
    for _ in range(args.rounds):
        for name in names:
            if "error" in ready["ready"].get(name, {}):
                continue
            proc.stdin.write(f"round {name} {args.warmup} {args.runs}\n")
            res = json.loads(proc.stdout.readline())
            per[name]["tract_wall"].append(statistics.median(res["wall_ms"]))
            per[name]["tract_cpu"].append(statistics.median(res["cpu_ms"]))
            sess, x, singles, _ = sessions[name]
            wall, cpu = ort_round(sess, x, singles, args.warmup, args.runs)
            per[name]["ort_wall"].append(statistics.median(wall))
            per[name]["ort_cpu"].append(statistics.median(cpu))
    proc.stdin.write("quit\n")
    proc.wait()
    print(f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {platform.processor() or platform.machine()}, "
          f"load average {os.getloadavg()[0]:.1f}, onnxruntime {ort.__version__}, "
          f"{args.rounds} rounds x ({args.warmup} warm-up + {args.runs} timed)")
    print(f"# tract load+optimise (fixed1, 5 loads, ms): {[round(v, 1) for v in ready['load_fixed1_ms_sorted']]}")
    print("| variant | tract wall ms | ORT wall ms | wall ratio | tract CPU ms | ORT CPU ms | CPU ratio | tract load ms | ORT load ms |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in names:
        info = ready["ready"].get(name, {})
        if "error" in info:
            print(f"| {name} | failed: {info['error']} | | | | | | | |")
            continue
        p = {k: statistics.median(v) for k, v in per[name].items()}
        print(f"| {name} | {p['tract_wall']:.2f} | {p['ort_wall']:.2f} | {p['tract_wall'] / p['ort_wall']:.2f}x | "
              f"{p['tract_cpu']:.2f} | {p['ort_cpu']:.2f} | {p['tract_cpu'] / p['ort_cpu']:.2f}x | "
              f"{info['load_ms']:.0f} | {sessions[name][3]:.0f} |")
    for name in names:
        ops = ready["ready"].get(name, {}).get("ops")
        if ops:
            print(f"# {name} ops: {json.dumps(ops)}")


if __name__ == "__main__":
    main()
