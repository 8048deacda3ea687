//! Hostile streams: bad CRCs, truncated packets, unknown ids, duplicated and out-of-order stamps,
//! garbage between records, a vehicle reboot mid-log, a log cut mid-record, random damage.
//! Everything is counted and reported with its byte offset; nothing panics; good records around
//! the damage are still read.

mod common;

use common::*;
use mapdelta_mav::buffer::PoseReject;
use mapdelta_mav::dialect::{
    GpsFixType, MavMessage, ATTITUDE_QUATERNION_DATA, CAMERA_TRIGGER_DATA,
    GLOBAL_POSITION_INT_DATA, GPS_RAW_INT_DATA, SYSTEM_TIME_DATA,
};
use mapdelta_mav::ingest::{read_frames_csv, IngestConfig, TelemetryState};
use mapdelta_mav::tlog::{TlogIssueKind, TlogReader, TlogReaderConfig, TlogWriter};
use mavlink::{MavHeader, MavlinkVersion};

fn change_tlog() -> Vec<u8> {
    std::fs::read(flight_dir("change").join("flight.tlog")).expect("flight.tlog")
}

const RECORDS: u64 = 2626;

/// Pair every frame of the change flight; returns the number paired.
fn paired_frames(state: &TelemetryState) -> usize {
    let rig = fixture_rig();
    let rows = read_frames_csv(&flight_dir("change").join("frames.csv")).expect("frames.csv");
    rows.iter()
        .filter(|r| state.pair_frame(r.seq, r.time_usec, &rig).is_ok())
        .count()
}

#[test]
fn bad_crc_is_counted_with_its_offset_and_skipped() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let mut bytes = change_tlog();
    let offs = record_offsets(&bytes);
    let victim = offs[100];
    // Flip a payload byte (stamp 8 + v2 header 10 + 1).
    bytes[victim + 19] ^= 0x5A;
    let (state, stats, issues) = ingest_bytes(&bytes);
    assert_eq!(stats.bad_crc, 1);
    assert_eq!(stats.messages, RECORDS - 1);
    assert_eq!(
        stats.resyncs, 0,
        "header length trusted: next record is intact"
    );
    assert!(matches!(issues[0].kind, TlogIssueKind::BadCrc { .. }));
    assert_eq!(issues[0].offset, victim as u64);
    assert_eq!(paired_frames(&state), 12);
}

#[test]
fn truncated_packet_inside_the_log_resyncs_to_the_next_record() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let bytes = change_tlog();
    let offs = record_offsets(&bytes);
    let (a, b) = (offs[500], offs[501]);
    // Record 500 loses the last 7 bytes of its frame; record 501 follows immediately.
    let mut damaged = bytes[..b - 7].to_vec();
    damaged.extend_from_slice(&bytes[b..]);
    let (state, stats, issues) = ingest_bytes(&damaged);
    assert_eq!(stats.bad_crc, 1, "{issues:?}");
    assert_eq!(stats.resyncs, 1, "{issues:?}");
    // The cut record and nothing else is lost.
    assert_eq!(stats.messages, RECORDS - 1, "{issues:?}");
    assert_eq!(issues[0].offset, a as u64);
    assert_eq!(paired_frames(&state), 12);
}

#[test]
fn garbage_between_records_is_skipped_exactly() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let bytes = change_tlog();
    let offs = record_offsets(&bytes);
    let at = offs[42];
    let mut damaged = bytes[..at].to_vec();
    // Garbage that contains start markers and bytes that look like stamps.
    let garbage: Vec<u8> = (0..97u32)
        .map(|i| [0xFD, 0xFE, 0x00, 0x17][(i % 4) as usize] ^ (i as u8))
        .collect();
    damaged.extend_from_slice(&garbage);
    damaged.extend_from_slice(&bytes[at..]);
    let (_, stats, issues) = ingest_bytes(&damaged);
    assert_eq!(stats.messages, RECORDS, "{issues:?}");
    assert_eq!(stats.resyncs, 1);
    assert_eq!(stats.bytes_skipped, garbage.len() as u64);
    assert_eq!(issues.last().map(|i| i.offset), Some(at as u64));
}

#[test]
fn unknown_message_ids_are_skipped_by_length() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let bytes = change_tlog();
    let offs = record_offsets(&bytes);
    let at = offs[7];
    // A v2 frame with message id 0xABCDE (not in common), 5-byte payload, arbitrary CRC.
    let stamp = u64::from_be_bytes(bytes[at..at + 8].try_into().expect("8 bytes"));
    let mut rec = stamp.to_be_bytes().to_vec();
    rec.extend_from_slice(&[
        0xFD, 5, 0, 0, 9, 1, 1, 0xDE, 0xBC, 0x0A, 1, 2, 3, 4, 5, 0x12, 0x34,
    ]);
    let mut damaged = bytes[..at].to_vec();
    damaged.extend_from_slice(&rec);
    damaged.extend_from_slice(&bytes[at..]);
    let (_, stats, issues) = ingest_bytes(&damaged);
    assert_eq!(stats.unknown_message, 1);
    assert_eq!(stats.messages, RECORDS);
    assert_eq!(stats.resyncs, 0);
    assert_eq!(
        issues
            .iter()
            .find(|i| matches!(
                i.kind,
                TlogIssueKind::UnknownMessage {
                    message_id: 0xABCDE
                }
            ))
            .map(|i| i.offset),
        Some(at as u64)
    );
}

