#!/usr/bin/env python3
"""Play a recorded flight to a live mapdelta service, as the drone would produce it (the real
peer of the `mapdelta run` end-to-end tests).

Reads FLIGHT/flight.tlog with pymavlink and sends every record's MAVLink frame, unchanged
(PX4's system/component ids, sequence numbers and boot times), over UDP to --target at the
recorded pace (scaled by --speed). Meanwhile it copies each frame of FLIGHT/frames.csv into
--camera-dir at its trigger time, the way a camera driver does: written as a hidden temporary
file, then renamed in. With --pause-at S --pause-for D it stops sending telemetry (frames still
arrive) for D seconds from S seconds into the flight: a link loss.

usage: mav_tlog_player.py --flight DIR --target HOST:PORT --camera-dir DIR
                          [--speed 1.0] [--pause-at S --pause-for D]
Prints a summary line (messages sent, frames copied) on exit.
"""

import argparse
import csv
import os
import shutil
import socket
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--flight", required=True)
    ap.add_argument("--target", required=True, help="HOST:PORT of the service's udpin link")
    ap.add_argument("--camera-dir", required=True)
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--pause-at", type=float, default=None)
    ap.add_argument("--pause-for", type=float, default=0.0)
    args = ap.parse_args()

    log = mavutil.mavlink_connection(os.path.join(args.flight, "flight.tlog"), dialect="common")
    records = []
    while True:
        m = log.recv_match()
        if m is None:
            break
        if m.get_type() == "BAD_DATA":
            continue
        records.append((m._timestamp, bytes(m.get_msgbuf())))
    with open(os.path.join(args.flight, "frames.csv")) as f:
        frames = [(int(r["seq"]), int(r["time_usec"]) / 1e6, r["filename"]) for r in csv.DictReader(f)]

    t0 = min([records[0][0]] + [t for _, t, _ in frames])
    events = [(t, 0, buf) for t, buf in records] + [(t, 1, (seq, name)) for seq, t, name in frames]
    events.sort(key=lambda e: (e[0], e[1]))
    host, port = args.target.rsplit(":", 1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    start = time.monotonic()
    sent = copied = withheld = 0
    for t, kind, payload in events:
        rel = (t - t0) / args.speed
        delay = start + rel - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if kind == 0:
            paused = args.pause_at is not None and args.pause_at <= rel < args.pause_at + args.pause_for
            if paused:
                withheld += 1
                continue
            sock.sendto(payload, (host, int(port)))
            sent += 1
        else:
            seq, name = payload
            src = os.path.join(args.flight, name)
            ext = os.path.splitext(name)[1]
            tmp = os.path.join(args.camera_dir, ".incoming%s.tmp" % seq)
            shutil.copyfile(src, tmp)
            os.rename(tmp, os.path.join(args.camera_dir, "%04d%s" % (seq, ext)))
            copied += 1
    print("sent %d messages, withheld %d, copied %d frames in %.1f s"
          % (sent, withheld, copied, time.monotonic() - start), flush=True)


if __name__ == "__main__":
    main()
