//! The service's sink: every frame's outcome and records go into the journal first (each line
//! one journal record, synced by the journal's policy), then, optionally, into a JSON-lines
//! file (`[output] jsonl`). Publishing (zenoh) reads the journal, so it never sees a record
//! the journal could lose.
//!
//! Lines written per frame, in this order:
//! - `{"type":"frame","frame":N,"outcome":"processed","regions":R,...}` or
//!   `{"type":"frame","frame":N,"outcome":"dropped","reason":"no_pose","message":...}`;
//! - one `{"type":"detection",...}` per region and one `{"type":"change",...}` per changed
//!   track (the records of `replay --out`, `docs/pipeline.md`).

use std::io::Write;
use std::path::{Path, PathBuf};

use mapdelta_journal::{FsyncPolicy, Journal, JournalConfig, Recovery};
use mapdelta_pipeline::config::JournalSection;
use mapdelta_pipeline::sink::{DetectionSink, FrameResult, SinkError};
use mapdelta_pipeline::stages::FrameDrop;
use serde::Serialize;

/// A frame's outcome line.
#[derive(Debug, Serialize)]
struct FrameOutcome<'a> {
    #[serde(rename = "type")]
    kind: &'static str,
    vehicle: &'a str,
    frame: u32,
    outcome: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    regions: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    time_usec: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    reason: Option<&'static str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    message: Option<&'a str>,
}

/// The last byte of a file, if it has one.
fn last_byte(path: &Path) -> Option<u8> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = std::fs::File::open(path).ok()?;
    f.seek(SeekFrom::End(-1)).ok()?;
    let mut b = [0u8; 1];
    f.read_exact(&mut b).ok()?;
    Some(b[0])
}

/// The journal's settings from `[journal]`.
pub fn journal_config(s: &JournalSection) -> JournalConfig {
    JournalConfig {
        fsync: if s.fsync_interval_ms == 0 {
            FsyncPolicy::EveryRecord
        } else {
            FsyncPolicy::IntervalMs(s.fsync_interval_ms)
        },
        max_segment_bytes: s.max_segment_mib.saturating_mul(1 << 20),
        max_segments: s.max_segments,
    }
}

/// Journal first, then the optional JSON-lines file.
#[derive(Debug)]
pub struct JournalSink {
    journal: Journal,
    vehicle_id: String,
    jsonl: Option<(PathBuf, std::io::BufWriter<std::fs::File>)>,
    last_seq: Option<u64>,
}

impl JournalSink {
    /// Opens the journal in `dir` (recovering it) and, if given, the JSON-lines file for
    /// appending. Returns what the recovery found.
    pub fn open(
        dir: &Path,
        cfg: &JournalSection,
        vehicle_id: &str,
        jsonl: Option<&Path>,
    ) -> Result<(Self, Recovery), SinkError> {
        let (journal, recovery) =
            Journal::open(dir, journal_config(cfg)).map_err(|e| SinkError::Io {
                path: dir.to_path_buf(),
                source: std::io::Error::other(e.to_string()),
            })?;
        let jsonl = match jsonl {
            Some(p) => {
                mapdelta_files::check_replaceable(p)?;
                let f = std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(p)
                    .map_err(|source| SinkError::Io {
                        path: p.to_path_buf(),
                        source,
                    })?;
                let mut out = std::io::BufWriter::new(f);
                // A line torn by a crash is ended, so the next record starts a line of its own.
                if last_byte(p).is_some_and(|b| b != b'\n') {
                    out.write_all(b"\n").map_err(|source| SinkError::Io {
                        path: p.to_path_buf(),
                        source,
                    })?;
                }
                Some((p.to_path_buf(), out))
            }
            None => None,
        };
        Ok((
            Self {
                journal,
                vehicle_id: vehicle_id.to_string(),
                jsonl,
                last_seq: None,
            },
            recovery,
        ))
    }

    /// The sequence number of the last record appended by this sink.
    pub fn last_seq(&self) -> Option<u64> {
        self.last_seq
    }

    fn append_lines(&mut self, lines: &[String]) -> Result<(), SinkError> {
        for line in lines {
            let seq = self
                .journal
                .append(line.as_bytes())
                .map_err(|e| SinkError::Io {
                    path: self.journal.dir().to_path_buf(),
                    source: std::io::Error::other(e.to_string()),
                })?;
            self.last_seq = Some(seq);
        }
        if let Some((path, out)) = self.jsonl.as_mut() {
            let io = |source| SinkError::Io {
                path: path.clone(),
                source,
            };
            for line in lines {
                writeln!(out, "{line}").map_err(io)?;
            }
            out.flush().map_err(|source| SinkError::Io {
                path: path.clone(),
                source,
            })?;
        }
        Ok(())
    }
}

impl DetectionSink for JournalSink {
    fn frame(&mut self, result: &FrameResult) -> Result<(), SinkError> {
        let mut lines = vec![serde_json::to_string(&FrameOutcome {
            kind: "frame",
            vehicle: &self.vehicle_id,
            frame: result.seq,
            outcome: "processed",
            regions: Some(result.regions.len()),
            time_usec: result.exposure_time_us,
            reason: None,
            message: None,
        })?];
        for rec in result.records() {
            lines.push(serde_json::to_string(&rec)?);
        }
        for rec in result.change_records() {
            lines.push(serde_json::to_string(&rec)?);
        }
        self.append_lines(&lines)
    }

    fn dropped(&mut self, seq: u32, drop: &FrameDrop) -> Result<(), SinkError> {
        let line = serde_json::to_string(&FrameOutcome {
            kind: "frame",
            vehicle: &self.vehicle_id,
            frame: seq,
            outcome: "dropped",
            regions: None,
            time_usec: None,
            reason: Some(drop.reason.as_str()),
            message: Some(&drop.message),
        })?;
        self.append_lines(&[line])
    }

    fn finish(&mut self) -> Result<(), SinkError> {
        self.journal.sync().map_err(|e| SinkError::Io {
            path: self.journal.dir().to_path_buf(),
            source: std::io::Error::other(e.to_string()),
        })?;
        if let Some((path, out)) = self.jsonl.as_mut() {
            out.flush().map_err(|source| SinkError::Io {
                path: path.clone(),
                source,
            })?;
        }
        Ok(())
    }
}
