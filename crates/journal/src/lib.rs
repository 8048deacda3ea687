//! The on-disk journal: every record the service produces is appended here before it is
//! published, so nothing acknowledged is lost to a crash, a power cut or a restart.
//!
//! # Layout
//!
//! A journal is a folder of segments, `seg-<first sequence number, 20 digits>.mdj`, written in
//! order. A segment starts with a 16-byte header (`MDJOURN1`, format version u32 LE, 4 zero
//! bytes) followed by records:
//!
//! ```text
//! offset  size  field
//! 0       4     payload length n, u32 LE (at most MAX_RECORD_BYTES)
//! 4       4     CRC-32 of bytes 8 .. 16+n (sequence number and payload), u32 LE
//! 8       8     sequence number, u64 LE (one more than the record before it)
//! 16      n     payload
//! ```
//!
//! # Invariants
//!
//! - Sequence numbers increase by one across records and segments, and continue across
//!   restarts: [`Journal::open`] resumes after the last whole record.
//! - [`Journal::open`] scans every segment and keeps every whole record. The first damaged
//!   record of the newest segment (a write the process did not finish: a torn tail) and
//!   everything after it are cut off; damage in an older segment ends that segment's
//!   records there and is reported ([`Recovery`]), never silently skipped over.
//! - [`Journal::append`] returns once the record is written and, under
//!   [`FsyncPolicy::EveryRecord`], on the disk: an acknowledged record survives the process
//!   being killed (always) and the machine losing power (with `EveryRecord`; with
//!   [`FsyncPolicy::IntervalMs`] the last interval may be lost on power loss only).
//! - A segment is closed once it reaches [`JournalConfig::max_segment_bytes`]; the oldest
//!   segments are deleted while more than [`JournalConfig::max_segments`] exist.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Segment header magic.
pub const SEGMENT_MAGIC: [u8; 8] = *b"MDJOURN1";
/// Format version written in the segment header.
pub const FORMAT_VERSION: u32 = 1;
/// Bytes of the segment header.
pub const SEGMENT_HEADER_BYTES: u64 = 16;
/// Bytes of a record's frame before its payload.
pub const RECORD_HEADER_BYTES: u64 = 16;
/// Largest payload accepted, bytes.
pub const MAX_RECORD_BYTES: u32 = 16 << 20;

/// When appended records are forced to the disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FsyncPolicy {
    /// `fdatasync` after every record (what the service uses by default).
    EveryRecord,
    /// At most every this many milliseconds, on the append that finds the interval passed
    /// (and on [`Journal::sync`] / close).
    IntervalMs(u64),
    /// Never (tests, replay): the records survive the process, not the machine.
    Never,
}

/// How a journal is kept.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JournalConfig {
    /// When to fsync.
    pub fsync: FsyncPolicy,
    /// A segment is closed once it holds this many bytes.
    pub max_segment_bytes: u64,
    /// Segments kept; the oldest beyond this are deleted.
    pub max_segments: usize,
}

impl Default for JournalConfig {
    fn default() -> Self {
        Self {
            fsync: FsyncPolicy::EveryRecord,
            max_segment_bytes: 64 << 20,
            max_segments: 16,
        }
    }
}

/// A journal that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    /// The operating system refused.
    #[error("{}: cannot {action}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What was being done.
        action: &'static str,
        /// Cause.
        source: std::io::Error,
    },
    /// A segment does not start with a journal header.
    #[error("{}: not a mapdelta journal segment (header {found:02x?})", path.display())]
    BadHeader {
        /// The segment.
        path: PathBuf,
        /// Its first bytes.
        found: Vec<u8>,
    },
    /// A record larger than [`MAX_RECORD_BYTES`] was appended.
    #[error("a record of {len} bytes is larger than the {MAX_RECORD_BYTES} bytes allowed")]
    RecordTooLarge {
        /// Its length.
        len: usize,
    },
    /// The configuration cannot work.
    #[error("journal config: {0}")]
    Config(String),
}

fn io<'a>(
    path: &'a Path,
    action: &'static str,
) -> impl FnOnce(std::io::Error) -> JournalError + 'a {
    move |source| JournalError::Io {
        path: path.to_path_buf(),
        action,
        source,
    }
}

/// What [`Journal::open`] found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Recovery {
    /// Whole records kept.
    pub records: u64,
    /// Segments read.
    pub segments: usize,
    /// Bytes cut off the newest segment's end (a torn write).
    pub torn_tail_bytes: u64,
    /// Older segments whose records end early at damage, with the byte offset.
    pub damaged: Vec<(PathBuf, u64)>,
    /// The first and last sequence numbers kept.
    pub first_seq: Option<u64>,
    /// See `first_seq`.
    pub last_seq: Option<u64>,
}

