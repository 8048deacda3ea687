//! The binary against hostile input (issue "Hostile input and crashes"): each test is one
//! defect found by trying to break `mapdelta`, checked through the real binary. Every case
//! must end with a clear error (or a clean result) and never with a panic (exit 101), an
//! abort, a hang or a lost output.

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::time::{Duration, Instant};

mod common;

use common::{bin, build_site_map, kill, root, small_map};

fn run(args: &[&std::ffi::OsStr]) -> Output {
    bin().args(args).output().expect("run mapdelta")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A failure with a message: exit 1, not a panic (101) or a signal.
fn assert_clean_failure(o: &Output, what: &str) -> String {
    let e = stderr(o);
    assert_eq!(o.status.code(), Some(1), "{what}: {:?}\n{e}", o.status);
    assert!(!e.contains("panicked"), "{what}: {e}");
    assert!(e.starts_with("error: "), "{what}: {e}");
    e
}

/// Waits for `child` at most `limit`; kills it and fails the test if it hangs.
fn wait_bounded(mut child: Child, limit: Duration, what: &str) -> ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("try_wait") {
            return status;
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{what}: still running after {limit:?}: it hangs");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn png(img: &image::DynamicImage) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .expect("encode png");
    out.into_inner()
}

fn jpeg(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x % 256) as u8, (y % 256) as u8, ((x * y) % 251) as u8])
    });
    let mut out = Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut out, image::ImageFormat::Jpeg)
        .expect("encode jpeg");
    out.into_inner()
}

/// A flight folder that opens (a header-only frames.csv, an empty tlog): what replay reads
/// after the map, so each case fails on the input it is about.
fn empty_flight(dir: &Path) -> PathBuf {
    let flight = dir.join("flight");
    std::fs::create_dir_all(&flight).expect("mkdir");
    std::fs::write(flight.join("frames.csv"), "seq,time_usec,filename\n").expect("write");
    std::fs::write(flight.join("flight.tlog"), b"").expect("write");
    flight
}

fn replay_args<'a>(map: &'a Path, flight: &'a Path, out: &'a Path) -> Vec<&'a std::ffi::OsStr> {
    let rig = Box::leak(root().join("config/rig.toml").into_boxed_path());
    vec![
        "replay".as_ref(),
        "--map".as_ref(),
        map.as_os_str(),
        "--flight".as_ref(),
        flight.as_os_str(),
        "--rig".as_ref(),
        rig.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]
}

#[test]
fn tiny_files_of_thin_images_are_refused_before_any_pixel_is_allocated() {
    let t = tempfile::tempdir().expect("tempdir");
    let thin = t.path().join("thin.png");
    // 1 x 65000 px in a few hundred bytes: resized to 256 px on its short side it would need
    // 12.8 GB.
    let img =
        image::DynamicImage::ImageLuma8(image::GrayImage::from_pixel(1, 65_000, image::Luma([90])));
    std::fs::write(&thin, png(&img)).expect("write");
    let o = run(&["features".as_ref(), "extract".as_ref(), thin.as_os_str()]);
    let e = assert_clean_failure(&o, "features extract");
    assert!(e.contains("thin.png: the image is 1x65000 px"), "{e}");

    // classify: the bad image is named, the good one is still classified.
    let good = root().join("tests/fixtures/classify/chelsea.png");
    let o = run(&["classify".as_ref(), thin.as_os_str(), good.as_os_str()]);
    let e = assert_clean_failure(&o, "classify");
    assert!(e.contains("thin.png") && e.contains("1x65000 px"), "{e}");
    assert!(e.contains("1 of 2 images"), "{e}");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert_eq!(stdout.lines().count(), 1, "{stdout}");
    assert!(stdout.contains("chelsea.png"), "{stdout}");
}

