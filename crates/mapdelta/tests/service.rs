//! `mapdelta run` end to end with real parts: the PX4 telemetry of a recorded flight streamed
//! over UDP in real time by a pymavlink peer, its frames copied into the watched camera folder
//! at their trigger times, the journal and the JSON-lines output read back, systemd's notify
//! protocol received on a real datagram socket.

mod common;

use std::collections::BTreeMap;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use common::{bin, build_site_map, free_udp_port, json_lines, kill, root, small_map};

/// The real-time tests run one at a time: two flights streamed at once on a 2-core machine
/// would make each other drop frames for overload.
static REAL_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    REAL_TIME.lock().unwrap_or_else(|p| p.into_inner())
}

struct Live {
    child: Child,
    stderr: PathBuf,
    jsonl: PathBuf,
    journal: PathBuf,
    camera: PathBuf,
    port: u16,
}

/// Starts `mapdelta run` with the shipped config and the site's map and rig, everything else
/// in `dir`, set through MAPDELTA_<SECTION>__<KEY> overrides.
fn start_service(
    fx: &Path,
    map: &Path,
    dir: &Path,
    notify: Option<&Path>,
    env: &[(&str, &str)],
) -> Live {
    let camera = dir.join("camera");
    std::fs::create_dir_all(&camera).expect("mkdir");
    let state = dir.join("state");
    let jsonl = dir.join("run.jsonl");
    let stderr = dir.join("service.log");
    let port = free_udp_port();
    let mut cmd = bin();
    cmd.arg("run")
        .arg("--config")
        .arg(root().join("config/mapdelta.toml"))
        .env("MAPDELTA_SERVICE__MAP", map)
        .env("MAPDELTA_SERVICE__RIG", fx.join("rig.toml"))
        .env("MAPDELTA_SERVICE__STATE_DIR", &state)
        .env(
            "MAPDELTA_CAMERA__SOURCE",
            format!("dir:{}", camera.display()),
        )
        .env("MAPDELTA_MAVLINK__URL", format!("udpin:127.0.0.1:{port}"))
        .env("MAPDELTA_OUTPUT__JSONL", &jsonl)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&stderr).expect("log file"));
    if let Some(sock) = notify {
        cmd.env("NOTIFY_SOCKET", sock);
    }
    cmd.envs(env.iter().copied());
    let child = cmd.spawn().expect("spawn mapdelta run");
    let live = Live {
        child,
        stderr,
        jsonl,
        journal: state.join("journal"),
        camera,
        port,
    };
    wait_for(
        &live,
        "watching the camera folder",
        Duration::from_secs(120),
    );
    live
}

fn log(live: &Live) -> String {
    std::fs::read_to_string(&live.stderr).unwrap_or_default()
}

