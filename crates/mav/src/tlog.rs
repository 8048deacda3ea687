//! QGroundControl `.tlog` files: read and write.
//!
//! A `.tlog` is a sequence of records, each an 8-byte **big-endian** unsigned UNIX-epoch
//! microsecond stamp (when the ground station received the packet) followed by exactly one raw
//! MAVLink v1 or v2 frame. There is no file header and no record length: the frame length comes
//! from the frame's own header (see [`crate::frame`]).
//!
//! The reader never scans blindly for a start marker inside a record (the stamp's bytes can be
//! 0xFD/0xFE): it reads the stamp, then the frame whose length the header gives. Only when a record
//! is damaged (no start marker where one must be, or a bad CRC whose announced end is not followed
//! by a plausible record) does it *resynchronise*: it looks for the next offset where a whole record
//! validates (start marker after 8 bytes, complete frame, CRC good for a known message id, and a
//! stamp within [`TlogReaderConfig::resync_max_stamp_jump_us`] of the last good stamp). Every
//! problem is counted in [`TlogStats`] and kept (up to a bound) as a [`TlogIssue`] with its byte
//! offset; a damaged record never ends the read unless it is the end of the file.

use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, MavlinkVersion};

use crate::frame::{self, FrameError, MAX_FRAME_LEN, STX_V1, STX_V2};
use crate::message::{Origin, StampedMessage};

/// Bytes of a record's time stamp.
pub const STAMP_LEN: usize = 8;

/// I/O failure reading or writing a `.tlog` (damaged content is not an error: see [`TlogIssue`]).
#[derive(Debug, thiserror::Error)]
pub enum TlogError {
    /// The path is not a readable regular file (a FIFO or device is refused, never waited
    /// on); the error names the file.
    #[error(transparent)]
    File(#[from] mapdelta_files::FileError),
    /// Opening or reading failed.
    #[error("{path}: read failed at byte {offset}: {source}")]
    Read {
        /// File (or `<stream>`).
        path: PathBuf,
        /// Byte offset.
        offset: u64,
        /// Cause.
        source: std::io::Error,
    },
    /// Creating or writing failed.
    #[error("{path}: write failed: {source}")]
    Write {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// A message could not be serialised.
    #[error("{path}: {source}")]
    Encode {
        /// File.
        path: PathBuf,
        /// Cause.
        source: frame::FrameEncodeError,
    },
}

/// What was wrong with a record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TlogIssueKind {
    /// The file ends inside a record (cut mid-record); `missing` bytes would complete it.
    Truncated {
        /// Bytes missing (when the frame header was readable).
        missing: Option<usize>,
    },
    /// The frame's CRC does not match.
    BadCrc {
        /// Message id from the header.
        message_id: u32,
    },
    /// The message id is not in the dialect (skipped by its header length; not CRC-checked).
    UnknownMessage {
        /// Message id.
        message_id: u32,
    },
    /// CRC good but the payload did not decode.
    Undecodable {
        /// Message id.
        message_id: u32,
        /// Decoder message.
        reason: String,
    },
    /// No start marker after the stamp, or unsupported v2 flags.
    NoFrame {
        /// The byte found where the marker should be.
        byte: u8,
    },
    /// The reader skipped damaged bytes up to the next valid record.
    Resynced {
        /// Bytes skipped.
        skipped: u64,
    },
    /// The stamp is earlier than the previous record's (the record is still yielded).
    StampBackwards {
        /// How far back, µs.
        by_us: u64,
    },
    /// The same stamp as the previous record (the record is still yielded).
    StampDuplicate,
}

/// One problem found in a `.tlog`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlogIssue {
    /// Byte offset of the record (its stamp) in the file.
    pub offset: u64,
    /// What was wrong.
    pub kind: TlogIssueKind,
}

impl std::fmt::Display for TlogIssue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "byte {}: {:?}", self.offset, self.kind)
    }
}

/// Counters of a read.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct TlogStats {
    /// Records yielded (good CRC, decoded, passed the filter).
    pub messages: u64,
    /// Good records dropped by the system/component filter.
    pub filtered: u64,
    /// Records with a bad CRC.
    pub bad_crc: u64,
    /// Records with a message id outside the dialect.
    pub unknown_message: u64,
    /// Records with a good CRC that did not decode.
    pub undecodable: u64,
    /// Records without a start marker after the stamp.
    pub no_frame: u64,
    /// Resynchronisations.
    pub resyncs: u64,
    /// Bytes skipped while resynchronising.
    pub bytes_skipped: u64,
    /// The file ended inside a record.
    pub truncated: u64,
    /// Stamps earlier than their predecessor.
    pub stamp_backwards: u64,
    /// Stamps equal to their predecessor.
    pub stamp_duplicates: u64,
    /// MAVLink v1 frames among the yielded.
    pub v1_frames: u64,
    /// Sequence-number gaps (per system/component): packets lost before this log was written.
    pub sequence_gaps: u64,
}

