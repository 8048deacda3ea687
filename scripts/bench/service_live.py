#!/usr/bin/env python3
"""Measure `mapdelta run` on a recorded flight played live (scripts/peers/mav_tlog_player.py):
start-to-READY, per-frame latency (frame file renamed into the camera folder -> its outcome
line in the JSON-lines output, which is written right after the journal append), and peak RSS
(VmHWM) of the service.

usage: service_live.py MAPDELTA_BIN SITE_DIR FLIGHT_NAME [WORKDIR]
  e.g. service_live.py target/ci/mapdelta ../shared/fixtures/chimney change
The map is built into WORKDIR with `mapdelta map build`.
"""

import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))


def main():
    binary, site, flight_name = sys.argv[1:4]
    work = sys.argv[4] if len(sys.argv) > 4 else tempfile.mkdtemp(prefix="mapdelta-live-")
    os.makedirs(work, exist_ok=True)
    flight = os.path.join(site, "flights", flight_name)
    with open(os.path.join(site, "geo_origin.json")) as f:
        o = json.load(f)
    mdm = os.path.join(work, "site.mdm")
    subprocess.run([binary, "map", "build", "--colmap", os.path.join(site, "map/sparse"),
                    "--database", os.path.join(site, "map/database.db"),
                    "--origin", "%r,%r,%r" % (o["lat_deg"], o["lon_deg"], o["h_ellipsoid_m"]),
                    "--out", mdm], check=True, capture_output=True)
    camera = os.path.join(work, "camera")
    os.makedirs(camera, exist_ok=True)
    jsonl = os.path.join(work, "run.jsonl")
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    env = dict(os.environ,
               MAPDELTA_SERVICE__MAP=mdm,
               MAPDELTA_SERVICE__RIG=os.path.join(site, "rig.toml"),
               MAPDELTA_SERVICE__STATE_DIR=os.path.join(work, "state"),
               MAPDELTA_CAMERA__SOURCE="dir:" + camera,
               MAPDELTA_MAVLINK__URL="udpin:127.0.0.1:%d" % port,
               MAPDELTA_OUTPUT__JSONL=jsonl,
               RUST_LOG="info")
    log_path = os.path.join(work, "service.log")
    t_start = time.monotonic()
    with open(log_path, "w") as log:
        svc = subprocess.Popen([binary, "run", "--config", os.path.join(ROOT, "config/mapdelta.toml"),
                                "--log-format", "json"], env=env, stderr=log, stdout=subprocess.DEVNULL)
    while "watching the camera folder" not in open(log_path).read():
        time.sleep(0.01)
    t_listening = time.monotonic() - t_start

    renamed = {}
    seen = {}
    stop = threading.Event()

    def watch_outputs():
        while not stop.is_set():
            try:
                for line in open(jsonl):
                    try:
                        v = json.loads(line)
                    except ValueError:
                        continue
                    if v.get("type") == "frame" and v["frame"] not in seen:
                        seen[v["frame"]] = (time.monotonic(), v["outcome"])
            except FileNotFoundError:
                pass
            for name in os.listdir(camera):
                if name.endswith(".jpg") and name not in renamed:
                    renamed[int(name[:-4])] = time.monotonic()
                    renamed[name] = True
            time.sleep(0.005)

    w = threading.Thread(target=watch_outputs, daemon=True)
    w.start()
    subprocess.run([sys.executable, os.path.join(ROOT, "scripts/peers/mav_tlog_player.py"),
                    "--flight", flight, "--target", "127.0.0.1:%d" % port, "--camera-dir", camera],
                   check=True, capture_output=True)
    frames = sum(1 for _ in open(os.path.join(flight, "frames.csv"))) - 1
    deadline = time.monotonic() + 60
    while len(seen) < frames and time.monotonic() < deadline:
        time.sleep(0.05)
    with open("/proc/%d/status" % svc.pid) as f:
        hwm = [l for l in f if l.startswith("VmHWM")][0].split()[1]
    svc.terminate()
    svc.wait(timeout=30)
    stop.set()
    ready_ms = None
    for line in open(log_path):
        if '"ready:' in line or "ready: map" in line:
            ready_ms = json.loads(line)["fields"].get("after_ms")
    lat = sorted(seen[k][0] - renamed[k] for k in seen if k in renamed)
    held_back = [seen[k][0] - renamed[k] for k in sorted(seen)][:-1]
    print("start to listening: %.0f ms; start to READY (first HEARTBEAT): %s ms"
          % (t_listening * 1e3, "%.0f" % ready_ms if ready_ms else "?"))
    print("frames: %d of %d journaled, processed %d" % (len(seen), frames,
          sum(1 for v in seen.values() if v[1] == "processed")))
    if lat:
        print("latency file -> journal (s): median %.2f, max %.2f (all but the last: median %.2f, max %.2f)"
              % (lat[len(lat) // 2], lat[-1], sorted(held_back)[len(held_back) // 2], max(held_back)))
    print("peak RSS (VmHWM): %.1f MB" % (int(hwm) / 1024))


if __name__ == "__main__":
    main()
