//! Helpers shared by the binary's end-to-end tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// The `mapdelta` binary under test.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mapdelta"))
}

/// The repository root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Builds a development site's map (`fx` = `../shared/fixtures/<site>`) into `out` with
/// `mapdelta map build` and its defaults (free space included), as a user would.
pub fn build_site_map(fx: &Path, out: &Path) -> PathBuf {
    let origin: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fx.join("geo_origin.json")).expect("geo_origin.json"),
    )
    .expect("json");
    let origin = format!(
        "{},{},{}",
        origin["lat_deg"], origin["lon_deg"], origin["h_ellipsoid_m"]
    );
    let map = out.to_path_buf();
    let o = bin()
        .args(["map", "build", "--colmap"])
        .arg(fx.join("map/sparse"))
        .arg("--database")
        .arg(fx.join("map/database.db"))
        .arg("--origin")
        .arg(&origin)
        .arg("--out")
        .arg(&map)
        .output()
        .expect("run mapdelta map build");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    map
}

/// Builds the bundled COLMAP fixture (`tests/fixtures/colmap/chimney-small`) into
/// `dir/small.mdm` with `mapdelta map build`.
pub fn small_map(dir: &Path) -> PathBuf {
    let out = dir.join("small.mdm");
    let o = bin()
        .args(["map", "build", "--colmap"])
        .arg(root().join("tests/fixtures/colmap/chimney-small/sparse"))
        .args(["--origin", "30.2862,-97.7365,180.0", "--out"])
        .arg(&out)
        .output()
        .expect("map build");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    out
}

/// The JSON lines of a file (none if it does not exist yet); a torn last line is left out.
pub fn json_lines(path: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    text.lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// A free UDP port on the loopback.
pub fn free_udp_port() -> u16 {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
    s.local_addr().expect("addr").port()
}

/// Sends `signal` (`TERM`, `KILL`, ...) to process `pid`.
pub fn kill(signal: &str, pid: u32) {
    let ok = Command::new("sh")
        .arg("-c")
        .arg(format!("kill -{signal} {pid}"))
        .status()
        .expect("kill")
        .success();
    assert!(ok, "kill -{signal} {pid}");
}
