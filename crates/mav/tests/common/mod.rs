//! Shared helpers of the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

use mapdelta_geom::geodesy::Geodetic;
use mapdelta_mav::ingest::{IngestConfig, TelemetryState};
use mapdelta_mav::tlog::{TlogReader, TlogReaderConfig, TlogStats};
use mapdelta_mav::RigConfig;

/// `../shared/fixtures/chimney` beside the workspace.
pub fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/chimney")
}

pub fn flight_dir(name: &str) -> PathBuf {
    fixture_dir().join("flights").join(name)
}

pub fn origin() -> Geodetic {
    let text =
        std::fs::read_to_string(fixture_dir().join("geo_origin.json")).expect("geo_origin.json");
    let v: serde_json::Value = serde_json::from_str(&text).expect("json");
    Geodetic {
        lat_deg: v["lat_deg"].as_f64().expect("lat"),
        lon_deg: v["lon_deg"].as_f64().expect("lon"),
        h_ellipsoid_m: v["h_ellipsoid_m"].as_f64().expect("h"),
    }
}

pub fn fixture_rig() -> RigConfig {
    RigConfig::from_file(&fixture_dir().join("rig.toml")).expect("fixture rig.toml")
}

/// Feed a whole tlog (bytes) into a fresh state.
pub fn ingest_bytes(
    bytes: &[u8],
) -> (
    TelemetryState,
    TlogStats,
    Vec<mapdelta_mav::tlog::TlogIssue>,
) {
    let mut state = TelemetryState::new(IngestConfig::default(), origin());
    let mut reader = TlogReader::with_name(
        bytes,
        std::path::Path::new("<memory>"),
        TlogReaderConfig::default(),
    );
    for m in reader.by_ref() {
        state.handle(&m.expect("in-memory read cannot fail"));
    }
    (state, reader.stats(), reader.issues().to_vec())
}

/// Record start offsets of a clean tlog.
pub fn record_offsets(bytes: &[u8]) -> Vec<usize> {
    let mut out = Vec::new();
    let mut pos = 0;
    while pos + 8 < bytes.len() {
        out.push(pos);
        let len = mapdelta_mav::frame::frame_len(&bytes[pos + 8..]).expect("clean tlog");
        pos += 8 + len;
    }
    out
}

pub fn ground_truth(flight: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(flight_dir(flight).join("ground_truth.json")).expect("gt");
    serde_json::from_str(&text).expect("gt json")
}

pub fn vec3(v: &serde_json::Value) -> nalgebra::Vector3<f64> {
    nalgebra::Vector3::new(
        v[0].as_f64().expect("x"),
        v[1].as_f64().expect("y"),
        v[2].as_f64().expect("z"),
    )
}

pub fn quat(v: &serde_json::Value) -> nalgebra::UnitQuaternion<f64> {
    mapdelta_geom::rotation::quat_from_wxyz([
        v[0].as_f64().expect("w"),
        v[1].as_f64().expect("x"),
        v[2].as_f64().expect("y"),
        v[3].as_f64().expect("z"),
    ])
    .expect("quaternion")
}
