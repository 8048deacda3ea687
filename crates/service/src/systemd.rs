//! systemd's notify protocol (`Type=notify`): `READY=1` once the service can pair frames (the
//! first HEARTBEAT is in), `WATCHDOG=1` from the loop that proves frames flow, `STATUS=` with
//! rates and drops, `STOPPING=1` at the stop. Without `NOTIFY_SOCKET` (not under systemd)
//! every call does nothing.
//!
//! The watchdog is fed only while the pipeline is healthy: no frame is waiting, or a frame
//! reached the journal (processed or dropped) within `stall_timeout_s`. A service that is idle
//! (no frames arrive: the camera is off) is healthy; one whose frames stop coming out is not,
//! and systemd restarts it after `WatchdogSec`.

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mapdelta_pipeline::counters::CounterSnapshot;
use mapdelta_pipeline::runner::{RunStats, Telemetry};
use sd_notify::NotifyState;
use tokio::sync::watch;

use crate::camera::CameraStats;
use crate::run::in_flight;

fn notify(states: &[NotifyState]) {
    if let Err(e) = sd_notify::notify(states) {
        tracing::debug!(error = %e, "systemd notification not sent");
    }
}

/// Tells systemd the service is stopping.
pub fn notify_stopping() {
    notify(&[NotifyState::Stopping]);
}

/// Whether the pipeline proves it moves: nothing waits, or something finished within `stall`.
pub fn healthy(c: &CounterSnapshot, last_progress: Instant, now: Instant, stall: Duration) -> bool {
    in_flight(c) == 0 || now.saturating_duration_since(last_progress) < stall
}

/// One `STATUS=` line.
pub fn status_line(c: &CounterSnapshot, fps: f64, heartbeats: u64, camera: &CameraStats) -> String {
    let drops: Vec<String> = c
        .dropped
        .iter()
        .map(|(r, n)| format!("{} {n}", r.as_str()))
        .collect();
    format!(
        "{fps:.2} fps; frames {} in, {} processed, {} dropped{}{}; {} detections; heartbeats {heartbeats}; camera queue full {}",
        c.frames_in,
        c.processed,
        c.dropped_total(),
        if drops.is_empty() { "" } else { " (" },
        if drops.is_empty() {
            String::new()
        } else {
            format!("{})", drops.join(", "))
        },
        c.detections,
        camera.queue_full.load(Ordering::Relaxed),
    )
}

/// The health loop: readiness, the watchdog and the status, until `shutdown`.
pub async fn health_loop(
    telemetry: Arc<Telemetry>,
    stats: Arc<RunStats>,
    camera: Arc<CameraStats>,
    started: Instant,
    stall: Duration,
    ready_after: Arc<Mutex<Option<Duration>>>,
    mut shutdown: watch::Receiver<bool>,
) {
    let watchdog = sd_notify::watchdog_enabled();
    let tick = watchdog
        .map(|w| w / 3)
        .unwrap_or(Duration::from_millis(500))
        .clamp(Duration::from_millis(20), Duration::from_millis(500));
    let mut ready = false;
    let mut last_done = 0u64;
    let mut last_progress = Instant::now();
    let mut stalled_said = false;
    let mut last_status = Instant::now();
    let mut fps_from = (Instant::now(), 0u64);
    loop {
        tokio::select! {
            () = tokio::time::sleep(tick) => {}
            _ = shutdown.wait_for(|s| *s) => break,
        }
        let now = Instant::now();
        let heartbeats = telemetry.stats().heartbeats;
        if !ready && heartbeats > 0 {
            ready = true;
            let after = started.elapsed();
            if let Ok(mut r) = ready_after.lock() {
                *r = Some(after);
            }
            tracing::info!(
                after_ms = after.as_secs_f64() * 1e3,
                "ready: map, model and policy loaded, vehicle heartbeat received"
            );
            notify(&[NotifyState::Ready, NotifyState::Status("ready")]);
        }
        let c = stats.counters.snapshot();
        let done = c.processed + c.dropped_total();
        if done != last_done {
            last_done = done;
            last_progress = now;
            stalled_said = false;
        }
        if healthy(&c, last_progress, now, stall) {
            if watchdog.is_some() {
                notify(&[NotifyState::Watchdog]);
            }
        } else if !stalled_said {
            stalled_said = true;
            tracing::error!(
                waiting = in_flight(&c),
                stalled_s = now.duration_since(last_progress).as_secs_f64(),
                "the pipeline has stopped moving: the watchdog is no longer fed"
            );
        }
        if now.duration_since(last_status) >= Duration::from_secs(2) {
            let secs = now.duration_since(fps_from.0).as_secs_f64();
            let fps = if secs > 0.0 {
                c.processed.saturating_sub(fps_from.1) as f64 / secs
            } else {
                0.0
            };
            fps_from = (now, c.processed);
            last_status = now;
            let line = status_line(&c, fps, heartbeats, &camera);
            notify(&[NotifyState::Status(&line)]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mapdelta_pipeline::counters::DropReason;

    fn counters(frames_in: u64, processed: u64, dropped: u64) -> CounterSnapshot {
        let mut c = CounterSnapshot {
            frames_in,
            processed,
            ..CounterSnapshot::default()
        };
        if dropped > 0 {
            c.dropped.insert(DropReason::NoPose, dropped);
        }
        c
    }

    #[test]
    fn idle_is_healthy_and_a_stall_is_not() {
        let t0 = Instant::now();
        let stall = Duration::from_secs(30);
        let later = t0 + Duration::from_secs(120);
        // Nothing waiting: healthy however long nothing happened.
        assert!(healthy(&counters(10, 8, 2), t0, later, stall));
        // Frames waiting, progress recent: healthy.
        assert!(healthy(
            &counters(12, 8, 2),
            t0,
            t0 + Duration::from_secs(5),
            stall
        ));
        // Frames waiting and nothing finished for longer than the stall timeout.
        assert!(!healthy(&counters(12, 8, 2), t0, later, stall));
    }

    #[test]
    fn the_status_line_names_drops_by_reason() {
        let line = status_line(&counters(12, 9, 3), 0.43, 7, &CameraStats::default());
        assert!(
            line.starts_with("0.43 fps; frames 12 in, 9 processed, 3 dropped (no_pose 3)"),
            "{line}"
        );
        assert!(line.contains("heartbeats 7"), "{line}");
    }
}
