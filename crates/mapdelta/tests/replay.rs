//! End-to-end test of `mapdelta replay` on the chimney fixture: a map built in-process from
//! the real COLMAP model, the three recorded flights replayed through the real binary
//! (SIFT, projection, matching, refinement, regions), detections scored against the ground
//! truth.
//!
//! The fixture lives beside the repository (`../shared/fixtures/chimney`). The heavy tests
//! run SIFT on 22 frames and are meant for optimised builds:
//! `cargo test --release -p mapdelta --test replay`.

use std::path::{Path, PathBuf};
use std::process::Command;

use mapdelta_pipeline::eval::{score, GroundTruth, Score};
use mapdelta_pipeline::sink::read_detections;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn fixture() -> PathBuf {
    root().join("../shared/fixtures/chimney")
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mapdelta"))
}

/// Builds the fixture map into `dir` with mapdelta-map's builder (what `mapdelta map build`
/// does).
fn build_map(dir: &Path) -> PathBuf {
    let fx = fixture();
    let origin: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fx.join("geo_origin.json")).expect("geo_origin.json"),
    )
    .expect("json");
    let origin = mapdelta_geom::geodesy::Geodetic {
        lat_deg: origin["lat_deg"].as_f64().expect("lat"),
        lon_deg: origin["lon_deg"].as_f64().expect("lon"),
        h_ellipsoid_m: origin["h_ellipsoid_m"].as_f64().expect("h"),
    };
    let input = mapdelta_map::build::build_from_colmap(
        &fx.join("map/sparse"),
        &fx.join("map/database.db"),
        origin,
        &mut |_, _, _| {},
    )
    .expect("map build");
    let path = dir.join("chimney.mdm");
    mapdelta_map::write_map_file(&input, &mapdelta_map::WriteOptions::default(), &path)
        .expect("map write");
    path
}

struct Replay {
    summary: serde_json::Value,
    stdout: String,
    score: Score,
}

fn replay(map: &Path, flight: &str, speed: &str, out_dir: &Path, annotate: bool) -> Replay {
    let flight_dir = fixture().join("flights").join(flight);
    let out = out_dir.join(format!("{flight}-{speed}.jsonl"));
    let summary_path = out_dir.join(format!("{flight}-{speed}.summary.json"));
    let mut cmd = bin();
    cmd.arg("replay")
        .arg("--map")
        .arg(map)
        .arg("--flight")
        .arg(&flight_dir)
        .arg("--rig")
        .arg(fixture().join("rig.toml"))
        .arg("--config")
        .arg(root().join("config/mapdelta.toml"))
        .arg("--out")
        .arg(&out)
        .arg("--speed")
        .arg(speed)
        .arg("--summary-json")
        .arg(&summary_path);
    if annotate {
        cmd.arg("--annotate")
            .arg(out_dir.join(format!("{flight}-png")));
    }
    let o = cmd.output().expect("run mapdelta");
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "replay {flight} failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary_path).expect("summary"))
            .expect("summary json");
    let gt = GroundTruth::from_file(&flight_dir.join("ground_truth.json")).expect("ground truth");
    let dets = read_detections(&out).expect("detections");
    for d in &dets {
        // The classify stage labels every region and decides on its track.
        assert!(d.label.as_deref().is_some_and(|l| !l.is_empty()), "{d:?}");
        assert!(
            d.label_confidence.is_some_and(|c| c > 0.0 && c <= 1.0),
            "{d:?}"
        );
        let action = d
            .map_update
            .as_ref()
            .and_then(|m| m["action"].as_str())
            .unwrap_or_default();
        assert!(
            ["update", "no_update", "pending"].contains(&action),
            "{d:?}"
        );
        assert!(d.track_id.is_some() && d.position_enu_m.is_some(), "{d:?}");
        assert!(d.bbox[0] < d.bbox[2] && d.bbox[1] < d.bbox[3], "{d:?}");
        assert!(
            d.bbox[0] >= 0.0 && d.bbox[2] <= 1280.0 && d.bbox[3] <= 720.0,
            "{d:?}"
        );
        assert!((0.0..=1.0).contains(&d.score) && d.features > 0, "{d:?}");
    }
    Replay {
        summary,
        stdout,
        score: score(&gt, &dets, 0.5),
    }
}

fn fixture_present() -> bool {
    let ok = fixture().join("map/sparse").is_dir();
    if !ok {
        eprintln!("skipping: {} not present", fixture().display());
    }
    ok
}

