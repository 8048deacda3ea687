//! `mapdelta map` end to end: build from the bundled COLMAP fixture, verify, inspect, and
//! clear errors with a non-zero exit on bad input.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn mapdelta(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mapdelta"))
        .args(args)
        .output()
        .unwrap()
}

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/colmap/chimney-small")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn map_verify_of_a_missing_file_fails_with_a_message() {
    let o = mapdelta(&["map", "verify", "/nonexistent/dir/x.mdm"]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("/nonexistent/dir/x.mdm") && e.contains("open"),
        "{e}"
    );
    let o = mapdelta(&["map", "inspect", "/nonexistent/dir/x.mdm", "--json"]);
    assert!(!o.status.success());
}

#[test]
fn map_build_verify_inspect_on_the_bundled_fixture() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("small.mdm");
    let sparse = fixture().join("sparse");
    let o = mapdelta(&[
        "map",
        "build",
        "--colmap",
        sparse.to_str().unwrap(),
        "--origin",
        "30.2862,-97.7365,180.0",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = mapdelta(&["map", "verify", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("OK"));
    let o = mapdelta(&["map", "inspect", out.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["point_count"], 2410);
    assert_eq!(v["format_version"], 1);
    assert_eq!(v["cameras"][0]["model"], "SIMPLE_RADIAL");
    assert_eq!(v["file_size_bytes"], std::fs::metadata(&out).unwrap().len());
    let lat = v["bounds_geodetic"]["lat_min_deg"].as_f64().unwrap();
    assert!((lat - 30.2862).abs() < 1e-3, "{lat}");
    let o = mapdelta(&["map", "inspect", out.to_str().unwrap()]);
    assert!(o.status.success());
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("points          2410"), "{text}");

    // A flipped byte in a section: verify fails with the section named.
    let mut bytes = std::fs::read(&out).unwrap();
    let n = bytes.len();
    bytes[n - 100] ^= 0x10;
    let bad = dir.path().join("bad.mdm");
    std::fs::write(&bad, &bytes).unwrap();
    let o = mapdelta(&["map", "verify", bad.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("checksum mismatch"), "{}", stderr(&o));
    // A truncated file fails at open.
    std::fs::write(&bad, &bytes[..n / 2]).unwrap();
    let o = mapdelta(&["map", "inspect", bad.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("length"), "{}", stderr(&o));
}

#[test]
fn map_build_bad_inputs_fail_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m.mdm");
    let sparse = fixture().join("sparse");
    // Missing model directory.
    let o = mapdelta(&[
        "map",
        "build",
        "--colmap",
        "/nonexistent",
        "--origin",
        "0,0,0",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("/nonexistent"), "{}", stderr(&o));
    // Bad origin.
    let o = mapdelta(&[
        "map",
        "build",
        "--colmap",
        sparse.to_str().unwrap(),
        "--origin",
        "91,0",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    // A database that is not SQLite.
    let junk = dir.path().join("junk.db");
    std::fs::write(&junk, b"not a database").unwrap();
    let o = mapdelta(&[
        "map",
        "build",
        "--colmap",
        sparse.to_str().unwrap(),
        "--database",
        junk.to_str().unwrap(),
        "--origin",
        "30.2862,-97.7365,180",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(!out.exists(), "no output on failure");
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        1,
        "no temporary file left"
    );
}