/// Reader settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TlogReaderConfig {
    /// Accept only these senders.
    pub filter: crate::message::SourceFilter,
    /// When resynchronising, a candidate record's stamp must be within this of the last good
    /// stamp (guards against a CRC-valid-looking accident in noise).
    pub resync_max_stamp_jump_us: u64,
    /// Keep at most this many [`TlogIssue`]s (counters keep counting).
    pub max_issues_kept: usize,
}

impl Default for TlogReaderConfig {
    fn default() -> Self {
        Self {
            filter: crate::message::SourceFilter::default(),
            resync_max_stamp_jump_us: 3_600_000_000,
            max_issues_kept: 1000,
        }
    }
}

/// Streaming `.tlog` reader over any byte source; an iterator of [`StampedMessage`].
pub struct TlogReader<R> {
    src: R,
    path: PathBuf,
    cfg: TlogReaderConfig,
    buf: Vec<u8>,
    /// Index in `buf` of the next unread byte.
    pos: usize,
    /// File offset of `buf[0]`.
    base: u64,
    eof: bool,
    failed: bool,
    last_stamp: Option<u64>,
    last_seq: std::collections::HashMap<(u32, u8), u8>,
    stats: TlogStats,
    issues: Vec<TlogIssue>,
}

impl TlogReader<File> {
    /// Open a file.
    pub fn open(path: &Path, cfg: TlogReaderConfig) -> Result<Self, TlogError> {
        let f = mapdelta_files::open_regular(path)?;
        Ok(Self::with_name(f, path, cfg))
    }
}