#[test]
fn a_truncated_jpeg_is_a_decode_error_not_an_image() {
    let t = tempfile::tempdir().expect("tempdir");
    let whole = jpeg(320, 240);
    let cut = t.path().join("cut.jpg");
    std::fs::write(&cut, &whole[..1000]).expect("write");
    // The image crate alone decodes this, filling the rest with grey.
    assert!(image::load_from_memory(&whole[..1000]).is_ok());
    let o = run(&["features".as_ref(), "extract".as_ref(), cut.as_os_str()]);
    let e = assert_clean_failure(&o, "features extract of a cut JPEG");
    assert!(e.contains("cut.jpg: truncated JPEG"), "{e}");
    let ok = t.path().join("whole.jpg");
    std::fs::write(&ok, &whole).expect("write");
    let o = run(&["features".as_ref(), "extract".as_ref(), ok.as_os_str()]);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn replay_refuses_a_corrupt_map_and_keeps_the_previous_output() {
    let t = tempfile::tempdir().expect("tempdir");
    let map = small_map(t.path());
    let flight = empty_flight(t.path());
    let out = t.path().join("detections.jsonl");
    std::fs::write(&out, "{\"last\":\"good run\"}\n").expect("write");

    // One flipped bit in the middle of the point data.
    let mut bytes = std::fs::read(&map).expect("read map");
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    let bad = t.path().join("bad.mdm");
    std::fs::write(&bad, &bytes).expect("write");
    let o = run(&replay_args(&bad, &flight, &out));
    let e = assert_clean_failure(&o, "replay of a corrupt map");
    assert!(e.contains("bad.mdm") && e.contains("checksum"), "{e}");
    assert_eq!(
        std::fs::read_to_string(&out).expect("out"),
        "{\"last\":\"good run\"}\n",
        "a failing run must not destroy the last result"
    );
    assert!(!t.path().join("detections.jsonl.partial").exists());
}

#[test]
fn an_output_is_never_one_of_the_inputs() {
    let t = tempfile::tempdir().expect("tempdir");
    let map = small_map(t.path());
    let flight = empty_flight(t.path());
    let before = std::fs::read(&map).expect("map");
    let o = run(&replay_args(&map, &flight, &map));
    let e = assert_clean_failure(&o, "--out = --map");
    assert!(e.contains("is also the input"), "{e}");
    assert_eq!(
        std::fs::read(&map).expect("map"),
        before,
        "the map is intact"
    );

    let tlog = flight.join("flight.tlog");
    std::fs::write(&tlog, b"recorded flight").expect("write");
    let o = run(&replay_args(&map, &flight, &tlog));
    let e = assert_clean_failure(&o, "--out = the flight's tlog");
    assert!(e.contains("is also the input"), "{e}");
    assert_eq!(std::fs::read(&tlog).expect("tlog"), b"recorded flight");
}

#[cfg(unix)]
#[test]
fn fifos_in_place_of_files_are_refused_instead_of_waited_on() {
    let t = tempfile::tempdir().expect("tempdir");
    let fifo = t.path().join("map.mdm");
    let made = Command::new("mkfifo").arg(&fifo).status().expect("mkfifo");
    assert!(made.success());
    let child = bin()
        .args(["map".as_ref(), "verify".as_ref(), fifo.as_os_str()])
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    let status = wait_bounded(child, Duration::from_secs(60), "map verify FIFO");
    assert_eq!(status.code(), Some(1));

    let flight = empty_flight(t.path());
    let out = t.path().join("o.jsonl");
    let o = bin()
        .args(replay_args(&fifo, &flight, &out))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    let status = wait_bounded(o, Duration::from_secs(60), "replay --map FIFO");
    assert_eq!(status.code(), Some(1));
    let o = run(&["map".as_ref(), "verify".as_ref(), fifo.as_os_str()]);
    let e = assert_clean_failure(&o, "map verify FIFO");
    assert!(e.contains("map.mdm: is a fifo, not a regular file"), "{e}");
}

#[test]
fn map_build_refuses_device_outputs_empty_models_and_absurd_heights() {
    let t = tempfile::tempdir().expect("tempdir");
    let sparse = root().join("tests/fixtures/colmap/chimney-small/sparse");
    let build = |colmap: &Path, origin: &str, out: &Path| {
        run(&[
            "map".as_ref(),
            "build".as_ref(),
            "--colmap".as_ref(),
            colmap.as_os_str(),
            "--database".as_ref(),
            root()
                .join("tests/fixtures/colmap/chimney-small/database.db")
                .as_os_str(),
            "--origin".as_ref(),
            origin.as_ref(),
            "--out".as_ref(),
            out.as_os_str(),
        ])
    };
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        let o = build(&sparse, "30.2862,-97.7365,180", Path::new("/dev/full"));
        let e = assert_clean_failure(&o, "--out /dev/full");
        assert!(e.contains("/dev/full: is a character device"), "{e}");
        let ft = std::fs::metadata("/dev/full").expect("stat").file_type();
        assert!(ft.is_char_device(), "/dev/full was replaced");
    }
    let out = t.path().join("m.mdm");
    let o = build(&sparse, "30.2862,-97.7365,-5000000", &out);
    // An argument error: clap's usage status 2, with the reason.
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("height -5000000 m is outside -1000..10000 m"),
        "{e}"
    );

    // A model with a camera and no image and no point.
    let empty = t.path().join("empty-model");
    std::fs::create_dir_all(&empty).expect("mkdir");
    std::fs::write(
        empty.join("cameras.txt"),
        "1 SIMPLE_RADIAL 1280 720 1000 640 360 0\n",
    )
    .expect("write");
    std::fs::write(empty.join("images.txt"), "# no images\n").expect("write");
    std::fs::write(empty.join("points3D.txt"), "# no points\n").expect("write");
    let o = build(&empty, "30.2862,-97.7365,180", &out);
    let e = assert_clean_failure(&o, "an empty model");
    assert!(e.contains("no 3D points"), "{e}");
    assert!(!out.exists(), "no 0-point map");
}

#[test]
fn error_causes_are_said_once() {
    let o = run(&[
        "map".as_ref(),
        "verify".as_ref(),
        "/nonexistent/x.mdm".as_ref(),
    ]);
    let e = assert_clean_failure(&o, "a missing map");
    assert_eq!(e.matches("No such file or directory").count(), 1, "{e}");
    assert_eq!(e.matches("/nonexistent/x.mdm").count(), 2, "{e}");
}