/// One record read back.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Record {
    /// Its sequence number.
    pub seq: u64,
    /// Its payload.
    pub payload: Vec<u8>,
}

/// A segment on disk.
#[derive(Debug, Clone)]
struct Segment {
    path: PathBuf,
    first_seq: u64,
}

fn segment_name(first_seq: u64) -> String {
    format!("seg-{first_seq:020}.mdj")
}

fn parse_segment_name(name: &str) -> Option<u64> {
    name.strip_prefix("seg-")?
        .strip_suffix(".mdj")?
        .parse()
        .ok()
}

fn list_segments(dir: &Path) -> Result<Vec<Segment>, JournalError> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io(dir, "list"))? {
        let entry = entry.map_err(io(dir, "list"))?;
        let name = entry.file_name();
        if let Some(first_seq) = name.to_str().and_then(parse_segment_name) {
            out.push(Segment {
                path: entry.path(),
                first_seq,
            });
        }
    }
    out.sort_by_key(|s| s.first_seq);
    Ok(out)
}

fn record_crc(seq: u64, payload: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(&seq.to_le_bytes());
    h.update(payload);
    h.finalize()
}

/// Scans one segment's bytes: the whole records (each checked against `expect_seq`, which
/// advances) and the offset where the valid part ends.
fn scan(
    path: &Path,
    bytes: &[u8],
    mut expect_seq: Option<u64>,
    mut on_record: impl FnMut(u64, &[u8]),
) -> Result<(u64, Option<u64>), JournalError> {
    let header = bytes.get(..SEGMENT_HEADER_BYTES as usize);
    let header_ok = header.is_some_and(|h| {
        h[..8] == SEGMENT_MAGIC && u32::from_le_bytes([h[8], h[9], h[10], h[11]]) == FORMAT_VERSION
    });
    if !header_ok {
        if bytes.len() < SEGMENT_HEADER_BYTES as usize && SEGMENT_MAGIC.starts_with(bytes) {
            // A segment whose header was being written: empty.
            return Ok((0, expect_seq));
        }
        return Err(JournalError::BadHeader {
            path: path.to_path_buf(),
            found: bytes.iter().take(16).copied().collect(),
        });
    }
    let mut pos = SEGMENT_HEADER_BYTES as usize;
    while let Some(h) = bytes.get(pos..pos + RECORD_HEADER_BYTES as usize) {
        let len = u32::from_le_bytes([h[0], h[1], h[2], h[3]]);
        let crc = u32::from_le_bytes([h[4], h[5], h[6], h[7]]);
        let mut seq_bytes = [0u8; 8];
        seq_bytes.copy_from_slice(&h[8..16]);
        let seq = u64::from_le_bytes(seq_bytes);
        if len > MAX_RECORD_BYTES {
            break;
        }
        let start = pos + RECORD_HEADER_BYTES as usize;
        let Some(payload) = bytes.get(start..start + len as usize) else {
            break;
        };
        if record_crc(seq, payload) != crc || expect_seq.is_some_and(|e| e != seq) {
            break;
        }
        on_record(seq, payload);
        expect_seq = Some(seq + 1);
        pos = start + len as usize;
    }
    Ok((pos as u64, expect_seq))
}

/// An open journal, appending to its newest segment.
#[derive(Debug)]
pub struct Journal {
    dir: PathBuf,
    cfg: JournalConfig,
    segments: Vec<Segment>,
    file: File,
    file_len: u64,
    next_seq: u64,
    last_sync: Instant,
    dirty: bool,
}

