#!/usr/bin/env python3
"""Write tests/fixtures/mav/pymavlink_mixed.tlog and its expectation JSON with pymavlink.

The log mixes what the ingest must decode that the chimney fixture does not contain: MAVLink v1
frames (HEARTBEAT, ATTITUDE, GLOBAL_POSITION_INT), a signed v2 frame, v2 extension fields
(GPS_RAW_INT / GPS2_RAW alt_ellipsoid, h_acc, v_acc), ODOMETRY, LOCAL_POSITION_NED,
CAMERA_IMAGE_CAPTURED, TIMESYNC, SYSTEM_TIME and CAMERA_TRIGGER. The JSON lists every record with
the values the Rust decoder must produce (units converted here, independently), including the
body->NED quaternion of the ATTITUDE Euler angles computed with numpy.

usage: python3 scripts/vectors/mav_make_fixtures.py   (from the repository root)
"""

import io
import json
import math
import os

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

OUT_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests", "fixtures", "mav")
T0_US = 1_717_254_600_000_000


def quat_from_euler(roll, pitch, yaw):
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    r = (np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
         @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
         @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]]))
    w = math.sqrt(max(0.0, 1 + np.trace(r))) / 2
    q = np.array([w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w)])
    return (q / np.linalg.norm(q)).tolist()


def main():
    os.makedirs(OUT_DIR, exist_ok=True)
    mav = mavlink2.MAVLink(io.BytesIO(), srcSystem=1, srcComponent=1)
    signer = mavlink2.MAVLink(io.BytesIO(), srcSystem=1, srcComponent=1)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.link_id = 3
    signer.signing.timestamp = 123456789
    signer.signing.sign_outgoing = True

    records = []
    out = bytearray()

    def add(msg, expect, v1=False, signed=False):
        stamp = T0_US + 10_000 * len(records)
        link = signer if signed else mav
        frame = msg.pack(link, force_mavlink1=v1)
        out.extend(stamp.to_bytes(8, "big"))
        out.extend(frame)
        link.seq = (link.seq + 1) % 256
        records.append({"stamp_us": stamp, "type": msg.get_type(), "v1": v1, "signed": signed,
                        "len": len(frame), **expect})

    add(mavlink2.MAVLink_heartbeat_message(2, 12, 128 | 1, 0x04040000, 4, 3),
        {"mav_type": 2, "autopilot": 12, "armed": True, "custom_mode": 0x04040000}, v1=True)
    roll, pitch, yaw = 0.1, -0.2, 2.5
    add(mavlink2.MAVLink_attitude_message(1000, roll, pitch, yaw, 0.01, 0.02, 0.03),
        {"time_boot_ms": 1000, "q_wxyz": quat_from_euler(np.float32(roll), np.float32(pitch), np.float32(yaw))}, v1=True)
    add(mavlink2.MAVLink_global_position_int_message(1020, 302862345, -977365432, 182345, 2345, 120, -35, 7, 9000),
        {"lat_deg": 30.2862345, "lon_deg": -97.7365432, "alt_amsl_m": 182.345, "vel_ned_m_s": [1.2, -0.35, 0.07]}, v1=True)
    add(mavlink2.MAVLink_gps_raw_int_message(T0_US + 5, 5, 302862345, -977365432, 182345, 80, 120, 10, 0, 17,
                                             alt_ellipsoid=157123, h_acc=150, v_acc=310),
        {"instance": 0, "fix": "rtk_float", "alt_ellipsoid_m": 157.123, "h_acc_m": 0.15, "v_acc_m": 0.31, "unix_time": True})
    add(mavlink2.MAVLink_gps2_raw_message(2_000_000, 6, 302862345, -977365432, 182345, 3, 80, 120, 10, 0, 20, 7,
                                          alt_ellipsoid=157124, h_acc=14, v_acc=21),
        {"instance": 1, "fix": "rtk_fixed", "alt_ellipsoid_m": 157.124, "h_acc_m": 0.014, "v_acc_m": 0.021, "unix_time": False},
        signed=True)
    add(mavlink2.MAVLink_odometry_message(3_000_000, 1, 8, 1.5, -2.5, 3.25, [0.5, 0.5, 0.5, 0.5], 0, 0, 0, 0, 0, 0,
                                          [float("nan")] * 21, [float("nan")] * 21),
        {"position_m": [1.5, -2.5, 3.25], "q_wxyz": [0.5, 0.5, 0.5, 0.5], "frame_id": 1})
    add(mavlink2.MAVLink_local_position_ned_message(1040, 4.0, 5.0, -6.0, 0.5, 0.25, -0.125),
        {"position_ned_m": [4.0, 5.0, -6.0], "vel_ned_m_s": [0.5, 0.25, -0.125]})
    add(mavlink2.MAVLink_camera_image_captured_message(1060, T0_US + 77, 0, 302862345, -977365432, 182345, 2345,
                                                       [1, 0, 0, 0], 41, 1, b"file:///img41.jpg"),
        {"image_index": 41, "success": True, "time_unix_us": T0_US + 77})
    add(mavlink2.MAVLink_camera_trigger_message(1_070_000, 42), {"seq": 42, "time_boot_us": 1_070_000})
    add(mavlink2.MAVLink_timesync_message(0, 1_717_254_600_123_456_789), {"tc1_ns": 0, "ts1_ns": 1_717_254_600_123_456_789})
    add(mavlink2.MAVLink_system_time_message(T0_US + 1234, 1080), {"time_unix_us": T0_US + 1234, "time_boot_ms": 1080})

    with open(os.path.join(OUT_DIR, "pymavlink_mixed.tlog"), "wb") as f:
        f.write(out)
    with open(os.path.join(OUT_DIR, "pymavlink_mixed.json"), "w") as f:
        json.dump({"generator": "scripts/vectors/mav_make_fixtures.py (pymavlink)", "records": records}, f, indent=1)
    print(f"{len(records)} records, {len(out)} bytes")


if __name__ == "__main__":
    main()
