//! A live `tcpout:` link against a TCP peer that replays the fixture flight's frames (without
//! the tlog stamps), one of them with a corrupted CRC: the link yields every other message,
//! counts the loss as a sequence gap, and the telemetry state pairs every frame. Every await is
//! under a timeout.

mod common;

use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::*;
use mapdelta_mav::ingest::{read_frames_csv, IngestConfig, TelemetryState};
use mapdelta_mav::live::{LinkConfig, LiveLink};
use tokio::io::AsyncWriteExt;
use tokio::time::timeout;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tcpout_link_yields_stamped_messages_and_counts_a_corrupted_frame() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let bytes = std::fs::read(flight_dir("change").join("flight.tlog")).expect("flight.tlog");
    let offs = record_offsets(&bytes);
    let mut frames = Vec::new();
    for (i, &o) in offs.iter().enumerate() {
        let end = offs.get(i + 1).copied().unwrap_or(bytes.len());
        let mut frame = bytes[o + 8..end].to_vec();
        if i == 1000 {
            let last = frame.len() - 1;
            frame[last] ^= 0xFF; // CRC byte
        }
        frames.push(frame);
    }
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let port = listener.local_addr().expect("addr").port();
    let server = tokio::spawn(async move {
        let (mut sock, _) = listener.accept().await.expect("accept");
        for f in &frames {
            sock.write_all(f).await.expect("write");
        }
        sock.flush().await.expect("flush");
        // Keep the connection open until the client has read everything.
        tokio::time::sleep(Duration::from_secs(2)).await;
    });

    let mut link = timeout(
        Duration::from_secs(10),
        LiveLink::connect(LinkConfig {
            url: format!("tcpout:127.0.0.1:{port}"),
            timesync_interval_ms: 0,
            ..LinkConfig::default()
        }),
    )
    .await
    .expect("connect timed out")
    .expect("connect");
    let state = Arc::new(Mutex::new(TelemetryState::new(
        IngestConfig::default(),
        origin(),
    )));
    let before = mapdelta_mav::live::now_unix_us();
    for _ in 0..offs.len() - 1 {
        let m = timeout(Duration::from_secs(10), link.recv())
            .await
            .expect("recv timed out")
            .expect("recv");
        assert!(m.recv_unix_us >= before, "stamped with the companion clock");
        state.lock().expect("state").handle(&m);
    }
    let stats = link.stats();
    assert_eq!(stats.received, offs.len() as u64 - 1);
    assert_eq!(stats.sequence_gaps, 1, "{stats:?}");
    timeout(Duration::from_secs(10), server)
        .await
        .expect("server")
        .expect("server task");

    let state = state.lock().expect("state");
    let rig = fixture_rig();
    let rows = read_frames_csv(&flight_dir("change").join("frames.csv")).expect("csv");
    for r in &rows {
        state.pair_frame(r.seq, r.time_usec, &rig).expect("paired");
    }
}
