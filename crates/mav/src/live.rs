//! Live MAVLink links (`udpin:`, `udpout:`, `tcpout:`, `tcpin:`, `serial:`) through
//! `mavlink::connect_async`, yielding the same [`StampedMessage`]s as the `.tlog` reader, stamped
//! with the companion computer's clock (UNIX µs at receipt).
//!
//! The link also speaks for the companion computer: it sends a HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER)
//! and a TIMESYNC request every [`LinkConfig::timesync_interval_ms`] (the answers feed the
//! clock estimate) and answers the vehicle's own TIMESYNC requests. Frames with a bad CRC or an
//! unknown id are dropped by the `mavlink` crate's framer before we see them; lost packets still
//! show as sequence-number gaps in [`LinkStats::sequence_gaps`].

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use mavlink::dialects::common::{
    MavAutopilot, MavMessage, MavModeFlag, MavState, MavType, HEARTBEAT_DATA, TIMESYNC_DATA,
};
use mavlink::{AsyncMavConnection, MAVLinkMessageRaw, MavHeader};
use serde::{Deserialize, Serialize};
use tokio::sync::{mpsc, watch};

use crate::frame;
use crate::ingest::TelemetryState;
use crate::message::{Origin, StampedMessage};
use crate::tlog::TlogWriter;

/// Link settings.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkConfig {
    /// MAVLink address, e.g. `udpin:0.0.0.0:14540`, `tcpout:10.0.0.2:5760`,
    /// `serial:/dev/ttyS1:921600`.
    pub url: String,
    /// Our system id.
    pub system_id: u8,
    /// Our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER).
    pub component_id: u8,
    /// Period of our HEARTBEAT and TIMESYNC request; 0 disables both.
    pub timesync_interval_ms: u64,
    /// Answer the vehicle's TIMESYNC requests.
    pub answer_timesync: bool,
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self {
            url: "udpin:0.0.0.0:14540".into(),
            system_id: 1,
            component_id: 191,
            timesync_interval_ms: 1000,
            answer_timesync: true,
        }
    }
}

/// A link failure.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// Connecting failed (bad address or I/O).
    #[error("cannot connect to {url}: {source}")]
    Connect {
        /// Address.
        url: String,
        /// Cause.
        source: std::io::Error,
    },
    /// Receiving failed (e.g. the TCP peer closed).
    #[error("{url}: receive failed: {reason}")]
    Recv {
        /// Address.
        url: String,
        /// Cause.
        reason: String,
    },
    /// Sending failed.
    #[error("{url}: send failed: {reason}")]
    Send {
        /// Address.
        url: String,
        /// Cause.
        reason: String,
    },
}

/// Counters of a link.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct LinkStats {
    /// Frames received and decoded.
    pub received: u64,
    /// Frames that passed the crate's CRC check but did not decode.
    pub undecodable: u64,
    /// Sequence-number gaps per sender (lost or corrupted packets).
    pub sequence_gaps: u64,
    /// Messages not forwarded because the consumer's queue was full (ingest never blocks).
    pub forward_dropped: u64,
    /// TIMESYNC requests sent.
    pub timesync_sent: u64,
    /// Vehicle TIMESYNC requests answered.
    pub timesync_answered: u64,
    /// `.tlog` writes that failed (recording is then stopped).
    pub tlog_errors: u64,
    /// Send failures (counted, not fatal).
    pub send_errors: u64,
}

/// Now on the companion clock, UNIX µs.
pub fn now_unix_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_micros()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}

/// Where a link's messages go (the telemetry state the pairing reads).
pub trait MessageSink: Send + Sync {
    /// One received message (must not block for long: the link waits for it).
    fn message(&self, m: &StampedMessage);
}

impl MessageSink for Mutex<TelemetryState> {
    fn message(&self, m: &StampedMessage) {
        self.lock().unwrap_or_else(|p| p.into_inner()).handle(m);
    }
}

/// A connected link.
pub struct LiveLink {
    cfg: LinkConfig,
    conn: Arc<mavlink::AsyncConnection<MavMessage>>,
    last_seq: HashMap<(u32, u8), u8>,
    stats: LinkStats,
}

impl LiveLink {
    /// Connect (for `udpin:` this binds and waits for packets; for `tcpout:` it connects).
    pub async fn connect(cfg: LinkConfig) -> Result<Self, LinkError> {
        let mut conn = mavlink::connect_async::<MavMessage>(&cfg.url)
            .await
            .map_err(|source| LinkError::Connect {
                url: cfg.url.clone(),
                source,
            })?;
        conn.set_allow_recv_any_version(true);
        Ok(Self {
            cfg,
            conn: Arc::new(conn),
            last_seq: HashMap::new(),
            stats: LinkStats::default(),
        })
    }

    /// Counters.
    pub fn stats(&self) -> LinkStats {
        self.stats
    }

    /// The next message, stamped on receipt.
    pub async fn recv(&mut self) -> Result<StampedMessage, LinkError> {
        loop {
            let raw = self.conn.recv_raw().await.map_err(|e| LinkError::Recv {
                url: self.cfg.url.clone(),
                reason: e.to_string(),
            })?;
            let recv_unix_us = now_unix_us();
            let bytes = match &raw {
                MAVLinkMessageRaw::V1(m) => m.raw_bytes(),
                MAVLinkMessageRaw::V2(m) => m.raw_bytes(),
            };
            match frame::decode_frame(bytes) {
                Ok(d) => {
                    let key = (d.header.system_id, d.header.component_id);
                    if let Some(prev) = self.last_seq.insert(key, d.header.sequence) {
                        if d.header.sequence != prev.wrapping_add(1) {
                            self.stats.sequence_gaps += 1;
                        }
                    }
                    self.stats.received += 1;
                    return Ok(StampedMessage {
                        recv_unix_us,
                        header: d.header,
                        version: d.version,
                        message: d.message,
                        origin: Origin::Live,
                    });
                }
                Err(e) => {
                    self.stats.undecodable += 1;
                    tracing::debug!(url = %self.cfg.url, error = %e, "undecodable frame");
                }
            }
        }
    }

