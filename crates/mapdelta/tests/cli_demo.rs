//! `mapdelta demo`, the README's main job, runs from a fresh clone on the bundled map and flight.

use std::process::Command;

#[test]
fn demo_replays_the_bundled_flight_and_finds_the_new_object() {
    let out = tempfile::tempdir().expect("tempdir");
    let o = Command::new(env!("CARGO_BIN_EXE_mapdelta"))
        .args(["demo", "--out"])
        .arg(out.path())
        .output()
        .expect("run mapdelta demo");
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "demo failed:\n{stdout}\n{stderr}");
    assert!(stdout.contains(": OK ("), "verify line missing:\n{stdout}");
    assert!(
        stdout.contains("points          2410"),
        "inspect output:\n{stdout}"
    );
    assert!(
        stdout.contains("frames in 5, paired 5, processed 5, dropped 0"),
        "{stdout}"
    );
    // The real pipeline on real frames: the new object is found in (nearly) every frame and
    // tracked as one change near its true centre.
    let score = stdout
        .lines()
        .find(|l| l.starts_with("score (IoU >= 0.5)"))
        .expect("the score line");
    let tp: u32 = score
        .split("TP ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .expect("TP count");
    assert!(tp >= 4, "{score}");
    assert!(score.contains("FP 0"), "{score}");
    assert!(stdout.contains("changes found: 1"), "{stdout}");
    let track = stdout
        .lines()
        .find(|l| l.contains("centre error"))
        .expect("the change track's error");
    let err_m: f64 = track
        .split("centre error ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|n| n.parse().ok())
        .expect("error in metres");
    assert!(err_m < 0.1, "{track}");
    assert!(out.path().join("chimney-small.mdm").is_file());
    assert!(out.path().join("detections.jsonl").is_file());
    let pngs = std::fs::read_dir(out.path().join("annotated"))
        .expect("annotated images")
        .count();
    assert_eq!(pngs, 5);
    assert!(stdout.contains("annotated images in"), "{stdout}");
}