impl Journal {
    /// Opens (creating it if needed) the journal in `dir`: scans every segment, cuts a torn
    /// tail off the newest, and resumes the sequence after the last whole record (or at 0).
    pub fn open(dir: &Path, cfg: JournalConfig) -> Result<(Self, Recovery), JournalError> {
        if cfg.max_segments == 0 {
            return Err(JournalError::Config(
                "max_segments must be at least 1".into(),
            ));
        }
        if cfg.max_segment_bytes < SEGMENT_HEADER_BYTES + RECORD_HEADER_BYTES {
            return Err(JournalError::Config(format!(
                "max_segment_bytes {} is smaller than a segment header and one record frame",
                cfg.max_segment_bytes
            )));
        }
        std::fs::create_dir_all(dir).map_err(io(dir, "create"))?;
        let mut segments = list_segments(dir)?;
        let mut recovery = Recovery {
            segments: segments.len(),
            ..Recovery::default()
        };
        let mut next_seq = 0u64;
        let mut valid_end = 0u64;
        let last = segments.len().checked_sub(1);
        for (i, seg) in segments.iter().enumerate() {
            let bytes = std::fs::read(&seg.path).map_err(io(&seg.path, "read"))?;
            // Each segment's records start at the number in its name.
            let scanned = scan(&seg.path, &bytes, Some(seg.first_seq), |seq, _| {
                recovery.records += 1;
                recovery.first_seq.get_or_insert(seq);
                recovery.last_seq = Some(seq);
            });
            let (end, next) = match scanned {
                // An older segment that is not a journal segment at all: reported, skipped.
                Err(JournalError::BadHeader { .. }) if Some(i) != last => {
                    recovery.damaged.push((seg.path.clone(), 0));
                    continue;
                }
                other => other?,
            };
            let len = bytes.len() as u64;
            if Some(i) == last {
                // A header cut short is rewritten; records after the last whole one are cut.
                valid_end = if len < SEGMENT_HEADER_BYTES { 0 } else { end };
                recovery.torn_tail_bytes = len - valid_end;
                next_seq = next.unwrap_or(seg.first_seq);
            } else if end < len {
                recovery.damaged.push((seg.path.clone(), end));
            }
        }
        let file = match segments.last() {
            Some(seg) => {
                let file = OpenOptions::new()
                    .read(true)
                    .write(true)
                    .open(&seg.path)
                    .map_err(io(&seg.path, "open"))?;
                let len = file.metadata().map_err(io(&seg.path, "stat"))?.len();
                if len < SEGMENT_HEADER_BYTES {
                    write_header(&file, &seg.path)?;
                } else if len > valid_end {
                    file.set_len(valid_end)
                        .map_err(io(&seg.path, "cut the torn tail of"))?;
                    file.sync_all().map_err(io(&seg.path, "sync"))?;
                }
                file
            }
            None => {
                let seg = Segment {
                    path: dir.join(segment_name(next_seq)),
                    first_seq: next_seq,
                };
                let file = create_segment(&seg.path)?;
                segments.push(seg);
                file
            }
        };
        let mut journal = Self {
            dir: dir.to_path_buf(),
            cfg,
            segments,
            file_len: 0,
            file,
            next_seq,
            last_sync: Instant::now(),
            dirty: false,
        };
        journal.file_len = journal
            .file
            .seek(SeekFrom::End(0))
            .map_err(io(&journal.current_path(), "seek"))?;
        Ok((journal, recovery))
    }

    fn current_path(&self) -> PathBuf {
        self.segments
            .last()
            .map(|s| s.path.clone())
            .unwrap_or_else(|| self.dir.clone())
    }

    /// The sequence number the next record gets.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// The journal's folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Appends one record and returns its sequence number once it is written (and synced,
    /// as the [`FsyncPolicy`] says).
    pub fn append(&mut self, payload: &[u8]) -> Result<u64, JournalError> {
        let len = u32::try_from(payload.len())
            .ok()
            .filter(|&l| l <= MAX_RECORD_BYTES)
            .ok_or(JournalError::RecordTooLarge { len: payload.len() })?;
        let frame_len = RECORD_HEADER_BYTES + u64::from(len);
        if self.file_len > SEGMENT_HEADER_BYTES
            && self.file_len + frame_len > self.cfg.max_segment_bytes
        {
            self.rotate()?;
        }
        let seq = self.next_seq;
        let mut frame = Vec::with_capacity(frame_len as usize);
        frame.extend_from_slice(&len.to_le_bytes());
        frame.extend_from_slice(&record_crc(seq, payload).to_le_bytes());
        frame.extend_from_slice(&seq.to_le_bytes());
        frame.extend_from_slice(payload);
        let path = self.current_path();
        self.file
            .write_all(&frame)
            .map_err(io(&path, "append to"))?;
        self.file_len += frame_len;
        self.next_seq += 1;
        self.dirty = true;
        match self.cfg.fsync {
            FsyncPolicy::EveryRecord => self.sync()?,
            FsyncPolicy::IntervalMs(ms) => {
                if self.last_sync.elapsed() >= Duration::from_millis(ms) {
                    self.sync()?;
                }
            }
            FsyncPolicy::Never => {}
        }
        Ok(seq)
    }

    /// Forces what was appended to the disk.
    pub fn sync(&mut self) -> Result<(), JournalError> {
        if self.dirty {
            let path = self.current_path();
            self.file.sync_data().map_err(io(&path, "sync"))?;
            self.dirty = false;
        }
        self.last_sync = Instant::now();
        Ok(())
    }