#[test]
fn duplicated_and_out_of_order_records_do_not_change_the_poses() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let bytes = change_tlog();
    let offs = record_offsets(&bytes);
    let rec = |i: usize| &bytes[offs[i]..offs.get(i + 1).copied().unwrap_or(bytes.len())];
    let mut damaged = Vec::new();
    for i in 0..offs.len() {
        match i {
            // Swap 300 and 301, duplicate 900.
            300 => damaged.extend_from_slice(rec(301)),
            301 => damaged.extend_from_slice(rec(300)),
            900 => {
                damaged.extend_from_slice(rec(900));
                damaged.extend_from_slice(rec(900));
            }
            _ => damaged.extend_from_slice(rec(i)),
        }
    }
    let (clean_state, _, _) = ingest_bytes(&bytes);
    let (state, stats, _) = ingest_bytes(&damaged);
    assert_eq!(stats.messages, RECORDS + 1);
    assert!(stats.stamp_backwards >= 1);
    assert!(stats.stamp_duplicates >= 1);
    assert!(state.buffer().stats().duplicates >= 1 || state.buffer().stats().out_of_order >= 1);
    let rig = fixture_rig();
    for r in read_frames_csv(&flight_dir("change").join("frames.csv")).expect("csv") {
        let a = clean_state
            .pair_frame(r.seq, r.time_usec, &rig)
            .expect("clean");
        let b = state.pair_frame(r.seq, r.time_usec, &rig).expect("damaged");
        assert!((a.camera.center_enu_m - b.camera.center_enu_m).norm() < 1e-12);
    }
}

#[test]
fn log_cut_mid_record_reports_the_record_offset() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let bytes = change_tlog();
    let offs = record_offsets(&bytes);
    for (cut_record, into) in [(2000usize, 3usize), (2000, 8), (2000, 12), (2625, 20)] {
        let cut = offs[cut_record] + into;
        let (_, stats, issues) = ingest_bytes(&bytes[..cut]);
        assert_eq!(stats.truncated, 1, "cut at {cut}");
        assert_eq!(stats.messages, cut_record as u64);
        let last = issues.last().expect("issue");
        assert_eq!(last.offset, offs[cut_record] as u64);
        assert!(matches!(last.kind, TlogIssueKind::Truncated { .. }));
    }
}

#[test]
fn random_damage_never_panics_and_is_accounted() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let clean = change_tlog();
    let mut seed = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        seed
    };
    for _ in 0..40 {
        let mut bytes = clean.clone();
        for _ in 0..(next() % 20) {
            let i = (next() as usize) % bytes.len();
            bytes[i] = next() as u8;
        }
        let cut = bytes.len() - (next() as usize % 300);
        bytes.truncate(cut);
        let (state, stats, _) = ingest_bytes(&bytes);
        assert!(stats.messages <= RECORDS + 5);
        // Every yielded frame passed its CRC; at least most of the log survives.
        assert!(stats.messages > RECORDS / 2, "{stats:?}");
        let _ = paired_frames(&state);
    }
}

// ---- a synthetic PX4-like stream with a reboot in the middle ----

const OFF1_US: u64 = 1_717_000_000_000_000;
const OFF2_US: u64 = 1_717_000_900_000_000;