    /// Send a message with our system/component id.
    pub async fn send(&self, message: &MavMessage) -> Result<(), LinkError> {
        send_message(&self.conn, &self.cfg, message).await
    }

    async fn send_counted(&mut self, message: &MavMessage) {
        if let Err(e) = self.send(message).await {
            self.stats.send_errors += 1;
            tracing::debug!(error = %e, "send failed");
        }
    }

    async fn answer_timesync(&mut self, m: &StampedMessage) {
        if let MavMessage::TIMESYNC(t) = &m.message {
            if t.tc1 == 0 && self.cfg.answer_timesync {
                let now_ns = i64::try_from(now_unix_us())
                    .unwrap_or(i64::MAX)
                    .saturating_mul(1000);
                let answer = MavMessage::TIMESYNC(TIMESYNC_DATA {
                    tc1: now_ns,
                    ts1: t.ts1,
                    target_system: u8::try_from(m.header.system_id).unwrap_or(0),
                    target_component: m.header.component_id,
                });
                self.send_counted(&answer).await;
                self.stats.timesync_answered += 1;
            }
        }
    }

    /// Run the link until `shutdown` turns true or the link fails: every message goes to the
    /// `.tlog` recorder (if any), then into `state` (a `Mutex<TelemetryState>` or any other
    /// [`MessageSink`]), then (non-blocking, drops counted) to `forward`. Returns the counters
    /// and the error that ended it, if any.
    pub async fn run(
        mut self,
        state: Arc<dyn MessageSink>,
        mut recorder: Option<TlogWriter<std::io::BufWriter<std::fs::File>>>,
        forward: Option<mpsc::Sender<StampedMessage>>,
        mut shutdown: watch::Receiver<bool>,
    ) -> (LinkStats, Option<LinkError>) {
        let (stop_ticker, mut stop) = watch::channel(false);
        let ticker = (self.cfg.timesync_interval_ms > 0).then(|| {
            let conn = Arc::clone(&self.conn);
            let cfg = self.cfg.clone();
            tokio::spawn(async move {
                let mut sent = (0u64, 0u64);
                let mut ticker =
                    tokio::time::interval(Duration::from_millis(cfg.timesync_interval_ms));
                ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
                loop {
                    tokio::select! {
                        changed = stop.changed() => {
                            if changed.is_err() || *stop.borrow() {
                                break;
                            }
                        }
                        _ = ticker.tick() => {
                            let errors = send_heartbeat_and_timesync(&conn, &cfg).await;
                            sent.0 += 1;
                            sent.1 += errors;
                        }
                    }
                }
                sent
            })
        });
        let mut failure = None;
        loop {
            let received = tokio::select! {
                changed = shutdown.changed() => {
                    if changed.is_err() || *shutdown.borrow() {
                        break;
                    }
                    continue;
                }
                received = self.recv() => received,
            };
            let m = match received {
                Ok(m) => m,
                Err(e) => {
                    failure = Some(e);
                    break;
                }
            };
            if let Some(w) = recorder.as_mut() {
                if let Err(e) = w.write_stamped(&m) {
                    self.stats.tlog_errors += 1;
                    tracing::warn!(error = %e, "tlog recording stopped");
                    recorder = None;
                }
            }
            state.message(&m);
            self.answer_timesync(&m).await;
            if let Some(tx) = forward.as_ref() {
                if tx.try_send(m).is_err() {
                    self.stats.forward_dropped += 1;
                }
            }
        }
        if let Some(task) = ticker {
            // The ticker stops at its next select; nothing else holds it up.
            let _ = stop_ticker.send(true);
            if let Ok((sent, errors)) = task.await {
                self.stats.timesync_sent += sent;
                self.stats.send_errors += errors;
            }
        }
        if let Some(w) = recorder.as_mut() {
            if w.flush().is_err() {
                self.stats.tlog_errors += 1;
            }
        }
        (self.stats, failure)
    }
}

async fn send_message(
    conn: &mavlink::AsyncConnection<MavMessage>,
    cfg: &LinkConfig,
    message: &MavMessage,
) -> Result<(), LinkError> {
    let header = MavHeader {
        system_id: u32::from(cfg.system_id),
        component_id: cfg.component_id,
        sequence: 0,
    };
    conn.send(&header, message)
        .await
        .map(|_| ())
        .map_err(|e| LinkError::Send {
            url: cfg.url.clone(),
            reason: e.to_string(),
        })
}

/// Send our HEARTBEAT and a TIMESYNC request (`ts1` = companion clock in ns); returns the
/// number of failed sends.
async fn send_heartbeat_and_timesync(
    conn: &mavlink::AsyncConnection<MavMessage>,
    cfg: &LinkConfig,
) -> u64 {
    let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    });
    let ts1 = i64::try_from(now_unix_us())
        .unwrap_or(i64::MAX)
        .saturating_mul(1000);
    let req = MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1: 0,
        ts1,
        target_system: 0,
        target_component: 0,
    });
    let mut errors = 0;
    for m in [hb, req] {
        if let Err(e) = send_message(conn, cfg, &m).await {
            errors += 1;
            tracing::debug!(error = %e, "send failed");
        }
    }
    errors
}