#[test]
fn replay_refuses_missing_and_malformed_inputs() {
    let t = tempfile::tempdir().expect("tempdir");
    let d = t.path();
    let run = |args: &[&std::ffi::OsStr]| {
        let o = bin().arg("replay").args(args).output().expect("run");
        (
            o.status.success(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let flight = fixture().join("flights/change");
    let rig = root().join("config/rig.toml");
    let out = d.join("o.jsonl");
    let missing_map = d.join("none.mdm");
    let (ok, err) = run(&[
        "--map".as_ref(),
        missing_map.as_os_str(),
        "--flight".as_ref(),
        flight.as_os_str(),
        "--rig".as_ref(),
        rig.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    assert!(!ok);
    assert!(err.contains("none.mdm"), "{err}");

    let bad_cfg = d.join("bad.toml");
    std::fs::write(&bad_cfg, "[pipeline]\nframe_queue = 2\nno_such_key = 1\n").expect("write");
    let (ok, err) = run(&[
        "--map".as_ref(),
        missing_map.as_os_str(),
        "--flight".as_ref(),
        flight.as_os_str(),
        "--rig".as_ref(),
        rig.as_os_str(),
        "--config".as_ref(),
        bad_cfg.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    assert!(!ok);
    assert!(
        err.contains("bad.toml") && err.contains("no_such_key"),
        "{err}"
    );

    let no_flight = d.join("no-flight");
    let (ok, err) = run(&[
        "--map".as_ref(),
        missing_map.as_os_str(),
        "--flight".as_ref(),
        no_flight.as_os_str(),
        "--rig".as_ref(),
        rig.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    assert!(!ok);
    assert!(
        err.contains("no-flight") && err.contains("not found"),
        "{err}"
    );

    let (ok, err) = run(&[
        "--map".as_ref(),
        missing_map.as_os_str(),
        "--flight".as_ref(),
        flight.as_os_str(),
        "--rig".as_ref(),
        rig.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
        "--speed".as_ref(),
        "fast".as_ref(),
    ]);
    assert!(!ok);
    assert!(err.contains("speed"), "{err}");
}

#[test]
fn replay_at_max_speed_processes_every_frame_and_meets_the_goals() {
    if !fixture_present() {
        return;
    }
    let t = tempfile::tempdir().expect("tempdir");
    let map = build_map(t.path());
    let mut total = Score::default();
    let mut lighting = Score::default();
    for (flight, frames) in [("change", 12u64), ("nochange", 6), ("lighting", 4)] {
        let r = replay(&map, flight, "max", t.path(), flight == "change");
        println!("{flight}:\n{}\n{}", r.stdout, r.score);
        let c = &r.summary["counters"];
        assert_eq!(c["frames_in"], frames, "{}", r.summary);
        assert_eq!(c["paired"], frames, "{}", r.summary);
        assert_eq!(
            c["processed"], frames,
            "every frame at --speed max: {}",
            r.summary
        );
        assert_eq!(c["dropped"], serde_json::json!({}), "{}", r.summary);
        if flight == "lighting" {
            lighting.merge(r.score.clone());
        }
        total.merge(r.score);
    }
    let pngs = std::fs::read_dir(t.path().join("change-png"))
        .expect("annotations")
        .count();
    assert_eq!(pngs, 12);
    println!("all flights: {total}\nlighting: {lighting}");
    assert!(total.precision() >= 0.9, "precision {total}");
    assert!(total.recall() >= 0.9, "recall {total}");
    assert!(
        total.false_regions_per_change_free_frame() <= 0.05,
        "false regions {total}"
    );
}

#[test]
#[cfg_attr(
    debug_assertions,
    ignore = "runs SIFT on the change flight: cargo test --release -p mapdelta --test replay"
)]
fn replay_at_recorded_speed_accounts_for_every_frame() {
    if !fixture_present() {
        return;
    }
    let t = tempfile::tempdir().expect("tempdir");
    let map = build_map(t.path());
    // Four times the recorded rate: frames arrive every ~0.6 s, faster than SIFT + matching
    // on a loaded 2-core machine, so the newest-wins policy has to drop some.
    let r = replay(&map, "change", "4", t.path(), false);
    println!("{}\n{}", r.stdout, r.summary);
    let c = &r.summary["counters"];
    let n = |k: &str| c[k].as_u64().expect("counter");
    let dropped: u64 = c["dropped"]
        .as_object()
        .expect("map")
        .values()
        .map(|v| v.as_u64().expect("count"))
        .sum();
    assert_eq!(n("frames_in"), 12);
    assert_eq!(n("frames_in"), n("processed") + dropped, "{}", r.summary);
    for reason in c["dropped"].as_object().expect("map").keys() {
        assert!(
            reason == "overload" || reason == "source_queue_full",
            "unexpected drop reason {reason}: {}",
            r.summary
        );
    }
    assert!(n("processed") >= 1);
}
