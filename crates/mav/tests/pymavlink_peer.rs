//! Real-peer tests with pymavlink (python3 + pymavlink are required: CI installs them from
//! scripts/ci/requirements.txt; a missing interpreter or package FAILS these tests):
//! * a PX4-like vehicle (scripts/peers/mav_px4_sender.py) streams over UDP to our `udpin:` link, answers
//!   our TIMESYNC requests, and we pair its CAMERA_TRIGGERs with poses against the truth it wrote;
//! * our `.tlog` writer's output is read back by pymavlink (scripts/peers/mav_tlog_check.py).
//!
//! Every await is under a timeout.

mod common;

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::*;
use mapdelta_geom::rotation::angle_between_deg;
use mapdelta_mav::clock::TimeSource;
use mapdelta_mav::ingest::{IngestConfig, TelemetryState};
use mapdelta_mav::live::{LinkConfig, LiveLink};
use mapdelta_mav::tlog::{TlogReader, TlogReaderConfig, TlogWriter};
use mavlink::{MavHeader, MavlinkVersion};
use tokio::time::timeout;

fn peers_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../scripts/peers")
}

fn free_udp_port() -> u16 {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
    s.local_addr().expect("addr").port()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn px4_like_udp_stream_is_ingested_and_triggers_pair_with_the_true_pose() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    if !mapdelta_testdata::python_peers() {
        return;
    }
    let tmp = tempfile::tempdir().expect("tempdir");
    let expected_path = tmp.path().join("expected.json");
    let recorded_path = tmp.path().join("recorded.tlog");
    let port = free_udp_port();
    let o = origin();

    let link = timeout(
        Duration::from_secs(10),
        LiveLink::connect(LinkConfig {
            url: format!("udpin:127.0.0.1:{port}"),
            timesync_interval_ms: 200,
            ..LinkConfig::default()
        }),
    )
    .await
    .expect("connect timed out")
    .expect("connect");
    let state = Arc::new(Mutex::new(TelemetryState::new(IngestConfig::default(), o)));
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let recorder = TlogWriter::create(&recorded_path).expect("recorder");
    let run = tokio::spawn(link.run(state.clone(), Some(recorder), None, stop_rx));

    let child = tokio::process::Command::new("python3")
        .arg(peers_dir().join("mav_px4_sender.py"))
        .args(["--target", &format!("127.0.0.1:{port}")])
        .arg("--rig")
        .arg(fixture_dir().join("rig.toml"))
        .args([
            "--origin",
            &format!("{},{},{}", o.lat_deg, o.lon_deg, o.h_ellipsoid_m),
        ])
        .arg("--expected")
        .arg(&expected_path)
        .args(["--duration", "4.0", "--no-system-time"])
        .kill_on_drop(true)
        .output();
    let out = timeout(Duration::from_secs(60), child)
        .await
        .expect("sender timed out")
        .expect("run python3");
    assert!(
        out.status.success(),
        "mav_px4_sender.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Let the last datagrams arrive, then stop the link.
    tokio::time::sleep(Duration::from_millis(300)).await;
    stop_tx.send(true).expect("stop");
    let (link_stats, failure) = timeout(Duration::from_secs(10), run)
        .await
        .expect("link did not stop")
        .expect("link task");
    assert!(failure.is_none(), "{failure:?}");

    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&expected_path).expect("expected.json"))
            .expect("json");
    let sent = &expected["sent"];
    let total_sent: u64 = [
        "HEARTBEAT",
        "ATTITUDE_QUATERNION",
        "GLOBAL_POSITION_INT",
        "GPS_RAW_INT",
        "CAMERA_TRIGGER",
        "TIMESYNC",
    ]
    .iter()
    .map(|k| sent[*k].as_u64().expect("count"))
    .sum();
    assert_eq!(
        link_stats.received, total_sent,
        "loopback UDP lost nothing: {link_stats:?}"
    );
    assert_eq!(link_stats.sequence_gaps, 0);
    assert!(link_stats.timesync_sent >= 10, "{link_stats:?}");
    assert!(
        sent["TIMESYNC"].as_u64().expect("n") >= 10,
        "the peer answered our TIMESYNC requests"
    );

    let state = state.lock().expect("state");
    let off = state.clock().offset().expect("clock offset");
    assert_eq!(off.source, TimeSource::Timesync, "no SYSTEM_TIME was sent");
    assert!(
        state.clock().stats().timesync_samples >= 3,
        "{:?}",
        state.clock().stats()
    );
    let rig = fixture_rig();
    let triggers = expected["triggers"].as_array().expect("triggers");
    assert!(triggers.len() >= 6);
    let (mut max_pos, mut max_rot) = (0f64, 0f64);
    for t in triggers {
        let seq = t["seq"].as_u64().expect("seq") as u32;
        let p = state
            .pair_trigger(seq, &rig)
            .unwrap_or_else(|e| panic!("trigger {seq}: {e}"));
        assert_eq!(p.time_source, Some(TimeSource::Timesync));
        let err = (p.camera.center_enu_m - vec3(&t["camera_center_enu"])).norm();
        let world_from_cam = p.camera.cam_from_world.inverse().rotation;
        let rot = angle_between_deg(&world_from_cam, &quat(&t["q_world_from_camera_wxyz"]));
        max_pos = max_pos.max(err);
        max_rot = max_rot.max(rot);
    }
    eprintln!("pymavlink peer: {} triggers, max camera centre error {:.2} mm, max rotation {:.5} deg, {link_stats:?}", triggers.len(), max_pos * 1e3, max_rot);
    // lat/lon quantisation (1e-7 deg ~ 1 cm) dominates; attitude is float32.
    assert!(max_pos < 0.012, "camera centre error {max_pos} m");
    assert!(max_rot < 0.01, "rotation error {max_rot} deg");

    // What the daemon saw was recorded: our reader gets every message back.
    let mut reader =
        TlogReader::open(&recorded_path, TlogReaderConfig::default()).expect("open recorded");
    let n = reader.by_ref().filter(|m| m.is_ok()).count() as u64;
    assert_eq!(n, link_stats.received);
    assert!(reader.issues().is_empty(), "{:?}", reader.issues());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn our_tlog_writer_output_is_read_back_by_pymavlink() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    if !mapdelta_testdata::python_peers() {
        return;
    }
    let tmp = tempfile::tempdir().expect("tempdir");
    let out_path = tmp.path().join("written.tlog");
    let expected_path = tmp.path().join("expected.json");
    // Re-record the fixture change flight message by message (decoded and re-encoded), plus
    // MAVLink v1 HEARTBEATs from another component.
    let src = std::fs::read(flight_dir("change").join("flight.tlog")).expect("flight.tlog");
    let mut reader = TlogReader::with_name(
        src.as_slice(),
        std::path::Path::new("flight.tlog"),
        TlogReaderConfig::default(),
    );
    let mut writer = TlogWriter::create(&out_path).expect("create");
    let mut counts = std::collections::BTreeMap::<String, u64>::new();
    let mut triggers = Vec::new();
    let (mut first, mut last) = (None, 0u64);
    for (i, m) in reader.by_ref().enumerate() {
        let m = m.expect("read");
        writer.write_stamped(&m).expect("write");
        *counts
            .entry(mavlink::Message::message_name(&m.message).to_string())
            .or_default() += 1;
        if let mapdelta_mav::dialect::MavMessage::CAMERA_TRIGGER(t) = &m.message {
            triggers.push(serde_json::json!([t.seq, t.time_usec]));
        }
        first.get_or_insert(m.recv_unix_us);
        last = m.recv_unix_us;
        if i % 500 == 0 {
            let hb = mapdelta_mav::dialect::MavMessage::HEARTBEAT(
                mapdelta_mav::dialect::HEARTBEAT_DATA::DEFAULT,
            );
            let h = MavHeader {
                system_id: 1,
                component_id: 191,
                sequence: (i / 500) as u8,
            };
            writer
                .write_message(m.recv_unix_us, MavlinkVersion::V1, h, &hb)
                .expect("write v1");
            *counts.entry("HEARTBEAT".into()).or_default() += 1;
        }
    }
    assert_eq!(writer.records(), 2626 + 6);
    writer.flush().expect("flush");
    drop(writer);
    // Byte-identical for the v2 records: decode + encode round-trips the fixture.
    let expected = serde_json::json!({
        "counts": counts,
        "first_stamp_us": first.expect("records"),
        "last_stamp_us": last,
        "camera_triggers": triggers,
    });
    std::fs::write(&expected_path, expected.to_string()).expect("write expected");
    let check = tokio::process::Command::new("python3")
        .arg(peers_dir().join("mav_tlog_check.py"))
        .arg(&out_path)
        .arg(&expected_path)
        .kill_on_drop(true)
        .output();
    let out = timeout(Duration::from_secs(60), check)
        .await
        .expect("pymavlink check timed out")
        .expect("run python3");
    assert!(
        out.status.success(),
        "pymavlink disagrees with our writer: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}