fn wait_for(live: &Live, line: &str, limit: Duration) {
    let start = Instant::now();
    while !log(live).contains(line) {
        assert!(
            start.elapsed() < limit,
            "no {line:?} within {limit:?}:\n{}",
            log(live)
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn frame_outcomes(path: &Path) -> Vec<serde_json::Value> {
    json_lines(path)
        .into_iter()
        .filter(|v| v["type"] == "frame")
        .collect()
}

/// Detection boxes by frame.
fn boxes(records: &[serde_json::Value]) -> BTreeMap<u64, Vec<[f64; 4]>> {
    let mut out: BTreeMap<u64, Vec<[f64; 4]>> = BTreeMap::new();
    for r in records.iter().filter(|r| r["type"] == "detection") {
        let b: Vec<f64> = r["bbox"]
            .as_array()
            .expect("bbox")
            .iter()
            .map(|v| v.as_f64().expect("number"))
            .collect();
        out.entry(r["frame"].as_u64().expect("frame"))
            .or_default()
            .push([b[0], b[1], b[2], b[3]]);
    }
    out
}

fn iou(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let area = |r: &[f64; 4]| (r[2] - r[0]) * (r[3] - r[1]);
    inter / (area(a) + area(b) - inter)
}

/// Receives systemd notifications on a datagram socket at `path` (until STOPPING=1 or four
/// minutes), with their arrival times.
fn collect_notices(path: &Path) -> std::thread::JoinHandle<Vec<(Instant, String)>> {
    let sock = UnixDatagram::bind(path).expect("notify socket");
    sock.set_read_timeout(Some(Duration::from_millis(200)))
        .expect("timeout");
    std::thread::Builder::new()
        .name("notify-socket".into())
        .spawn(move || {
            let mut got = Vec::new();
            let mut buf = [0u8; 4096];
            let start = Instant::now();
            while start.elapsed() < Duration::from_secs(240) {
                if let Ok(n) = sock.recv(&mut buf) {
                    let msg = String::from_utf8_lossy(&buf[..n]).into_owned();
                    let stop = msg.contains("STOPPING=1");
                    got.push((Instant::now(), msg));
                    if stop {
                        break;
                    }
                }
            }
            got
        })
        .expect("spawn the notify thread")
}

fn play(flight: &Path, live: &Live, extra: &[&str]) {
    let player = std::process::Command::new("python3")
        .arg(root().join("scripts/peers/mav_tlog_player.py"))
        .arg("--flight")
        .arg(flight)
        .arg("--target")
        .arg(format!("127.0.0.1:{}", live.port))
        .arg("--camera-dir")
        .arg(&live.camera)
        .args(extra)
        .output()
        .expect("run the player");
    assert!(
        player.status.success(),
        "{}",
        String::from_utf8_lossy(&player.stderr)
    );
    println!("player: {}", String::from_utf8_lossy(&player.stdout).trim());
}

fn wait_for_outcomes(live: &Live, n: usize) {
    let deadline = Instant::now() + Duration::from_secs(120);
    while frame_outcomes(&live.jsonl).len() < n {
        assert!(
            Instant::now() < deadline,
            "{} of {n} frame outcomes:\n{}",
            frame_outcomes(&live.jsonl).len(),
            log(live)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// What a real-time test needs: its turn, the chimney site, a folder and the site's map; `None`
/// (after saying why) when `../shared` or the Python peers are missing.
struct Setup {
    _serial: std::sync::MutexGuard<'static, ()>,
    fx: PathBuf,
    t: tempfile::TempDir,
    map: PathBuf,
}

fn live_setup() -> Option<Setup> {
    let serial = one_at_a_time();
    let fx = mapdelta_testdata::shared("fixtures/chimney")?;
    if !mapdelta_testdata::python_peers() {
        return None;
    }
    let t = tempfile::tempdir().expect("tempdir");
    let map = build_site_map(&fx, &t.path().join("site.mdm"));
    Some(Setup {
        _serial: serial,
        fx,
        t,
        map,
    })
}

#[test]
fn a_ten_second_link_loss_drops_frames_by_reason_and_the_service_goes_on() {
    let Some(setup) = live_setup() else { return };
    let (fx, t, map) = (&setup.fx, &setup.t, &setup.map);
    let sock_path = t.path().join("notify.sock");
    let notices = collect_notices(&sock_path);
    // A watchdog of 1.5 s: fed every 0.5 s while healthy.
    let mut live = start_service(
        fx,
        map,
        t.path(),
        Some(&sock_path),
        &[("WATCHDOG_USEC", "1500000")],
    );
    let played = Instant::now();
    play(
        &fx.join("flights/change"),
        &live,
        &["--pause-at", "8", "--pause-for", "10"],
    );
    wait_for_outcomes(&live, 12);
    kill("TERM", live.child.id());
    let status = live.child.wait().expect("wait");
    assert_eq!(status.code(), Some(0), "{}", log(&live));

    let outcomes = frame_outcomes(&live.jsonl);
    let dropped: Vec<&serde_json::Value> = outcomes
        .iter()
        .filter(|o| o["outcome"] == "dropped")
        .collect();
    let processed: Vec<u64> = outcomes
        .iter()
        .filter(|o| o["outcome"] == "processed")
        .filter_map(|o| o["frame"].as_u64())
        .collect();
    println!("dropped {dropped:?}\nprocessed {processed:?}");
    assert!(
        dropped.len() >= 3,
        "frames in the 10 s gap are dropped: {outcomes:?}"
    );
    for d in &dropped {
        let reason = d["reason"].as_str().unwrap_or_default();
        assert!(
            [
                "no_pose",
                "gap",
                "too_far_extrapolation",
                "trigger_not_seen",
                "no_fix_info",
                "no_clock"
            ]
            .contains(&reason),
            "a pose reason: {d}"
        );
    }
    assert!(
        processed.iter().any(|&f| f >= 9),
        "frames after the link came back are processed: {processed:?}"
    );
    // The watchdog was fed all along, through the silent 10 s too.
    let notices = notices.join().expect("notify thread");
    let fed: Vec<f64> = notices
        .iter()
        .filter(|(_, m)| m.contains("WATCHDOG=1"))
        .map(|(at, _)| at.saturating_duration_since(played).as_secs_f64())
        .collect();
    let in_gap = fed.iter().filter(|&&s| (9.0..17.0).contains(&s)).count();
    assert!(
        in_gap >= 10,
        "watchdog fed {in_gap} times in the gap: {fed:?}"
    );
}

#[test]
fn the_service_finds_on_a_live_flight_what_replay_finds_in_its_recording() {
    let Some(setup) = live_setup() else { return };
    let (fx, t, map) = (&setup.fx, &setup.t, &setup.map);
    let flight = fx.join("flights/change");

    let reference = t.path().join("replay.jsonl");
    let o = bin()
        .arg("replay")
        .arg("--map")
        .arg(map)
        .arg("--flight")
        .arg(&flight)
        .arg("--rig")
        .arg(fx.join("rig.toml"))
        .arg("--config")
        .arg(root().join("config/mapdelta.toml"))
        .arg("--out")
        .arg(&reference)
        .arg("--speed")
        .arg("max")
        .output()
        .expect("replay");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let sock_path = t.path().join("notify.sock");
    let notices = collect_notices(&sock_path);
    let started = Instant::now();
    let mut live = start_service(fx, map, t.path(), Some(&sock_path), &[]);
    play(&flight, &live, &[]);
    wait_for_outcomes(&live, 12);
    let latency_s = started.elapsed().as_secs_f64();
    kill("TERM", live.child.id());
    let status = live.child.wait().expect("wait");
    assert_eq!(status.code(), Some(0), "{}", log(&live));
    let log_text = log(&live);
    for line in [
        "map opened and verified",
        "journal opened",
        "MAVLink link open",
        "ready:",
        "stop requested",
        "exited cleanly",
    ] {
        assert!(
            log_text.contains(line),
            "no {line:?} in the log:\n{log_text}"
        );
    }
    println!("flight streamed and every frame journaled {latency_s:.1} s after the start");

    let outcomes = frame_outcomes(&live.jsonl);
    let processed = outcomes
        .iter()
        .filter(|o| o["outcome"] == "processed")
        .count();
    assert_eq!(processed, 12, "every frame processed: {outcomes:?}");

    // The same detections as the replay of the recording.
    let run_records = json_lines(&live.jsonl);
    let (want, got) = (boxes(&json_lines(&reference)), boxes(&run_records));
    assert!(!want.is_empty(), "the change flight has detections");
    assert_eq!(
        want.keys().collect::<Vec<_>>(),
        got.keys().collect::<Vec<_>>(),
        "frames with detections"
    );
    for (frame, w) in &want {
        let g = &got[frame];
        assert_eq!(w.len(), g.len(), "frame {frame}: {w:?} vs {g:?}");
        for b in w {
            let best = g.iter().map(|c| iou(b, c)).fold(0.0, f64::max);
            assert!(best >= 0.9, "frame {frame}: {b:?} vs {g:?}");
        }
    }

    // The journal holds every line of the JSON-lines output, in order, numbered from 0.
    let journal = mapdelta_journal::read_records(&live.journal, 0).expect("journal");
    let journaled: Vec<serde_json::Value> = journal
        .iter()
        .map(|r| serde_json::from_slice(&r.payload).expect("json record"))
        .collect();
    assert_eq!(journaled, run_records);
    assert!(journal.iter().enumerate().all(|(i, r)| r.seq == i as u64));

    let notices: Vec<String> = notices
        .join()
        .expect("notify thread")
        .into_iter()
        .map(|(_, m)| m)
        .collect();
    let all = notices.join("");
    assert!(all.contains("READY=1"), "{notices:?}");
    assert!(all.contains("STATUS="), "{notices:?}");
    assert!(all.contains("STOPPING=1"), "{notices:?}");
}

#[test]
fn kill_9_at_random_points_loses_no_acknowledged_record() {
    let t = tempfile::tempdir().expect("tempdir");
    let map = small_map(t.path());
    let state = t.path().join("state");
    let camera = t.path().join("camera");
    std::fs::create_dir_all(&camera).expect("mkdir");
    let journal = state.join("journal");
    let jsonl = t.path().join("run.jsonl");
    let mut rng = 0x2545_F491_4F6C_DD1Du64;
    let mut next_frame = 0u32;
    let trials = 20;
    let started = Instant::now();
    for trial in 0..trials {
        let log_path = t.path().join(format!("trial{trial}.log"));
        let mut child = bin()
            .arg("run")
            .arg("--config")
            .arg(root().join("config/mapdelta.toml"))
            .env("MAPDELTA_SERVICE__MAP", &map)
            .env("MAPDELTA_SERVICE__RIG", root().join("config/rig.toml"))
            .env("MAPDELTA_SERVICE__STATE_DIR", &state)
            .env(
                "MAPDELTA_CAMERA__SOURCE",
                format!("dir:{}", camera.display()),
            )
            .env(
                "MAPDELTA_MAVLINK__URL",
                format!("udpin:127.0.0.1:{}", free_udp_port()),
            )
            .env("MAPDELTA_OUTPUT__JSONL", &jsonl)
            .env("MAPDELTA_CLASSIFY__ENABLED", "false")
            .env("MAPDELTA_PIPELINE__MAX_PAIR_WAIT_MS", "5")
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log_path).expect("log"))
            .spawn()
            .expect("spawn");
        let ready = Instant::now();
        while !std::fs::read_to_string(&log_path)
            .unwrap_or_default()
            .contains("watching the camera folder")
        {
            assert!(
                ready.elapsed() < Duration::from_secs(60),
                "trial {trial}: no start"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
        // Frames keep arriving (no telemetry: each is journaled as dropped) until the kill,
        // which lands 50..450 ms in.
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        let kill_at = Instant::now() + Duration::from_millis(50 + rng % 400);
        while Instant::now() < kill_at {
            std::fs::write(camera.join(format!("{next_frame:05}.jpg")), b"not decoded")
                .expect("frame");
            next_frame += 1;
            std::thread::sleep(Duration::from_millis(7));
        }
        kill("KILL", child.id());
        let _ = child.wait();

        let records = mapdelta_journal::read_records(&journal, 0).expect("journal");
        for (i, r) in records.iter().enumerate() {
            assert_eq!(
                r.seq, i as u64,
                "trial {trial}: numbered without gap or repeat"
            );
            serde_json::from_slice::<serde_json::Value>(&r.payload)
                .unwrap_or_else(|e| panic!("trial {trial}: record {i} is not whole: {e}"));
        }
        // A line in the JSON-lines output was written after its journal append returned: each
        // is acknowledged, so each must be in the journal, in order (the journal may hold a
        // record or two more: appended, then killed before the line was written).
        let acknowledged = json_lines(&jsonl);
        let mut pending = acknowledged.iter().peekable();
        for r in &records {
            let v: serde_json::Value = serde_json::from_slice(&r.payload).expect("json");
            if pending.peek() == Some(&&v) {
                pending.next();
            }
        }
        assert!(
            pending.peek().is_none(),
            "trial {trial}: an acknowledged line is not in the journal: {:?}",
            pending.peek()
        );
        let log = std::fs::read_to_string(&log_path).unwrap_or_default();
        assert!(!log.contains("panicked"), "trial {trial}:\n{log}");
        assert!(
            started.elapsed() < Duration::from_secs(240),
            "the trials take too long"
        );
    }
    let records = mapdelta_journal::read_records(&journal, 0).expect("journal");
    let dropped = records
        .iter()
        .filter(|r| {
            serde_json::from_slice::<serde_json::Value>(&r.payload)
                .is_ok_and(|v| v["outcome"] == "dropped")
        })
        .count();
    println!(
        "{trials} kill -9 trials: {} records journaled ({dropped} frame outcomes), {next_frame} frames written",
        records.len()
    );
    assert!(dropped > trials, "the service journaled frames: {dropped}");
}
