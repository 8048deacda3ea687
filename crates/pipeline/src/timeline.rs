//! The recorded timeline of a telemetry log, made safe to pace a replay by.
//!
//! A `.tlog` stamps each record with the ground station's receive time. One damaged or
//! absurd stamp (0, `u64::MAX`, a day ahead) would otherwise set the replay's time base or
//! schedule the rest of the flight years ahead, and a clock offset learnt from it would
//! mis-time every frame. [`plausible_timeline`] rewrites such stamps in place, in one pass:
//!
//! - a stamp outside [`MIN_PLAUSIBLE_UNIX_US`, `MAX_PLAUSIBLE_UNIX_US`] is an **outlier**;
//! - so is a forward jump of more than [`MAX_UNCONFIRMED_JUMP_US`] over the last accepted
//!   stamp that none of the next records confirms (a real gap in a recording, e.g. a link lost
//!   for a minute, is followed by records that continue from the new time; a single bad
//!   stamp is not);
//! - a stamp earlier than the last accepted one is **out of order**.
//!
//! Outliers and out-of-order stamps take the last accepted stamp (records before the first
//! accepted one take that one), so stamps never decrease and the pacing never waits longer
//! than the gap to the next plausible record. Both are counted ([`TimelineStats`]).

use mapdelta_mav::message::StampedMessage;

/// Earliest plausible receive stamp: 2001-09-09 (UNIX 1e9 s), µs.
pub const MIN_PLAUSIBLE_UNIX_US: u64 = 1_000_000_000_000_000;
/// Latest plausible receive stamp: 2100-01-01, µs.
pub const MAX_PLAUSIBLE_UNIX_US: u64 = 4_102_444_800_000_000;
/// A forward jump larger than this must be confirmed by the records after it, µs.
pub const MAX_UNCONFIRMED_JUMP_US: u64 = 60_000_000;
/// Records after a stamp among which one must agree with it (within the jump limit).
const CONFIRMING_RECORDS: usize = 3;

/// What [`plausible_timeline`] changed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct TimelineStats {
    /// Stamps outside the plausible range, or unconfirmed forward jumps.
    pub outliers: u64,
    /// Stamps earlier than the record before them.
    pub out_of_order: u64,
}

fn in_range(t: u64) -> bool {
    (MIN_PLAUSIBLE_UNIX_US..=MAX_PLAUSIBLE_UNIX_US).contains(&t)
}

/// Whether one of the next [`CONFIRMING_RECORDS`] in-range stamps after record `i` agrees
/// with stamp `t` (within the jump limit of it). A lone bad stamp has no such neighbour; the
/// first record before a real gap, or the first record after one, has.
fn confirmed(stamps: &[u64], i: usize, t: u64) -> bool {
    stamps[i + 1..]
        .iter()
        .copied()
        .filter(|&s| in_range(s))
        .take(CONFIRMING_RECORDS)
        .any(|s| s.abs_diff(t) <= MAX_UNCONFIRMED_JUMP_US)
}

/// Rewrites the implausible receive stamps of `messages` in place (see the module docs);
/// returns the counts.
pub fn plausible_timeline(messages: &mut [StampedMessage]) -> TimelineStats {
    let mut stamps: Vec<u64> = messages.iter().map(|m| m.recv_unix_us).collect();
    let stats = plausible_stamps(&mut stamps);
    for (m, t) in messages.iter_mut().zip(stamps) {
        m.recv_unix_us = t;
    }
    stats
}

