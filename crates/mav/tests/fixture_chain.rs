//! Full chain on the fixture flights: flight.tlog -> telemetry state -> pairing of every
//! frames.csv row (and every CAMERA_TRIGGER) -> camera pose, against ground_truth.json
//! `pose_reported` (what the vehicle reported, so only the 1e-7 deg lat/lon and 1 mm height
//! quantisation of MAVLink separate us from it).

mod common;

use common::*;
use mapdelta_geom::rotation::angle_between_deg;
use mapdelta_mav::buffer::AltitudeSource;
use mapdelta_mav::clock::TimeSource;
use mapdelta_mav::ingest::read_frames_csv;

/// Horizontal error allowed: lat/lon are quantised to 1e-7 deg (1.1 cm north, 0.96 cm east),
/// i.e. up to ~0.55 / 0.48 cm per sample after rounding.
const MAX_HORIZONTAL_ERROR_M: f64 = 0.010;
/// Heights are quantised to 1 mm.
const MAX_VERTICAL_ERROR_M: f64 = 0.0015;
const MAX_ROTATION_ERROR_DEG: f64 = 0.01;

fn check_flight(flight: &str, expected_records: u64) {
    let dir = flight_dir(flight);
    let bytes = std::fs::read(dir.join("flight.tlog")).expect("flight.tlog");
    let (state, stats, issues) = ingest_bytes(&bytes);
    assert!(
        issues.is_empty(),
        "{flight}: clean log reported issues: {issues:?}"
    );
    assert_eq!(stats.messages, expected_records, "{flight}: records");
    assert_eq!(
        stats.bad_crc + stats.truncated + stats.resyncs + stats.sequence_gaps,
        0
    );
    assert_eq!(
        state.clock().offset().map(|o| o.source),
        Some(TimeSource::SystemTime)
    );
    let gt = ground_truth(flight);
    let boot_offset = gt["time"]["unix_usec_at_boot"]
        .as_i64()
        .expect("unix_usec_at_boot");
    assert_eq!(
        state.clock().offset().map(|o| o.unix_minus_boot_us),
        Some(boot_offset)
    );

    let rig = fixture_rig();
    let rows = read_frames_csv(&dir.join("frames.csv")).expect("frames.csv");
    let frames = gt["frames"].as_array().expect("frames");
    assert_eq!(rows.len(), frames.len());
    let (mut max_h, mut max_v, mut max_rot, mut sum_err) = (0f64, 0f64, 0f64, 0f64);
    for (row, truth) in rows.iter().zip(frames) {
        assert_eq!(u64::from(row.seq), truth["seq"].as_u64().expect("seq"));
        let paired = state
            .pair_frame(row.seq, row.time_usec, &rig)
            .unwrap_or_else(|e| panic!("{flight} frame {}: {e}", row.seq));
        // The same through the CAMERA_TRIGGER table.
        let by_trigger = state.pair_trigger(row.seq, &rig).expect("trigger pairing");
        assert_eq!(by_trigger.exposure_time_us, Some(row.time_usec));
        assert_eq!(paired.altitude_source, AltitudeSource::GnssEllipsoid);
        assert_eq!(paired.vehicle.extrapolated_us, 0);

        let rep = &truth["pose_reported"];
        let center = vec3(&rep["camera_center_enu"]);
        let err = paired.camera.center_enu_m - center;
        max_h = max_h.max(err.xy().norm());
        max_v = max_v.max(err.z.abs());
        sum_err += err.norm();
        // COLMAP pose: X_cam = R(q) X_world + t.
        let q_cw = quat(&rep["colmap_qvec_wxyz"]);
        let t_cw = vec3(&rep["colmap_tvec"]);
        let rot = angle_between_deg(&paired.camera.cam_from_world.rotation, &q_cw);
        max_rot = max_rot.max(rot);
        let center_from_colmap = -(q_cw.inverse() * t_cw);
        assert!(
            (center_from_colmap - center).norm() < 1e-6,
            "fixture self-consistency"
        );
        assert!(
            (paired.camera.cam_from_world.center_in_a() - paired.camera.center_enu_m).norm() < 1e-9
        );
        // Vehicle pose too.
        let body = &truth["body_reported"];
        let body_err = paired.vehicle.position_enu_m - vec3(&body["position_enu"]);
        assert!(
            body_err.xy().norm() < MAX_HORIZONTAL_ERROR_M,
            "{flight} {}: body {body_err:?}",
            row.seq
        );
        assert!(
            body_err.z.abs() < MAX_VERTICAL_ERROR_M,
            "{flight} {}: body {body_err:?}",
            row.seq
        );
        let body_rot = angle_between_deg(
            &paired.vehicle.q_ned_from_body,
            &quat(&body["q_ned_from_body_wxyz"]),
        );
        assert!(
            body_rot < MAX_ROTATION_ERROR_DEG,
            "{flight} {}: body rotation {body_rot} deg",
            row.seq
        );
        // Uncertainty from h_acc = v_acc = 20 mm and the configured 0.2 deg.
        assert!((paired.vehicle.sigma_position_enu_m.x - 0.02).abs() < 1e-9);
        assert!((paired.vehicle.sigma_attitude_rad - 0.2f64.to_radians()).abs() < 1e-12);
    }
    let mean = sum_err / rows.len() as f64;
    eprintln!(
        "{flight}: {} frames, camera centre error max horizontal {:.2} mm, max vertical {:.3} mm, mean {:.2} mm; rotation max {:.5} deg",
        rows.len(),
        max_h * 1e3,
        max_v * 1e3,
        mean * 1e3,
        max_rot
    );
    assert!(
        max_h < MAX_HORIZONTAL_ERROR_M,
        "{flight}: horizontal {max_h} m"
    );
    assert!(max_v < MAX_VERTICAL_ERROR_M, "{flight}: vertical {max_v} m");
    assert!(
        max_rot < MAX_ROTATION_ERROR_DEG,
        "{flight}: rotation {max_rot} deg"
    );
}