impl<R: Read> TlogReader<R> {
    /// Read from any source; `name` is used in errors.
    pub fn with_name(src: R, name: &Path, cfg: TlogReaderConfig) -> Self {
        Self {
            src,
            path: name.to_path_buf(),
            cfg,
            buf: Vec::with_capacity(64 * 1024),
            pos: 0,
            base: 0,
            eof: false,
            failed: false,
            last_stamp: None,
            last_seq: std::collections::HashMap::new(),
            stats: TlogStats::default(),
            issues: Vec::new(),
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> TlogStats {
        self.stats
    }

    /// Problems found so far (at most [`TlogReaderConfig::max_issues_kept`]).
    pub fn issues(&self) -> &[TlogIssue] {
        &self.issues
    }

    fn issue(&mut self, offset: u64, kind: TlogIssueKind) {
        tracing::debug!(path = %self.path.display(), offset, ?kind, "tlog issue");
        if self.issues.len() < self.cfg.max_issues_kept {
            self.issues.push(TlogIssue { offset, kind });
        }
    }

    fn offset_of(&self, idx: usize) -> u64 {
        self.base + idx as u64
    }

    /// Make at least `n` bytes available from `pos` (fewer only at end of file).
    fn fill(&mut self, n: usize) -> Result<(), TlogError> {
        if self.pos > 256 * 1024 {
            self.buf.drain(..self.pos);
            self.base += self.pos as u64;
            self.pos = 0;
        }
        let mut chunk = [0u8; 16 * 1024];
        while !self.eof && self.buf.len() - self.pos < n {
            match self.src.read(&mut chunk) {
                Ok(0) => self.eof = true,
                Ok(k) => self.buf.extend_from_slice(chunk.get(..k).unwrap_or(&[])),
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(source) => {
                    return Err(TlogError::Read {
                        path: self.path.clone(),
                        offset: self.offset_of(self.buf.len()),
                        source,
                    })
                }
            }
        }
        Ok(())
    }

    fn avail(&self) -> &[u8] {
        self.buf.get(self.pos..).unwrap_or(&[])
    }

    fn stamp_at(bytes: &[u8]) -> Option<u64> {
        let s: [u8; 8] = bytes.get(..STAMP_LEN)?.try_into().ok()?;
        Some(u64::from_be_bytes(s))
    }

    /// Does a complete, CRC-valid record start at `bytes[0]`?
    fn valid_record_at(&self, bytes: &[u8]) -> bool {
        let Some(stamp) = Self::stamp_at(bytes) else {
            return false;
        };
        if let Some(last) = self.last_stamp {
            if stamp.abs_diff(last) > self.cfg.resync_max_stamp_jump_us {
                return false;
            }
        }
        let Some(frame_bytes) = bytes.get(STAMP_LEN..) else {
            return false;
        };
        matches!(frame_bytes.first(), Some(&STX_V1) | Some(&STX_V2))
            && frame::decode_frame(frame_bytes).is_ok()
    }

    /// Could a record start at `bytes[0]` (start marker after 8 bytes and, if complete, a frame
    /// that is CRC-valid or of an unknown id)? Used after a bad CRC to trust the header length.
    fn plausible_record_at(&self, bytes: &[u8]) -> bool {
        let Some(frame_bytes) = bytes.get(STAMP_LEN..) else {
            // End of data right after the damaged record: nothing left to misread.
            return bytes.is_empty();
        };
        match frame::decode_frame(frame_bytes) {
            Ok(_) | Err(FrameError::UnknownMessage { .. }) | Err(FrameError::Incomplete { .. }) => {
                matches!(frame_bytes.first(), Some(&STX_V1) | Some(&STX_V2))
            }
            Err(_) => false,
        }
    }

    /// Skip from `pos + 1` to the next valid record (or the end).
    fn resync(&mut self) -> Result<(), TlogError> {
        let start_offset = self.offset_of(self.pos);
        self.pos += 1;
        loop {
            // A full record of look-ahead beyond the candidate (fill may compact the buffer,
            // which is why the scan position is `self.pos` itself).
            self.fill(STAMP_LEN + MAX_FRAME_LEN)?;
            let rest = self.avail();
            if rest.len() < STAMP_LEN + 1 {
                self.pos = self.buf.len();
                break;
            }
            if matches!(rest.get(STAMP_LEN), Some(&STX_V1) | Some(&STX_V2))
                && self.valid_record_at(rest)
            {
                break;
            }
            self.pos += 1;
        }
        let skipped = self.offset_of(self.pos) - start_offset;
        self.stats.resyncs += 1;
        self.stats.bytes_skipped += skipped;
        self.issue(start_offset, TlogIssueKind::Resynced { skipped });
        Ok(())
    }

    fn check_stamp(&mut self, offset: u64, stamp: u64) {
        if let Some(last) = self.last_stamp {
            if stamp < last {
                self.stats.stamp_backwards += 1;
                self.issue(
                    offset,
                    TlogIssueKind::StampBackwards {
                        by_us: last - stamp,
                    },
                );
            } else if stamp == last {
                self.stats.stamp_duplicates += 1;
                self.issue(offset, TlogIssueKind::StampDuplicate);
            }
        }
        self.last_stamp = Some(stamp);
    }

    fn check_sequence(&mut self, header: &MavHeader) {
        let key = (header.system_id, header.component_id);
        if let Some(prev) = self.last_seq.insert(key, header.sequence) {
            if header.sequence != prev.wrapping_add(1) && header.sequence != prev {
                self.stats.sequence_gaps += 1;
            }
        }
    }

    /// The next good message, or `None` at the end. Damaged records are counted and skipped.
    pub fn next_message(&mut self) -> Result<Option<StampedMessage>, TlogError> {
        loop {
            if self.failed {
                return Ok(None);
            }
            self.fill(2 * (STAMP_LEN + MAX_FRAME_LEN))?;
            let offset = self.offset_of(self.pos);
            let avail = self.avail();
            if avail.is_empty() {
                return Ok(None);
            }
            let Some(stamp) = Self::stamp_at(avail) else {
                self.stats.truncated += 1;
                self.pos = self.buf.len();
                self.issue(offset, TlogIssueKind::Truncated { missing: None });
                return Ok(None);
            };
            let frame_bytes = avail.get(STAMP_LEN..).unwrap_or(&[]);
            match frame::decode_frame(frame_bytes) {
                Ok(decoded) => {
                    self.pos += STAMP_LEN + decoded.len;
                    self.check_stamp(offset, stamp);
                    if !self.cfg.filter.accepts(&decoded.header) {
                        self.stats.filtered += 1;
                        continue;
                    }
                    self.check_sequence(&decoded.header);
                    self.stats.messages += 1;
                    if decoded.version == MavlinkVersion::V1 {
                        self.stats.v1_frames += 1;
                    }
                    return Ok(Some(StampedMessage {
                        recv_unix_us: stamp,
                        header: decoded.header,
                        version: decoded.version,
                        message: decoded.message,
                        origin: Origin::TlogOffset(offset),
                    }));
                }
                Err(FrameError::Incomplete { available, needed }) => {
                    // fill() asked for a whole record, so this is the end of the file.
                    self.stats.truncated += 1;
                    self.pos = self.buf.len();
                    let missing = (needed > 2).then_some(needed - available);
                    self.issue(offset, TlogIssueKind::Truncated { missing });
                    return Ok(None);
                }
                Err(FrameError::UnknownMessage { message_id, len }) => {
                    self.stats.unknown_message += 1;
                    self.issue(offset, TlogIssueKind::UnknownMessage { message_id });
                    self.check_stamp(offset, stamp);
                    self.pos += STAMP_LEN + len;
                }
                Err(FrameError::Decode {
                    message_id,
                    reason,
                    len,
                }) => {
                    self.stats.undecodable += 1;
                    self.issue(offset, TlogIssueKind::Undecodable { message_id, reason });
                    self.check_stamp(offset, stamp);
                    self.pos += STAMP_LEN + len;
                }
                Err(FrameError::BadCrc {
                    message_id, len, ..
                }) => {
                    self.stats.bad_crc += 1;
                    self.issue(offset, TlogIssueKind::BadCrc { message_id });
                    let next = self.pos + STAMP_LEN + len;
                    let trust_length = self
                        .buf
                        .get(next..)
                        .is_some_and(|rest| self.plausible_record_at(rest));
                    if trust_length {
                        self.pos = next;
                    } else {
                        self.resync()?;
                    }
                }
                Err(FrameError::BadMagic { byte }) => {
                    self.stats.no_frame += 1;
                    self.issue(offset, TlogIssueKind::NoFrame { byte });
                    self.resync()?;
                }
                Err(FrameError::UnsupportedFlags { flags }) => {
                    self.stats.no_frame += 1;
                    self.issue(offset, TlogIssueKind::NoFrame { byte: flags });
                    self.resync()?;
                }
            }
        }
    }
}

impl<R: Read> Iterator for TlogReader<R> {
    type Item = Result<StampedMessage, TlogError>;

    fn next(&mut self) -> Option<Self::Item> {
        match self.next_message() {
            Ok(Some(m)) => Some(Ok(m)),
            Ok(None) => None,
            Err(e) => {
                self.failed = true;
                Some(Err(e))
            }
        }
    }
}

/// Writes `.tlog` records (what the daemon saw), one per message.
pub struct TlogWriter<W: Write> {
    out: W,
    path: PathBuf,
    scratch: Vec<u8>,
    records: u64,
}

impl TlogWriter<BufWriter<File>> {
    /// Create (truncate) a file.
    pub fn create(path: &Path) -> Result<Self, TlogError> {
        let f = File::create(path).map_err(|source| TlogError::Write {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(Self::new(BufWriter::new(f), path))
    }
}

impl<W: Write> TlogWriter<W> {
    /// Write to any sink; `name` is used in errors.
    pub fn new(out: W, name: &Path) -> Self {
        Self {
            out,
            path: name.to_path_buf(),
            scratch: Vec::with_capacity(MAX_FRAME_LEN + STAMP_LEN),
            records: 0,
        }
    }

    /// Records written.
    pub fn records(&self) -> u64 {
        self.records
    }

    /// Append one record: the stamp, then the message serialised as a frame.
    pub fn write_message(
        &mut self,
        stamp_unix_us: u64,
        version: MavlinkVersion,
        header: MavHeader,
        message: &MavMessage,
    ) -> Result<(), TlogError> {
        self.scratch.clear();
        self.scratch.extend_from_slice(&stamp_unix_us.to_be_bytes());
        frame::encode_frame(version, header, message, &mut self.scratch).map_err(|source| {
            TlogError::Encode {
                path: self.path.clone(),
                source,
            }
        })?;
        self.write_bytes()
    }

    /// Append a received message as it was stamped.
    pub fn write_stamped(&mut self, m: &StampedMessage) -> Result<(), TlogError> {
        self.write_message(m.recv_unix_us, m.version, m.header, &m.message)
    }

    /// Append a record made of a stamp and raw frame bytes (written as given).
    pub fn write_raw(&mut self, stamp_unix_us: u64, frame_bytes: &[u8]) -> Result<(), TlogError> {
        self.scratch.clear();
        self.scratch.extend_from_slice(&stamp_unix_us.to_be_bytes());
        self.scratch.extend_from_slice(frame_bytes);
        self.write_bytes()
    }

    fn write_bytes(&mut self) -> Result<(), TlogError> {
        self.out
            .write_all(&self.scratch)
            .map_err(|source| TlogError::Write {
                path: self.path.clone(),
                source,
            })?;
        self.records += 1;
        Ok(())
    }

    /// Flush buffered records.
    pub fn flush(&mut self) -> Result<(), TlogError> {
        self.out.flush().map_err(|source| TlogError::Write {
            path: self.path.clone(),
            source,
        })
    }

    /// Flush and return the sink.
    pub fn into_inner(mut self) -> Result<W, TlogError> {
        self.flush()?;
        Ok(self.out)
    }
}