/// [`plausible_timeline`] on bare stamps, µs.
pub fn plausible_stamps(stamps: &mut [u64]) -> TimelineStats {
    let original = stamps.to_vec();
    let mut stats = TimelineStats::default();
    let mut last: Option<u64> = None;
    let mut before_first = 0usize;
    for (i, &t) in original.iter().enumerate() {
        let accepted = match last {
            _ if !in_range(t) => None,
            // The first plausible stamp must be confirmed, unless it is the last record.
            None => (confirmed(&original, i, t) || i + 1 == original.len()).then_some(t),
            Some(l) if t < l => {
                stats.out_of_order += 1;
                stamps[i] = l;
                continue;
            }
            Some(l) if t - l > MAX_UNCONFIRMED_JUMP_US && !confirmed(&original, i, t) => None,
            Some(_) => Some(t),
        };
        match (accepted, last) {
            (Some(t), _) => last = Some(t),
            (None, Some(l)) => {
                stats.outliers += 1;
                stamps[i] = l;
            }
            (None, None) => {
                stats.outliers += 1;
                before_first += 1;
            }
        }
    }
    // Records before the first accepted stamp take it (with none accepted, all keep theirs).
    if last.is_some() {
        if let Some(&first) = stamps.get(before_first) {
            for s in stamps.iter_mut().take(before_first) {
                *s = first;
            }
        }
    }
    stats
}

#[cfg(test)]
mod tests {
    use super::*;

    const T0: u64 = 1_700_000_000_000_000;
    const S: u64 = 1_000_000;

    fn run(stamps: &[u64]) -> (Vec<u64>, TimelineStats) {
        let mut v = stamps.to_vec();
        let stats = plausible_stamps(&mut v);
        (v, stats)
    }

    #[test]
    fn a_clean_recording_is_left_alone() {
        let clean: Vec<u64> = (0..50).map(|i| T0 + i * 100_000).collect();
        let (out, stats) = run(&clean);
        assert_eq!(out, clean);
        assert_eq!(stats, TimelineStats::default());
    }

    #[test]
    fn absurd_stamps_take_the_last_plausible_one() {
        let (out, stats) = run(&[T0, T0 + S, 0, T0 + 2 * S, u64::MAX, T0 + 3 * S]);
        assert_eq!(
            out,
            [T0, T0 + S, T0 + S, T0 + 2 * S, T0 + 2 * S, T0 + 3 * S]
        );
        assert_eq!(stats.outliers, 2);
        // A stamp a day ahead that the next records do not confirm.
        let day = 86_400 * S;
        let (out, stats) = run(&[T0, T0 + day, T0 + S, T0 + 2 * S, T0 + 3 * S]);
        assert_eq!(out, [T0, T0, T0 + S, T0 + 2 * S, T0 + 3 * S]);
        assert_eq!(stats.outliers, 1);
    }

    #[test]
    fn a_bad_first_stamp_does_not_set_the_time_base() {
        let (out, stats) = run(&[0, T0 + 86_400 * S, T0, T0 + S, T0 + 2 * S, T0 + 3 * S]);
        assert_eq!(out, [T0, T0, T0, T0 + S, T0 + 2 * S, T0 + 3 * S]);
        assert_eq!(stats.outliers, 2);
    }

    #[test]
    fn a_real_gap_confirmed_by_the_records_after_it_is_kept() {
        let gap = 600 * S;
        let stamps = [
            T0,
            T0 + S,
            T0 + gap,
            T0 + gap + S,
            T0 + gap + 2 * S,
            T0 + gap + 3 * S,
        ];
        let (out, stats) = run(&stamps);
        assert_eq!(out, stamps);
        assert_eq!(stats, TimelineStats::default());
    }

    #[test]
    fn stamps_never_go_backwards() {
        let (out, stats) = run(&[T0, T0 + 2 * S, T0 + S, T0 + 3 * S]);
        assert_eq!(out, [T0, T0 + 2 * S, T0 + 2 * S, T0 + 3 * S]);
        assert_eq!(stats.out_of_order, 1);
        assert!(out.windows(2).all(|w| w[0] <= w[1]));
    }

    #[test]
    fn nothing_plausible_keeps_every_stamp() {
        let (out, stats) = run(&[0, 5, u64::MAX]);
        assert_eq!(out, [0, 5, u64::MAX]);
        assert_eq!(stats.outliers, 3);
        let (out, _) = run(&[]);
        assert!(out.is_empty());
        let (out, stats) = run(&[T0]);
        assert_eq!((out, stats), (vec![T0], TimelineStats::default()));
    }
}