    /// Closes the current segment and starts the next; deletes the oldest beyond the limit.
    fn rotate(&mut self) -> Result<(), JournalError> {
        self.sync()?;
        let seg = Segment {
            path: self.dir.join(segment_name(self.next_seq)),
            first_seq: self.next_seq,
        };
        self.file = create_segment(&seg.path)?;
        self.file_len = SEGMENT_HEADER_BYTES;
        self.segments.push(seg);
        while self.segments.len() > self.cfg.max_segments {
            let old = self.segments.remove(0);
            std::fs::remove_file(&old.path).map_err(io(&old.path, "delete"))?;
        }
        sync_dir(&self.dir);
        Ok(())
    }

    /// Every kept record with a sequence number from `from_seq` on, oldest first (what a
    /// ground station asks for as history). Reads the segments from disk.
    pub fn read_from(&self, from_seq: u64) -> Result<Vec<Record>, JournalError> {
        read_records(&self.dir, from_seq)
    }
}

impl Drop for Journal {
    fn drop(&mut self) {
        let _ = self.sync();
    }
}

/// Every whole record in the journal folder `dir` from `from_seq` on (a reader that does not
/// append: a history query, a test).
pub fn read_records(dir: &Path, from_seq: u64) -> Result<Vec<Record>, JournalError> {
    let segments = list_segments(dir)?;
    let mut out = Vec::new();
    for (i, seg) in segments.iter().enumerate() {
        if segments
            .get(i + 1)
            .is_some_and(|next| next.first_seq <= from_seq)
        {
            // Every record of this segment is older than `from_seq`.
            continue;
        }
        let mut file = File::open(&seg.path).map_err(io(&seg.path, "open"))?;
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes)
            .map_err(io(&seg.path, "read"))?;
        scan(&seg.path, &bytes, Some(seg.first_seq), |seq, p| {
            if seq >= from_seq {
                out.push(Record {
                    seq,
                    payload: p.to_vec(),
                });
            }
        })?;
    }
    Ok(out)
}

fn write_header(mut file: &File, path: &Path) -> Result<(), JournalError> {
    let mut h = [0u8; SEGMENT_HEADER_BYTES as usize];
    h[..8].copy_from_slice(&SEGMENT_MAGIC);
    h[8..12].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    file.set_len(0).map_err(io(path, "write the header of"))?;
    file.seek(SeekFrom::Start(0))
        .map_err(io(path, "write the header of"))?;
    file.write_all(&h)
        .map_err(io(path, "write the header of"))?;
    file.sync_all().map_err(io(path, "sync"))
}

fn create_segment(path: &Path) -> Result<File, JournalError> {
    let file = OpenOptions::new()
        .read(true)
        .write(true)
        .create_new(true)
        .open(path)
        .map_err(io(path, "create"))?;
    write_header(&file, path)?;
    if let Some(dir) = path.parent() {
        sync_dir(dir);
    }
    Ok(file)
}

