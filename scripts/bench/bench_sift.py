#!/usr/bin/env python3
"""Side-by-side SIFT benchmark: mapdelta-sift (benches/bench_sift) vs OpenCV's SIFT, on the
same grey images, 1 and 2 threads, 1280x720 and 3840x2160.

usage: scripts/bench/bench_sift.py [--reps N] [--bin PATH] [--rust-peer]
  --bin defaults to the `bench_sift` bench target of mapdelta-sift, built here with
  `cargo bench --no-run -p mapdelta-sift --bench bench_sift` (bench = release profile).
  --rust-peer also builds and times the `sift-features` crate (scripts/peers/sift_features_peer,
  target dir $PEER_TARGET_DIR, default /var/cache/mapdelta/target-peer), single thread.

Settings are made comparable: OpenCV contrastThreshold 0.02 (its |DoG| test becomes
0.02/3 on [0,1] pixel values, COLMAP's peak_threshold), edgeThreshold 10, 3 layers, sigma 1.6,
image doubled first (OpenCV's default, COLMAP's first_octave -1), no feature cap. Times are the
median of N runs of extraction only (decode excluded). Peak RSS is each process's maximum.
"""
import json
import os
import pathlib
import subprocess
import sys
import tempfile

from cargo_exe import cargo_exe

FRAME = pathlib.Path(__file__).resolve().parents[3] / "shared/fixtures/chimney/flights/change/frames/0000.jpg"

CV_CODE = r"""
import cv2, json, resource, sys, time
path, threads, reps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
cv2.setNumThreads(threads)
img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
sift = cv2.SIFT_create(nfeatures=0, nOctaveLayers=3, contrastThreshold=0.02, edgeThreshold=10, sigma=1.6)
times, cpu = [], []
for _ in range(reps):
    t, c = time.perf_counter(), time.process_time()
    kp, desc = sift.detectAndCompute(img, None)
    times.append(time.perf_counter() - t)
    cpu.append(time.process_time() - c)
times.sort()
cpu.sort()
print(json.dumps({"impl": "opencv " + cv2.__version__, "width": img.shape[1], "height": img.shape[0],
    "threads": threads, "features": len(kp), "median_s": times[len(times) // 2], "min_s": times[0], "cpu_s": cpu[len(cpu) // 2],
    "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}))
"""


def main() -> None:
    args = sys.argv[1:]
    reps = int(args[args.index("--reps") + 1]) if "--reps" in args else 3
    binary = (args[args.index("--bin") + 1] if "--bin" in args
              else cargo_exe("bench", "mapdelta-sift", "bench_sift"))
    import cv2

    tmp = pathlib.Path(tempfile.mkdtemp(prefix="bench_sift_"))
    grey = cv2.imread(str(FRAME), cv2.IMREAD_GRAYSCALE)
    images = {"1280x720": tmp / "frame_720p.png", "3840x2160": tmp / "frame_4k.png"}
    cv2.imwrite(str(images["1280x720"]), grey)
    cv2.imwrite(str(images["3840x2160"]), cv2.resize(grey, (3840, 2160), interpolation=cv2.INTER_CUBIC))
    rows = []
    for size, path in images.items():
        for threads in (1, 2):
            ours = json.loads(subprocess.check_output(
                [binary, str(path), "--threads", str(threads), "--reps", str(reps)], text=True).strip().splitlines()[-1])
            theirs = json.loads(subprocess.check_output(
                [sys.executable, "-c", CV_CODE, str(path), str(threads), str(reps)], text=True).strip().splitlines()[-1])
            rows.append((size, threads, ours, theirs))
            print(f"{size} threads={threads}: mapdelta-sift [{ours.get('simd', '?')}, digest {ours.get('digest', '?')}] "
                  f"{ours['median_s']:.3f} s ({ours['features']} feat, "
                  f"{ours['peak_rss_mib']:.0f} MiB) | {theirs['impl']} {theirs['median_s']:.3f} s "
                  f"({theirs['features']} feat, {theirs['peak_rss_mib']:.0f} MiB) | time ratio ours/opencv "
                  f"{ours['median_s'] / theirs['median_s']:.2f} (CPU {ours['cpu_s']:.2f} s vs {theirs['cpu_s']:.2f} s, "
                  f"ratio {ours['cpu_s'] / theirs['cpu_s']:.2f})", flush=True)
    print("\n| image | threads | mapdelta-sift wall s | CPU s | features | peak RSS MiB | OpenCV wall s | CPU s | features | peak RSS MiB | wall ratio | CPU ratio |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for size, threads, o, t in rows:
        print(f"| {size} | {threads} | {o['median_s']:.3f} | {o['cpu_s']:.2f} | {o['features']} | {o['peak_rss_mib']:.0f} | "
              f"{t['median_s']:.3f} | {t['cpu_s']:.2f} | {t['features']} | {t['peak_rss_mib']:.0f} | "
              f"{o['median_s'] / t['median_s']:.2f} | {o['cpu_s'] / t['cpu_s']:.2f} |")
    if "--rust-peer" in args:
        rust_peer(images, reps, rows)
    for size in images:
        one = [r for r in rows if r[0] == size and r[1] == 1][0]
        two = [r for r in rows if r[0] == size and r[1] == 2][0]
        print(f"{size}: 2-thread speed-up mapdelta-sift {one[2]['median_s'] / two[2]['median_s']:.2f}x, "
              f"OpenCV {one[3]['median_s'] / two[3]['median_s']:.2f}x")


def rust_peer(images, reps, rows) -> None:
    """--rust-peer: the `sift-features` crate (scripts/peers/sift_features_peer, its own cargo
    workspace, built here in release) on the same images, one thread (it has no thread option),
    next to our and OpenCV's single-thread rows of this run."""
    manifest = pathlib.Path(__file__).resolve().parents[1] / "peers" / "sift_features_peer" / "Cargo.toml"
    peer_target = os.environ.get("PEER_TARGET_DIR", "/var/cache/mapdelta/target-peer")
    subprocess.check_call(["cargo", "build", "--release", "--locked", "--manifest-path", str(manifest)],
                          env={**os.environ, "CARGO_TARGET_DIR": peer_target})
    peer = f"{peer_target}/release/sift-features-peer"
    print("\n| image | mapdelta-sift CPU s | features | sift-features wall s | CPU s | features | peak RSS MiB | "
          "ours / sift-features (CPU) | OpenCV CPU s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for size, path in images.items():
        p = json.loads(subprocess.check_output([peer, str(path), str(reps)], text=True).strip().splitlines()[-1])
        o, t = [(r[2], r[3]) for r in rows if r[0] == size and r[1] == 1][0]
        print(f"| {size} | {o['cpu_s']:.2f} | {o['features']} | {p['median_s']:.3f} | {p['cpu_s']:.2f} | "
              f"{p['features']} | {p['peak_rss_mib']:.0f} | {o['cpu_s'] / p['cpu_s']:.2f} | {t['cpu_s']:.2f} |",
              flush=True)


if __name__ == "__main__":
    main()
