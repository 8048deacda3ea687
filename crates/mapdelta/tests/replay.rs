//! End-to-end tests of `mapdelta replay` on the three development sites
//! (`../shared/fixtures/{chimney,depot_d,lot_e}`): a map built in-process from each site's real
//! COLMAP model, every recorded flight replayed through the real binary (SIFT, projection,
//! matching, refinement, the multi-view test, change tracks, classification), detections and
//! change tracks scored against the ground truth.
//!
//! The scores are checked against regression floors set a little below what the default
//! configuration measures today (docs/benchmarks.md, "Change detection on the development
//! sites"): they fail on a real regression, they are not the product's targets. The test at
//! the recorded speed is for optimised builds:
//! `cargo test --release -p mapdelta --test replay`.

use std::path::{Path, PathBuf};

use mapdelta_pipeline::eval::{score, score_changes, ChangesScore, GroundTruth, Score};
use mapdelta_pipeline::sink::read_records;

mod common;

use common::{bin, build_site_map, root, small_map};

fn site_dir(site: &str) -> PathBuf {
    mapdelta_testdata::shared_root().join("fixtures").join(site)
}

/// Builds `site`'s map into `dir/<site>.mdm`.
fn build_map(site: &str, dir: &Path) -> PathBuf {
    build_site_map(&site_dir(site), &dir.join(format!("{site}.mdm")))
}

struct Replay {
    summary: serde_json::Value,
    stdout: String,
    score: Score,
    changes: ChangesScore,
}

fn replay(
    site: &str,
    map: &Path,
    flight: &str,
    speed: &str,
    out_dir: &Path,
    annotate: bool,
) -> Replay {
    let flight_dir = site_dir(site).join("flights").join(flight);
    let out = out_dir.join(format!("{site}-{flight}-{speed}.jsonl"));
    let summary_path = out_dir.join(format!("{site}-{flight}-{speed}.summary.json"));
    let mut cmd = bin();
    cmd.arg("replay")
        .arg("--map")
        .arg(map)
        .arg("--flight")
        .arg(&flight_dir)
        .arg("--rig")
        .arg(site_dir(site).join("rig.toml"))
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
            .arg(out_dir.join(format!("{site}-{flight}-png")));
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
    let (dets, changes) = read_records(&out).expect("detections");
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
    for c in &changes {
        let c = &c.change;
        assert!(c.position_enu_m.iter().all(|v| v.is_finite()), "{c:?}");
        assert!(c.sigma_m.is_finite() && c.sigma_m >= 0.01, "{c:?}");
        assert!(c.lat_deg.abs() <= 90.0 && c.lon_deg.abs() <= 180.0, "{c:?}");
        assert!(
            c.frames_observed >= 1 && c.first_frame <= c.last_frame,
            "{c:?}"
        );
    }
    // Every track that has a detection gets exactly one final record.
    let mut tracked: Vec<u32> = dets.iter().filter_map(|d| d.track_id).collect();
    tracked.sort_unstable();
    tracked.dedup();
    let mut finals: Vec<u32> = changes
        .iter()
        .filter(|c| c.change.is_final)
        .map(|c| c.change.track_id)
        .collect();
    finals.sort_unstable();
    assert_eq!(tracked, finals, "one final change record per track");
    Replay {
        summary,
        stdout,
        score: score(&gt, &dets, 0.5),
        changes: score_changes(&gt, &changes, 0.5),
    }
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
    // A flight directory the source accepts (a header-only frames.csv, an empty tlog), so
    // that each case below fails on the input it names, without ../shared.
    let flight = d.join("empty-flight");
    std::fs::create_dir_all(&flight).expect("mkdir");
    std::fs::write(flight.join("frames.csv"), "seq,time_usec,filename\n").expect("write");
    std::fs::write(flight.join("flight.tlog"), b"").expect("write");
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

/// What one site must keep scoring (all its flights pooled; see the module docs). Each floor
/// leaves about one detection or one false frame of margin below today's score (SIFT and
/// matching pick SIMD paths by CPU), so two lost detections or two new false frames fail.
struct Floors {
    site: &'static str,
    frames: [(&'static str, u64); 3],
    precision: f64,
    recall: f64,
    false_regions_per_clean_frame: f64,
    /// Objects that must keep exactly one track on the change flight, each with the largest
    /// centre error allowed, metres.
    tracked: &'static [(u32, f64)],
}

const SITES: [Floors; 3] = [
    Floors {
        site: "chimney",
        frames: [("change", 12), ("nochange", 6), ("lighting", 4)],
        precision: 0.9,
        recall: 0.85,
        false_regions_per_clean_frame: 0.15,
        tracked: &[(1, 0.06)],
    },
    Floors {
        site: "depot_d",
        frames: [("change", 14), ("nochange", 8), ("lighting", 5)],
        precision: 0.45,
        recall: 0.19,
        false_regions_per_clean_frame: 0.34,
        tracked: &[(2, 0.15), (3, 0.2)],
    },
    Floors {
        site: "lot_e",
        frames: [("change", 12), ("nochange", 7), ("lighting", 5)],
        precision: 0.9,
        recall: 0.5,
        false_regions_per_clean_frame: 0.15,
        tracked: &[(1, 0.05)],
    },
];

#[test]
fn development_sites_keep_their_scores_at_max_speed() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let t = tempfile::tempdir().expect("tempdir");
    let mut report = String::new();
    let mut failures = Vec::new();
    for floors in &SITES {
        let site = floors.site;
        let dir = mapdelta_testdata::require_shared!(&format!("fixtures/{site}"));
        assert!(dir.join("map/sparse").is_dir(), "{}", dir.display());
        let map = build_map(site, t.path());
        let mut total = Score::default();
        for (flight, frames) in floors.frames {
            let annotate = site == "chimney" && flight == "change";
            let r = replay(site, &map, flight, "max", t.path(), annotate);
            println!("{site} {flight}:\n{}\n{}", r.stdout, r.score);
            let c = &r.summary["counters"];
            assert_eq!(c["frames_in"], frames, "{site} {flight}: {}", r.summary);
            assert_eq!(c["paired"], frames, "{site} {flight}: {}", r.summary);
            assert_eq!(
                c["processed"], frames,
                "every frame at --speed max: {}",
                r.summary
            );
            assert_eq!(c["dropped"], serde_json::json!({}), "{}", r.summary);
            if flight == "change" {
                for &(id, max_error_m) in floors.tracked {
                    let o = r.changes.objects.iter().find(|o| o.id == id);
                    let ok = o.is_some_and(|o| {
                        o.tracks == 1 && o.error_m.is_some_and(|e| e <= max_error_m)
                    });
                    if !ok {
                        failures.push(format!(
                            "{site}: object {id} wants one track within {max_error_m} m: {o:?}"
                        ));
                    }
                }
                if r.changes.spurious_tracks > 1 {
                    failures.push(format!("{site}: spurious tracks\n{}", r.changes));
                }
            }
            total.merge(r.score);
        }
        report.push_str(&format!("{site}: {total}\n"));
        if total.precision() < floors.precision {
            failures.push(format!(
                "{site}: precision below {}: {total}",
                floors.precision
            ));
        }
        if total.recall() < floors.recall {
            failures.push(format!("{site}: recall below {}: {total}", floors.recall));
        }
        if total.false_regions_per_change_free_frame() > floors.false_regions_per_clean_frame {
            failures.push(format!(
                "{site}: false regions above {} per clean frame: {total}",
                floors.false_regions_per_clean_frame
            ));
        }
    }
    let pngs = std::fs::read_dir(t.path().join("chimney-change-png"))
        .expect("annotations")
        .count();
    assert_eq!(pngs, 12);
    println!("{report}");
    assert!(failures.is_empty(), "{}\n{report}", failures.join("\n"));
}

#[test]
#[cfg_attr(
    debug_assertions,
    ignore = "runs SIFT on the change flight: cargo test --release -p mapdelta --test replay"
)]
fn replay_at_recorded_speed_accounts_for_every_frame() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let t = tempfile::tempdir().expect("tempdir");
    let map = build_map("chimney", t.path());
    // Four times the recorded rate: frames arrive every ~0.6 s, faster than SIFT + matching
    // on a loaded 2-core machine, so the newest-wins policy has to drop some.
    let r = replay("chimney", &map, "change", "4", t.path(), false);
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