fn write_segment(
    w: &mut TlogWriter<&mut Vec<u8>>,
    seq: &mut u8,
    boot_offset_us: u64,
    boot_ms_range: std::ops::Range<u32>,
    trigger_seqs: &[u32],
) {
    let mut send = |w: &mut TlogWriter<&mut Vec<u8>>, stamp: u64, m: MavMessage| {
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: *seq,
        };
        *seq = seq.wrapping_add(1);
        w.write_message(stamp, MavlinkVersion::V2, h, &m)
            .expect("write");
    };
    let (lat0, lon0) = (302_862_000i32, -977_365_000i32);
    for (k, boot_ms) in boot_ms_range.clone().step_by(20).enumerate() {
        let stamp = boot_offset_us + u64::from(boot_ms) * 1000 + 3000;
        if k % 50 == 0 {
            send(
                w,
                stamp,
                MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA {
                    time_unix_usec: boot_offset_us + u64::from(boot_ms) * 1000,
                    time_boot_ms: boot_ms,
                }),
            );
        }
        send(
            w,
            stamp,
            MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                time_boot_ms: boot_ms,
                q1: 1.0,
                ..ATTITUDE_QUATERNION_DATA::DEFAULT
            }),
        );
        // Moving north at 1 m/s: boot time in s * 1 m = lat offset.
        let north_m = f64::from(boot_ms) / 1000.0;
        send(
            w,
            stamp,
            MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                time_boot_ms: boot_ms,
                lat: lat0 + (north_m / 111_000.0 * 1e7) as i32,
                lon: lon0,
                alt: 182_000,
                ..GLOBAL_POSITION_INT_DATA::DEFAULT
            }),
        );
        for (i, s) in trigger_seqs.iter().enumerate() {
            let trig_boot_us =
                u64::from(boot_ms_range.start) * 1000 + 2_000_000 + 1_000_000 * i as u64 + 7_000;
            // Sent with the first sample after the exposure.
            if trig_boot_us <= u64::from(boot_ms) * 1000
                && trig_boot_us + 20_000 > u64::from(boot_ms) * 1000
            {
                send(
                    w,
                    stamp,
                    MavMessage::CAMERA_TRIGGER(CAMERA_TRIGGER_DATA {
                        time_usec: trig_boot_us,
                        seq: *s,
                    }),
                );
            }
        }
        if k % 5 == 0 {
            send(
                w,
                stamp,
                MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
                    time_usec: u64::from(boot_ms) * 1000,
                    fix_type: GpsFixType::GPS_FIX_TYPE_RTK_FIXED,
                    lat: lat0,
                    lon: lon0,
                    alt: 182_000,
                    alt_ellipsoid: 182_000,
                    h_acc: 20,
                    v_acc: 20,
                    satellites_visible: 20,
                    ..GPS_RAW_INT_DATA::DEFAULT
                }),
            );
        }
    }
}

#[test]
fn reboot_mid_log_resets_the_clock_and_triggers() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let mut bytes = Vec::new();
    {
        let mut w = TlogWriter::new(&mut bytes, std::path::Path::new("<memory>"));
        let mut seq = 0u8;
        // Before: boot 100..110 s, triggers 0..5 (boot-stamped, PX4-like).
        write_segment(
            &mut w,
            &mut seq,
            OFF1_US,
            100_000..110_000,
            &[0, 1, 2, 3, 4],
        );
        // After the reboot: boot 5..15 s, trigger seq restarts.
        write_segment(&mut w, &mut seq, OFF2_US, 5_000..15_000, &[0, 1, 2]);
        w.flush().expect("flush");
    }
    let rig = fixture_rig();
    let mut state = TelemetryState::new(IngestConfig::default(), origin());
    let mut reader = TlogReader::with_name(
        bytes.as_slice(),
        std::path::Path::new("<memory>"),
        TlogReaderConfig::default(),
    );
    let mut paired_before = None;
    for m in reader.by_ref() {
        let m = m.expect("read");
        let before_reboot = state.clock().stats().reboots == 0;
        state.handle(&m);
        if before_reboot && state.clock().stats().reboots == 1 {
            // Just rebooted: old triggers are gone, boot times cannot be mapped yet.
            assert_eq!(
                state.pair_trigger(3, &rig),
                Err(PoseReject::TriggerNotSeen { seq: 3 })
            );
        }
        if before_reboot && paired_before.is_none() && state.pair_trigger(3, &rig).is_ok() {
            paired_before = state.pair_trigger(3, &rig).ok();
        }
    }
    assert_eq!(reader.stats().bad_crc, 0);
    assert_eq!(state.stats().reboots, 1);
    assert_eq!(state.clock().stats().reboots, 1);
    assert_eq!(
        state.clock().offset().map(|o| o.unix_minus_boot_us as u64),
        Some(OFF2_US)
    );
    // Trigger 3 of the first boot was paired at boot 105.007 s (105.007 m north).
    let before = paired_before.expect("trigger 3 before the reboot paired");
    assert_eq!(before.exposure_time_us, Some(OFF1_US + 105_007_000));
    let north_at = |north_m: f64| {
        let lat = f64::from(302_862_000i32 + (north_m / 111_000.0 * 1e7) as i32) * 1e-7;
        state
            .buffer()
            .frame()
            .enu_from_geodetic(&mapdelta_geom::geodesy::Geodetic {
                lat_deg: lat,
                lon_deg: -97.7365,
                h_ellipsoid_m: 182.0,
            })
    };
    assert!(
        (before.vehicle.position_enu_m - north_at(105.007)).norm() < 0.02,
        "{:?}",
        before.vehicle.position_enu_m
    );
    // After the reboot trigger 1 is at boot 8.007 s on the new clock.
    let after = state
        .pair_trigger(1, &rig)
        .expect("trigger 1 after the reboot");
    assert_eq!(after.exposure_time_us, Some(OFF2_US + 8_007_000));
    assert!(
        (after.vehicle.position_enu_m - north_at(8.007)).norm() < 0.02,
        "{:?}",
        after.vehicle.position_enu_m
    );
    assert_eq!(
        state.pair_trigger(4, &rig),
        Err(PoseReject::TriggerNotSeen { seq: 4 })
    );
}