#[test]
fn change_flight_pairs_every_frame_with_the_reported_pose() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    check_flight("change", 2626);
}

#[test]
fn lighting_flight_pairs_every_frame_with_the_reported_pose() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    check_flight("lighting", 1052);
}

#[test]
fn nochange_flight_pairs_every_frame_with_the_reported_pose() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    check_flight("nochange", 1402);
}

#[test]
fn gps_raw_int_as_position_source_uses_alt_ellipsoid() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    use mapdelta_mav::ingest::{IngestConfig, PositionSource, TelemetryState};
    use mapdelta_mav::tlog::{TlogReader, TlogReaderConfig};
    let dir = flight_dir("change");
    let cfg = IngestConfig {
        position_source: PositionSource::GpsRawInt,
        ..IngestConfig::default()
    };
    let mut state = TelemetryState::new(cfg, origin());
    let reader =
        TlogReader::open(&dir.join("flight.tlog"), TlogReaderConfig::default()).expect("open");
    for m in reader {
        state.handle(&m.expect("read"));
    }
    let rig = fixture_rig();
    let gt = ground_truth("change");
    let rows = read_frames_csv(&dir.join("frames.csv")).expect("frames.csv");
    let mut max_err = 0f64;
    for (row, truth) in rows.iter().zip(gt["frames"].as_array().expect("frames")) {
        let p = state
            .pair_frame(row.seq, row.time_usec, &rig)
            .expect("paired");
        assert_eq!(p.altitude_source, AltitudeSource::GnssEllipsoid);
        let err =
            (p.camera.center_enu_m - vec3(&truth["pose_reported"]["camera_center_enu"])).norm();
        max_err = max_err.max(err);
    }
    // 10 Hz receiver positions, linearly interpolated (measured max 5.1 mm).
    eprintln!(
        "GPS_RAW_INT positions: max camera centre error {:.2} mm",
        max_err * 1e3
    );
    assert!(max_err < 0.012, "{max_err}");
}
