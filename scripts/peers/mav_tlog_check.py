#!/usr/bin/env python3
"""Read a .tlog with pymavlink and check it against what the writer says it wrote.

usage: mav_tlog_check.py TLOG EXPECTED.json

EXPECTED.json: {"counts": {"MSG_NAME": n, ...}, "first_stamp_us": t, "last_stamp_us": t,
                "camera_triggers": [[seq, time_usec], ...]}
Exits 1 (with the differences on stderr) when pymavlink reads anything else, 0 when it agrees.
"""

import json
import os
import sys

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402


def main():
    path, expected_path = sys.argv[1], sys.argv[2]
    with open(expected_path) as f:
        expected = json.load(f)
    log = mavutil.mavlink_connection(path, dialect="common", robust_parsing=False)
    counts = {}
    stamps = []
    triggers = []
    bad = 0
    while True:
        m = log.recv_match()
        if m is None:
            break
        name = m.get_type()
        if name == "BAD_DATA":
            bad += 1
            continue
        counts[name] = counts.get(name, 0) + 1
        stamps.append(round(m._timestamp * 1e6))
        if name == "CAMERA_TRIGGER":
            triggers.append([m.seq, m.time_usec])
    problems = []
    if bad:
        problems.append(f"{bad} BAD_DATA records")
    if counts != expected["counts"]:
        problems.append(f"counts differ: pymavlink {counts} vs written {expected['counts']}")
    # pymavlink keeps the stamp as a float of seconds: allow 1 us of rounding.
    if not stamps or abs(stamps[0] - expected["first_stamp_us"]) > 1 or abs(stamps[-1] - expected["last_stamp_us"]) > 1:
        problems.append(f"stamps differ: first/last {stamps[:1]} {stamps[-1:]} vs {expected['first_stamp_us']} {expected['last_stamp_us']}")
    if triggers != expected["camera_triggers"]:
        problems.append(f"camera triggers differ: {triggers} vs {expected['camera_triggers']}")
    print(json.dumps({"counts": counts, "records": sum(counts.values())}))
    if problems:
        for p in problems:
            print(p, file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
