//! `udpout:` link against a UDP peer played by the test: our HEARTBEAT and TIMESYNC requests
//! arrive, the peer answers the TIMESYNC requests with its "boot clock" (the UNIX clock minus a
//! known offset), and the clock estimate must recover that offset; the link answers the peer's
//! own TIMESYNC request. Every await is under a timeout.

mod common;

use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::*;
use mapdelta_mav::clock::TimeSource;
use mapdelta_mav::dialect::{MavMessage, TIMESYNC_DATA};
use mapdelta_mav::frame::{decode_frame, encode_frame};
use mapdelta_mav::ingest::{IngestConfig, TelemetryState};
use mapdelta_mav::live::{now_unix_us, LinkConfig, LiveLink};
use mavlink::{MavHeader, MavlinkVersion};
use tokio::net::UdpSocket;
use tokio::time::timeout;

/// The peer's boot clock = UNIX - this.
const BOOT_OFFSET_US: i64 = 1_717_254_161_121_000;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn udpout_timesync_round_trips_recover_the_offset_and_requests_are_answered() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let peer = UdpSocket::bind("127.0.0.1:0").await.expect("bind");
    let port = peer.local_addr().expect("addr").port();
    let link = timeout(
        Duration::from_secs(10),
        LiveLink::connect(LinkConfig {
            url: format!("udpout:127.0.0.1:{port}"),
            timesync_interval_ms: 50,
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
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let run = tokio::spawn(link.run(state.clone(), None, None, stop_rx));

    let vehicle = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    let mut buf = [0u8; 512];
    let (mut heartbeats, mut requests, mut answered_ours) = (0, 0, false);
    let mut our_request_sent = false;
    while requests < 10 || !answered_ours {
        let (n, from) = timeout(Duration::from_secs(10), peer.recv_from(&mut buf))
            .await
            .expect("no datagram from the link")
            .expect("recv");
        let frame = decode_frame(&buf[..n]).expect("link sends valid frames");
        assert_eq!(
            (frame.header.system_id, frame.header.component_id),
            (1, 191)
        );
        match frame.message {
            MavMessage::HEARTBEAT(_) => heartbeats += 1,
            MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                requests += 1;
                // Answer like an autopilot: tc1 = our boot time in ns, ts1 echoed.
                let boot_ns = (now_unix_us() as i64 - BOOT_OFFSET_US) * 1000;
                let answer = MavMessage::TIMESYNC(TIMESYNC_DATA {
                    tc1: boot_ns,
                    ts1: t.ts1,
                    target_system: 1,
                    target_component: 191,
                });
                let mut out = Vec::new();
                encode_frame(MavlinkVersion::V2, vehicle, &answer, &mut out).expect("encode");
                timeout(Duration::from_secs(5), peer.send_to(&out, from))
                    .await
                    .expect("send timed out")
                    .expect("send");
                if !our_request_sent {
                    // Our own request to the companion: it must answer with ts1 echoed.
                    let req = MavMessage::TIMESYNC(TIMESYNC_DATA {
                        tc1: 0,
                        ts1: 4_242_000_000,
                        target_system: 0,
                        target_component: 0,
                    });
                    let mut out = Vec::new();
                    encode_frame(MavlinkVersion::V2, vehicle, &req, &mut out).expect("encode");
                    timeout(Duration::from_secs(5), peer.send_to(&out, from))
                        .await
                        .expect("send timed out")
                        .expect("send");
                    our_request_sent = true;
                }
            }
            MavMessage::TIMESYNC(t) => {
                assert_eq!(t.ts1, 4_242_000_000);
                let now_ns = now_unix_us() as i64 * 1000;
                assert!(
                    (now_ns - t.tc1).abs() < 1_000_000_000,
                    "tc1 is the companion clock"
                );
                answered_ours = true;
            }
            other => panic!("unexpected message from the link: {other:?}"),
        }
    }
    assert!(heartbeats >= 5);
    // Let the last answer be ingested, then stop.
    tokio::time::sleep(Duration::from_millis(100)).await;
    stop_tx.send(true).expect("stop");
    let (stats, failure) = timeout(Duration::from_secs(10), run)
        .await
        .expect("stop timed out")
        .expect("task");
    assert!(failure.is_none(), "{failure:?}");
    assert!(stats.timesync_answered >= 1, "{stats:?}");
    let state = state.lock().expect("state");
    let off = state.clock().offset().expect("offset");
    assert_eq!(off.source, TimeSource::Timesync);
    let err_us = (off.unix_minus_boot_us - BOOT_OFFSET_US).abs();
    assert!(err_us < 5_000, "TIMESYNC offset off by {err_us} us");
    assert!(
        state.clock().stats().timesync_samples >= 5,
        "{:?}",
        state.clock().stats()
    );
    eprintln!(
        "udpout TIMESYNC: offset error {err_us} us over {} samples",
        state.clock().stats().timesync_samples
    );
}
