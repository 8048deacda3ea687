//! `mapdelta demo`, the README's main job, runs from a fresh clone on the bundled fixture.

use std::process::Command;

#[test]
fn demo_builds_verifies_inspects_and_simulates_on_the_bundled_fixture() {
    let out = tempfile::tempdir().expect("tempdir");
    let o = Command::new(env!("CARGO_BIN_EXE_mapdelta"))
        .args(["demo", "--frames", "3", "--out"])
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
    let last = stdout
        .lines()
        .rev()
        .find(|l| l.starts_with("precision="))
        .expect("the simulator's metrics line");
    assert!(
        last.contains("recall=") && last.contains("fp_per_clean_frame="),
        "{last}"
    );
    assert!(out.path().join("chimney-small.mdm").is_file());
    assert!(out.path().join("sim/detections.jsonl").is_file());
    assert!(out.path().join("sim/ground_truth.json").is_file());
}
