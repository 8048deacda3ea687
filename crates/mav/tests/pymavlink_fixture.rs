//! A `.tlog` written by pymavlink (scripts/vectors/mav_make_fixtures.py, committed under
//! tests/fixtures/mav/): MAVLink v1 frames, a signed v2 frame, v2 extension fields, and the
//! messages the chimney fixture lacks. Every record must decode to the values pymavlink packed.

use std::path::PathBuf;

use mapdelta_mav::message::{telemetry_from_message, FixQuality, Telemetry, VehicleTime};
use mapdelta_mav::tlog::{TlogReader, TlogReaderConfig};
use mavlink::MavlinkVersion;
use serde_json::Value;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/mav")
        .join(name)
}

fn f(v: &Value) -> f64 {
    v.as_f64().expect("number")
}

fn close(a: f64, b: f64, tol: f64, what: &str) {
    assert!((a - b).abs() <= tol, "{what}: {a} vs {b}");
}

#[test]
fn pymavlink_written_log_decodes_field_by_field() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let expected: Value = serde_json::from_str(
        &std::fs::read_to_string(fixture("pymavlink_mixed.json")).expect("json"),
    )
    .expect("json");
    let records = expected["records"].as_array().expect("records");
    let mut reader = TlogReader::open(
        &fixture("pymavlink_mixed.tlog"),
        TlogReaderConfig::default(),
    )
    .expect("open");
    let messages: Vec<_> = reader.by_ref().map(|m| m.expect("read")).collect();
    assert!(reader.issues().is_empty(), "{:?}", reader.issues());
    assert_eq!(messages.len(), records.len());
    assert_eq!(reader.stats().v1_frames, 3);
    for (m, e) in messages.iter().zip(records) {
        let name = mavlink::Message::message_name(&m.message);
        assert_eq!(name, e["type"].as_str().expect("type"));
        assert_eq!(m.recv_unix_us, e["stamp_us"].as_u64().expect("stamp"));
        let v1 = e["v1"].as_bool().expect("v1");
        assert_eq!(
            m.version,
            if v1 {
                MavlinkVersion::V1
            } else {
                MavlinkVersion::V2
            },
            "{name}"
        );
        assert_eq!((m.header.system_id, m.header.component_id), (1, 1));
        let t = telemetry_from_message(&m.message)
            .expect("valid")
            .expect("used message");
        match t {
            Telemetry::Heartbeat(h) => {
                assert_eq!(u64::from(h.mav_type), e["mav_type"].as_u64().expect("t"));
                assert_eq!(u64::from(h.autopilot), e["autopilot"].as_u64().expect("a"));
                assert_eq!(h.armed, e["armed"].as_bool().expect("armed"));
                assert_eq!(
                    u64::from(h.custom_mode),
                    e["custom_mode"].as_u64().expect("mode")
                );
            }
            Telemetry::Attitude(a) => {
                assert!(a.from_euler);
                assert_eq!(
                    a.time,
                    VehicleTime::BootUs(e["time_boot_ms"].as_u64().expect("ms") * 1000)
                );
                let q = &e["q_wxyz"];
                let want = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                    f(&q[0]),
                    f(&q[1]),
                    f(&q[2]),
                    f(&q[3]),
                ));
                let angle = a.q_ned_from_body.angle_to(&want).to_degrees();
                assert!(angle < 1e-5, "ATTITUDE Euler convention: {angle} deg off");
            }
            Telemetry::GlobalPosition(p) => {
                close(p.lat_deg, f(&e["lat_deg"]), 1e-12, "lat");
                close(p.lon_deg, f(&e["lon_deg"]), 1e-12, "lon");
                close(p.alt_amsl_m, f(&e["alt_amsl_m"]), 1e-9, "alt");
                for k in 0..3 {
                    close(p.vel_ned_m_s[k], f(&e["vel_ned_m_s"][k]), 1e-12, "vel");
                }
            }
            Telemetry::GpsRaw(g) => {
                assert_eq!(
                    u64::from(g.instance),
                    e["instance"].as_u64().expect("instance")
                );
                let fix = match e["fix"].as_str().expect("fix") {
                    "rtk_float" => FixQuality::RtkFloat,
                    _ => FixQuality::RtkFixed,
                };
                assert_eq!(g.fix, fix);
                close(
                    g.alt_ellipsoid_m.expect("alt_ellipsoid"),
                    f(&e["alt_ellipsoid_m"]),
                    1e-9,
                    "alt_ellipsoid",
                );
                close(g.h_acc_m.expect("h_acc"), f(&e["h_acc_m"]), 1e-12, "h_acc");
                close(g.v_acc_m.expect("v_acc"), f(&e["v_acc_m"]), 1e-12, "v_acc");
                assert_eq!(
                    matches!(g.time, VehicleTime::UnixUs(_)),
                    e["unix_time"].as_bool().expect("b")
                );
                if e["signed"].as_bool() == Some(true) {
                    assert_eq!(m.version, MavlinkVersion::V2);
                }
            }
            Telemetry::Odometry(o) => {
                for k in 0..3 {
                    close(
                        o.position_m[k],
                        f(&e["position_m"][k]),
                        1e-6,
                        "odometry position",
                    );
                }
                let q = o.q_frame_from_body.expect("quaternion");
                close(q.w, 0.5, 1e-7, "q.w");
                assert_eq!(
                    u64::from(o.frame_id),
                    e["frame_id"].as_u64().expect("frame")
                );
            }
            Telemetry::LocalPositionNed(l) => {
                for k in 0..3 {
                    close(
                        l.position_ned_m[k],
                        f(&e["position_ned_m"][k]),
                        1e-6,
                        "local position",
                    );
                    close(
                        l.vel_ned_m_s[k],
                        f(&e["vel_ned_m_s"][k]),
                        1e-6,
                        "local velocity",
                    );
                }
            }
            Telemetry::CameraImageCaptured(c) => {
                assert_eq!(
                    i64::from(c.image_index),
                    e["image_index"].as_i64().expect("index")
                );
                assert_eq!(c.success, e["success"].as_bool().expect("success"));
                assert_eq!(
                    c.time,
                    VehicleTime::UnixUs(e["time_unix_us"].as_u64().expect("t"))
                );
            }
            Telemetry::CameraTrigger(c) => {
                assert_eq!(u64::from(c.seq), e["seq"].as_u64().expect("seq"));
                assert_eq!(
                    c.time,
                    VehicleTime::BootUs(e["time_boot_us"].as_u64().expect("t"))
                );
            }
            Telemetry::Timesync { tc1_ns, ts1_ns } => {
                assert_eq!(tc1_ns, e["tc1_ns"].as_i64().expect("tc1"));
                assert_eq!(ts1_ns, e["ts1_ns"].as_i64().expect("ts1"));
            }
            Telemetry::SystemTime {
                time_unix_us,
                time_boot_ms,
            } => {
                assert_eq!(time_unix_us, e["time_unix_us"].as_u64().expect("unix"));
                assert_eq!(
                    u64::from(time_boot_ms),
                    e["time_boot_ms"].as_u64().expect("boot")
                );
            }
        }
    }
    // The signed frame (13-byte signature) was framed by its header length.
    let signed = records
        .iter()
        .find(|r| r["signed"].as_bool() == Some(true))
        .expect("signed");
    assert_eq!(
        signed["len"].as_u64(),
        Some(12 + 13 + 46),
        "GPS2_RAW: 12 + signature + payload"
    );
}