#[test]
fn printing_into_a_closed_pipe_is_no_crash() {
    let t = tempfile::tempdir().expect("tempdir");
    let map = small_map(t.path());
    // The reading end is closed before the command writes a byte (`| head` having quit).
    let (reader, writer) = std::io::pipe().expect("pipe");
    drop(reader);
    let status = bin()
        .args(["map".as_ref(), "inspect".as_ref(), map.as_os_str()])
        .stdout(writer)
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn")
        .wait_with_output()
        .expect("wait");
    assert_eq!(status.status.code(), Some(0), "{}", stderr(&status));
    assert!(!stderr(&status).contains("panicked"), "{}", stderr(&status));
}

// --- On a development site (../shared) ---

fn site_replay(fx: &Path, map: &Path, out: &Path, config: &Path) -> Command {
    let mut c = bin();
    c.arg("replay")
        .arg("--map")
        .arg(map)
        .arg("--flight")
        .arg(fx.join("flights/change"))
        .arg("--rig")
        .arg(fx.join("rig.toml"))
        .arg("--config")
        .arg(config)
        .arg("--out")
        .arg(out)
        .arg("--speed")
        .arg("max");
    c
}

/// Records without the stage times (which differ from run to run).
fn comparable_records(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .expect("records")
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).expect("json line");
            if let Some(o) = v.as_object_mut() {
                o.remove("stage_ms");
            }
            v
        })
        .collect()
}

fn lines_in(path: &Path) -> usize {
    std::fs::read_to_string(path)
        .map(|s| s.lines().count())
        .unwrap_or(0)
}

#[test]
fn the_same_flight_gives_the_same_records_whatever_the_worker_count() {
    let fx = mapdelta_testdata::require_shared!("fixtures/chimney");
    let t = tempfile::tempdir().expect("tempdir");
    let map = build_site_map(&fx, &t.path().join("site.mdm"));
    let base = std::fs::read_to_string(root().join("config/mapdelta.toml")).expect("config");
    let mut records = Vec::new();
    for workers in [1, 2] {
        let config = t.path().join(format!("workers{workers}.toml"));
        let text = base.replace(
            "compute_workers = 1",
            &format!("compute_workers = {workers}"),
        );
        assert!(text.contains(&format!("compute_workers = {workers}")));
        std::fs::write(&config, text).expect("write");
        let out = t.path().join(format!("workers{workers}.jsonl"));
        let o = site_replay(&fx, &map, &out, &config)
            .output()
            .expect("replay");
        assert!(o.status.success(), "{}", stderr(&o));
        let r = comparable_records(&out);
        let frames: Vec<u64> = r.iter().filter_map(|v| v["frame"].as_u64()).collect();
        assert!(
            frames.windows(2).all(|w| w[0] <= w[1]),
            "records in frame order: {frames:?}"
        );
        records.push(r);
    }
    assert!(!records[0].is_empty(), "the change flight has detections");
    assert_eq!(records[0], records[1], "1 and 2 workers differ");
}

#[cfg(unix)]
#[test]
fn an_interrupted_replay_keeps_every_finished_frame() {
    let fx = mapdelta_testdata::require_shared!("fixtures/chimney");
    let t = tempfile::tempdir().expect("tempdir");
    let map = build_site_map(&fx, &t.path().join("site.mdm"));
    let config = root().join("config/mapdelta.toml");
    for signal in ["KILL", "TERM"] {
        let out = t.path().join(format!("{signal}.jsonl"));
        let partial = t.path().join(format!("{signal}.jsonl.partial"));
        std::fs::write(&out, "previous\n").expect("write");
        let child = site_replay(&fx, &map, &out, &config)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn");
        // Wait until a frame with detections is written, then signal.
        let start = Instant::now();
        while lines_in(&partial) == 0 {
            assert!(
                start.elapsed() < Duration::from_secs(300),
                "no frame written within 300 s"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        let seen = lines_in(&partial);
        kill(signal, child.id());
        let o = child.wait_with_output().expect("wait");
        let e = stderr(&o);
        assert!(!e.contains("panicked"), "{e}");
        match signal {
            "KILL" => {
                // Killed at once: the previous output is intact, the finished frames are in
                // the partial file.
                assert_eq!(std::fs::read_to_string(&out).expect("out"), "previous\n");
                assert!(lines_in(&partial) >= seen);
                for line in std::fs::read_to_string(&partial).expect("partial").lines() {
                    serde_json::from_str::<serde_json::Value>(line)
                        .unwrap_or_else(|err| panic!("torn line {line:?}: {err}"));
                }
            }
            _ => {
                // Stopped cleanly: what was read is finished and put in place.
                assert_eq!(o.status.code(), Some(1), "{e}");
                assert!(e.contains("interrupted by SIGTERM"), "{e}");
                assert!(!partial.exists());
                let records = comparable_records(&out);
                assert!(records.len() >= seen, "{} < {seen}", records.len());
                assert!(
                    records
                        .iter()
                        .any(|r| r["type"] == "change" && r["final"] == true),
                    "the tracks are closed"
                );
            }
        }
    }
}