/// The bundled short flights (`tests/fixtures/flights`) against the bundled small map: the
/// real pipeline on real frames from a fresh clone, without `../shared` (floors one detection
/// below today's figures, in `tests/fixtures/flights/README.md`).
#[test]
fn the_bundled_flights_score_from_a_fresh_clone() {
    let t = tempfile::tempdir().expect("tempdir");
    let map = small_map(t.path());
    // (flight, least true positives, most false regions on change-free frames)
    for (flight, min_tp, max_false) in [
        ("chimney-change-5", 4, 0),
        ("chimney-lighting-4", 2, 0),
        ("chimney-nochange-5", 0, 1),
    ] {
        let dir = root().join("tests/fixtures/flights").join(flight);
        let out = t.path().join(format!("{flight}.jsonl"));
        let o = bin()
            .arg("replay")
            .arg("--map")
            .arg(&map)
            .arg("--flight")
            .arg(&dir)
            .arg("--rig")
            .arg(root().join("config/rig.toml"))
            .arg("--config")
            .arg(root().join("config/mapdelta.toml"))
            .arg("--out")
            .arg(&out)
            .args(["--speed", "max"])
            .output()
            .expect("replay");
        assert!(
            o.status.success(),
            "{flight}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let gt = GroundTruth::from_file(&dir.join("ground_truth.json")).expect("ground truth");
        let (dets, _) = read_records(&out).expect("records");
        let s = score(&gt, &dets, 0.5);
        println!("{flight}: {s}");
        assert!(s.tp() >= min_tp, "{flight}: {s}");
        assert_eq!(s.fp_change(), 0, "{flight}: {s}");
        assert!(s.false_regions() <= max_false, "{flight}: {s}");
    }
}
