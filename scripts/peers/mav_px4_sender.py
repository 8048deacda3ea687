#!/usr/bin/env python3
"""A PX4-like MAVLink v2 vehicle over UDP, built on pymavlink (the real peer of the
mapdelta-mav ingest test).

Sends, as system 1 / component 1, to --target (our `udpin:` ingest):
  HEARTBEAT 1 Hz (quadrotor, PX4), ATTITUDE_QUATERNION 50 Hz, GLOBAL_POSITION_INT 25 Hz,
  GPS_RAW_INT 10 Hz (RTK fixed, alt_ellipsoid, h_acc/v_acc), CAMERA_TRIGGER every 0.5 s with
  PX4's boot-time `time_usec`, and (unless --no-system-time) SYSTEM_TIME 1 Hz.
Answers the ingest's TIMESYNC requests (tc1 = our boot time in ns), like PX4.

The vehicle flies an analytic trajectory (a circle with climb, yaw along the track, a small pitch
oscillation). After the run it writes --expected JSON: for every trigger the true camera pose at
the exposure time, computed here with pymap3d + numpy and the rig from --rig (independently of
the Rust code): camera centre in ENU and q_world_from_camera (w, x, y, z).
"""

import argparse
import json
import math
import os
import time
import tomllib

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
import pymap3d  # noqa: E402
from pymavlink import mavutil  # noqa: E402

BOOT_AT_START_US = 5_000_000  # the "autopilot" booted 5 s before the script started
RADIUS_M = 2.0
OMEGA_RAD_S = 0.5
CLIMB_M_S = 0.2
HEIGHT0_M = 3.0


def state_at(t_s):
    """Body position ENU (m) and R_ned_body at flight time t_s (s since start)."""
    a = OMEGA_RAD_S * t_s
    p_enu = np.array([RADIUS_M * math.cos(a), RADIUS_M * math.sin(a), HEIGHT0_M + CLIMB_M_S * t_s])
    # Velocity direction in ENU -> heading (yaw from north, clockwise).
    ve, vn = -math.sin(a), math.cos(a)
    yaw = math.atan2(ve, vn)
    pitch = math.radians(3.0) * math.sin(2.0 * t_s)
    roll = math.radians(2.0) * math.cos(1.3 * t_s)
    return p_enu, rot_zyx(yaw, pitch, roll)


def rot_zyx(yaw, pitch, roll):
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def quat_wxyz(r):
    """Rotation matrix -> Hamilton quaternion (w, x, y, z), w >= 0."""
    tr = np.trace(r)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


R_ENU_NED = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]], dtype=float)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--target", required=True, help="HOST:PORT of the udpin ingest")
    ap.add_argument("--rig", required=True)
    ap.add_argument("--origin", required=True, help="lat,lon,h_ellipsoid of the map origin")
    ap.add_argument("--expected", required=True)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--no-system-time", action="store_true")
    args = ap.parse_args()

    lat0, lon0, h0 = (float(x) for x in args.origin.split(","))
    with open(args.rig, "rb") as f:
        rig = tomllib.load(f)
    r_body_cam = np.array(rig["camera_mount"]["R_body_camera"], dtype=float)
    lever = np.array(rig["camera_mount"]["lever_arm_body_m"], dtype=float)

    conn = mavutil.mavlink_connection(
        "udpout:" + args.target, source_system=1, source_component=1, dialect="common"
    )
    mav = conn.mav
    t0 = time.monotonic()
    unix0_us = int(time.time() * 1e6)

    def boot_us_now():
        return BOOT_AT_START_US + int((time.monotonic() - t0) * 1e6)

    def flight_s(boot_us):
        return (boot_us - BOOT_AT_START_US) / 1e6

    sent = {"HEARTBEAT": 0, "ATTITUDE_QUATERNION": 0, "GLOBAL_POSITION_INT": 0, "GPS_RAW_INT": 0,
            "CAMERA_TRIGGER": 0, "SYSTEM_TIME": 0, "TIMESYNC": 0}
    triggers = []
    tick = 0
    period_s = 0.02
    next_trigger_s = 0.5
    while True:
        boot_us = boot_us_now()
        fs = flight_s(boot_us)
        if fs > args.duration:
            break
        boot_ms = boot_us // 1000
        # State at the stamped (ms) time, so the stamp is exact.
        p_enu, r_ned_body = state_at(flight_s(boot_ms * 1000))
        if tick % 50 == 0:
            mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR, mavutil.mavlink.MAV_AUTOPILOT_PX4,
                               mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                               0x04040000, mavutil.mavlink.MAV_STATE_ACTIVE)
            sent["HEARTBEAT"] += 1
            if not args.no_system_time:
                mav.system_time_send(unix0_us + (boot_us - BOOT_AT_START_US), boot_ms)
                sent["SYSTEM_TIME"] += 1
        q = quat_wxyz(r_ned_body)
        mav.attitude_quaternion_send(boot_ms, *[float(x) for x in q], 0.0, 0.0, 0.0)
        sent["ATTITUDE_QUATERNION"] += 1
        lat, lon, h = pymap3d.enu2geodetic(p_enu[0], p_enu[1], p_enu[2], lat0, lon0, h0)
        if tick % 2 == 0:
            # PX4 sends AMSL here; with geoid separation N the AMSL value is h - N. We use N = 0
            # in GLOBAL_POSITION_INT and report alt_ellipsoid = alt in GPS_RAW_INT.
            mav.global_position_int_send(boot_ms, round(lat * 1e7), round(lon * 1e7), round(h * 1000),
                                         round((h - h0) * 1000), 0, 0, 0, 0)
            sent["GLOBAL_POSITION_INT"] += 1
        if tick % 5 == 0:
            mav.gps_raw_int_send(boot_us, 6, round(lat * 1e7), round(lon * 1e7), round(h * 1000),
                                 70, 90, 0, 0, 24, alt_ellipsoid=round(h * 1000), h_acc=20, v_acc=20)
            sent["GPS_RAW_INT"] += 1
        if fs >= next_trigger_s and fs < args.duration - 0.5:
            seq = len(triggers)
            mav.camera_trigger_send(boot_us, seq)
            sent["CAMERA_TRIGGER"] += 1
            pt, rt = state_at(flight_s(boot_us))
            r_enu_cam = R_ENU_NED @ rt @ r_body_cam
            c_enu = pt + R_ENU_NED @ rt @ lever
            triggers.append({
                "seq": seq,
                "time_boot_us": boot_us,
                "camera_center_enu": c_enu.tolist(),
                "q_world_from_camera_wxyz": quat_wxyz(r_enu_cam).tolist(),
                "body_position_enu": pt.tolist(),
            })
            next_trigger_s += 0.5
        # Answer TIMESYNC requests (and drain whatever else arrives).
        while True:
            m = conn.recv_match(blocking=False)
            if m is None:
                break
            if m.get_type() == "TIMESYNC" and m.tc1 == 0:
                mav.timesync_send(boot_us_now() * 1000, m.ts1)
                sent["TIMESYNC"] += 1
        tick += 1
        sleep_s = t0 + tick * period_s - time.monotonic()
        if sleep_s > 0:
            time.sleep(sleep_s)

    with open(args.expected, "w") as f:
        json.dump({"sent": sent, "triggers": triggers}, f, indent=1)
    print(json.dumps(sent))


if __name__ == "__main__":
    main()