/// Makes a created or deleted file's name durable (best effort: not every file system can).
fn sync_dir(dir: &Path) {
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(fsync: FsyncPolicy) -> JournalConfig {
        JournalConfig {
            fsync,
            ..JournalConfig::default()
        }
    }

    fn payload(seq: u64) -> Vec<u8> {
        format!("{{\"type\":\"detection\",\"n\":{seq}}}").into_bytes()
    }

    fn fill(dir: &Path, n: u64, c: JournalConfig) -> Journal {
        let (mut j, _) = Journal::open(dir, c).expect("open");
        for _ in 0..n {
            let seq = j.next_seq();
            assert_eq!(j.append(&payload(seq)).expect("append"), seq);
        }
        j
    }

    #[test]
    fn sequence_numbers_continue_across_reopening() {
        let t = tempfile::tempdir().expect("tempdir");
        drop(fill(t.path(), 5, cfg(FsyncPolicy::EveryRecord)));
        let (mut j, rec) = Journal::open(t.path(), cfg(FsyncPolicy::Never)).expect("reopen");
        assert_eq!(rec.records, 5);
        assert_eq!(
            (rec.first_seq, rec.last_seq, rec.torn_tail_bytes),
            (Some(0), Some(4), 0)
        );
        assert_eq!(j.next_seq(), 5);
        assert_eq!(j.append(b"six").expect("append"), 5);
        let all = read_records(t.path(), 0).expect("read");
        assert_eq!(all.len(), 6);
        assert!(all.iter().enumerate().all(|(i, r)| r.seq == i as u64));
        assert_eq!(all[5].payload, b"six");
        assert_eq!(j.read_from(4).expect("read").len(), 2);
    }

    #[test]
    fn a_torn_tail_is_cut_at_every_byte_of_the_last_record() {
        let t = tempfile::tempdir().expect("tempdir");
        drop(fill(t.path(), 5, cfg(FsyncPolicy::Never)));
        let seg = list_segments(t.path()).expect("list")[0].path.clone();
        let whole = std::fs::read(&seg).expect("read");
        let last_len = RECORD_HEADER_BYTES as usize + payload(4).len();
        let last_start = whole.len() - last_len;
        for cut in last_start..whole.len() {
            let d = tempfile::tempdir().expect("tempdir");
            std::fs::write(d.path().join(segment_name(0)), &whole[..cut]).expect("write");
            let (mut j, rec) = Journal::open(d.path(), cfg(FsyncPolicy::Never)).expect("open");
            assert_eq!(rec.records, 4, "cut at {cut}");
            assert_eq!(rec.torn_tail_bytes, (cut - last_start) as u64);
            assert_eq!(j.next_seq(), 4);
            assert_eq!(j.append(&payload(4)).expect("append"), 4);
            drop(j);
            assert_eq!(
                std::fs::read(d.path().join(segment_name(0))).expect("read"),
                whole,
                "the rewritten record equals the lost one"
            );
        }
    }

    #[test]
    fn a_flipped_bit_ends_the_records_there_and_never_yields_garbage() {
        let t = tempfile::tempdir().expect("tempdir");
        drop(fill(t.path(), 5, cfg(FsyncPolicy::Never)));
        let seg = list_segments(t.path()).expect("list")[0].path.clone();
        let mut bytes = std::fs::read(&seg).expect("read");
        // Inside record 2's payload.
        let rec_len = RECORD_HEADER_BYTES as usize + payload(0).len();
        let at = SEGMENT_HEADER_BYTES as usize + 2 * rec_len + 20;
        bytes[at] ^= 0x08;
        std::fs::write(&seg, &bytes).expect("write");
        let all = read_records(t.path(), 0).expect("read");
        assert_eq!(all.iter().map(|r| r.seq).collect::<Vec<_>>(), [0, 1]);
        let (j, rec) = Journal::open(t.path(), cfg(FsyncPolicy::Never)).expect("open");
        assert_eq!((rec.records, j.next_seq()), (2, 2));
    }

    #[test]
    fn segments_rotate_and_the_oldest_are_deleted() {
        let t = tempfile::tempdir().expect("tempdir");
        let c = JournalConfig {
            fsync: FsyncPolicy::IntervalMs(50),
            max_segment_bytes: 200,
            max_segments: 3,
        };
        let j = fill(t.path(), 40, c.clone());
        let segs = list_segments(t.path()).expect("list");
        assert_eq!(segs.len(), 3);
        assert!(segs
            .iter()
            .all(|s| std::fs::metadata(&s.path).expect("stat").len() <= 200));
        let kept = j.read_from(0).expect("read");
        let first = kept[0].seq;
        assert!(first > 0, "the oldest records went with their segments");
        assert!(kept
            .iter()
            .zip(first..)
            .all(|(r, s)| r.seq == s && r.payload == payload(s)));
        assert_eq!(kept.last().map(|r| r.seq), Some(39));
        drop(j);
        let (j, rec) = Journal::open(t.path(), c).expect("reopen");
        assert_eq!((rec.first_seq, rec.last_seq), (Some(first), Some(39)));
        assert_eq!(j.next_seq(), 40);
        assert!(rec.damaged.is_empty());
    }

    #[test]
    fn hostile_sizes_and_foreign_files_are_errors() {
        let t = tempfile::tempdir().expect("tempdir");
        let (mut j, _) = Journal::open(t.path(), cfg(FsyncPolicy::Never)).expect("open");
        let big = vec![0u8; MAX_RECORD_BYTES as usize + 1];
        assert!(matches!(
            j.append(&big),
            Err(JournalError::RecordTooLarge { .. })
        ));
        assert_eq!(j.next_seq(), 0, "a refused record takes no number");
        drop(j);
        std::fs::write(t.path().join(segment_name(0)), b"not a journal at all").expect("write");
        let e = Journal::open(t.path(), cfg(FsyncPolicy::Never)).expect_err("foreign");
        assert!(matches!(e, JournalError::BadHeader { .. }), "{e}");
        let bad = JournalConfig {
            max_segments: 0,
            ..JournalConfig::default()
        };
        assert!(Journal::open(t.path(), bad).is_err());
    }
}
