//! Frame sources: a recorded flight directory, and the pieces a live source shares with it
//! (the service's watched camera folder is `mapdelta_service::camera::DirCamera`).
//!
//! A source lists [`SourceFrame`]s (a sequence number, how to find its exposure time, and
//! where the encoded image is) and hands on [`FrameBytes`]: the source stage reads the image
//! file ([`SourceFrame::load`]), so no later stage does I/O. Decoding is compute and happens
//! on the compute pool.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mapdelta_mav::ingest::{read_frames_csv, FrameRow, FramesCsvError};
use mapdelta_mav::message::StampedMessage;
use mapdelta_mav::tlog::{TlogError, TlogReader, TlogReaderConfig, TlogStats};

/// A flight directory or watched directory that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// A required file or directory is missing.
    #[error("{}: {what} not found", path.display())]
    Missing {
        /// The path looked for.
        path: PathBuf,
        /// What it should have been.
        what: &'static str,
    },
    /// `frames.csv` is malformed (the error names file and line).
    #[error(transparent)]
    FramesCsv(#[from] FramesCsvError),
    /// Two rows of `frames.csv` carry the same sequence number.
    #[error("{}:{line}: sequence number {seq} already used on line {first_line}", path.display())]
    DuplicateSeq {
        /// File.
        path: PathBuf,
        /// 1-based line of the repeat.
        line: usize,
        /// 1-based line of the first use.
        first_line: usize,
        /// The sequence number.
        seq: u32,
    },
    /// A row's file name leaves the flight directory (absolute or `..`).
    #[error("{}:{line}: image path {filename:?} must be relative and inside the flight directory", path.display())]
    UnsafePath {
        /// File.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// The offending name.
        filename: String,
    },
    /// The telemetry log could not be opened or read.
    #[error("{}: {source}", path.display())]
    Tlog {
        /// The log.
        path: PathBuf,
        /// Cause.
        source: TlogError,
    },
    /// The telemetry log holds no decodable message.
    #[error("{}: no MAVLink message could be decoded ({stats:?})", path.display())]
    EmptyTlog {
        /// The log.
        path: PathBuf,
        /// Reader counters.
        stats: Box<TlogStats>,
    },
    /// Listing a watched directory failed.
    #[error("{}: cannot list: {source}", path.display())]
    List {
        /// Directory.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
}

/// How a frame's exposure time is found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameTime {
    /// Known exposure (trigger) time, UNIX µs (a `frames.csv` row; values below 1e15 are
    /// vehicle boot times, mapped with the clock offset).
    Stamped(u64),
    /// Look it up in the telemetry's trigger table by the frame's sequence number
    /// (CAMERA_TRIGGER `seq`, else CAMERA_IMAGE_CAPTURED `image_index`).
    Trigger,
}

/// Where the encoded image is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrameData {
    /// A JPEG or PNG file.
    File(PathBuf),
    /// Encoded bytes already in memory.
    Encoded(Vec<u8>),
}

/// One frame from a source.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SourceFrame {
    /// Image sequence number (= CAMERA_TRIGGER seq).
    pub seq: u32,
    /// Exposure time or how to find it.
    pub time: FrameTime,
    /// The image.
    pub data: FrameData,
}

impl SourceFrame {
    /// The source stage's read: the frame with its encoded image in memory (a file is read
    /// here, on tokio's blocking pool). A file that cannot be read is kept as the frame's
    /// [`FrameReadError`], to be counted as a `read` drop when the frame reaches compute.
    pub async fn load(self) -> FrameBytes {
        let encoded = match self.data {
            FrameData::File(path) => read_frame_file(path).await,
            FrameData::Encoded(bytes) => Ok(bytes),
        };
        FrameBytes {
            seq: self.seq,
            time: self.time,
            encoded,
        }
    }
}

/// Reads a frame's image file on tokio's blocking pool: a regular file only (a FIFO would
/// block the read forever) of at most [`mapdelta_imageio::ImageLimits::DEFAULT`]'s file size.
async fn read_frame_file(path: PathBuf) -> Result<Vec<u8>, FrameReadError> {
    let max = mapdelta_imageio::ImageLimits::DEFAULT.max_file_bytes;
    let read_path = path.clone();
    match tokio::task::spawn_blocking(move || {
        mapdelta_files::read_regular(&read_path, max, "a frame image")
    })
    .await
    {
        Ok(Ok(bytes)) => Ok(bytes),
        Ok(Err(source)) => Err(FrameReadError { path, source }),
        Err(join) => Err(FrameReadError {
            path: path.clone(),
            source: mapdelta_files::FileError::Io {
                path,
                action: "read",
                source: std::io::Error::other(join.to_string()),
            },
        }),
    }
}

/// An image file a source could not read.
#[derive(Debug, thiserror::Error)]
#[error("{source}")]
pub struct FrameReadError {
    /// The file.
    pub path: PathBuf,
    /// Cause (it names the file).
    pub source: mapdelta_files::FileError,
}

/// A frame as the source stage hands it to the pipeline: the encoded image's bytes are in
/// memory.
#[derive(Debug)]
pub struct FrameBytes {
    /// Image sequence number (= CAMERA_TRIGGER seq).
    pub seq: u32,
    /// Exposure time or how to find it.
    pub time: FrameTime,
    /// The encoded image (JPEG or PNG), or why its file could not be read.
    pub encoded: Result<Vec<u8>, FrameReadError>,
}

/// A recorded flight: `frames.csv` (`seq,time_usec,filename`), `frames/`, `flight.tlog`.
#[derive(Debug, Clone)]
pub struct FlightDir {
    /// The directory.
    pub dir: PathBuf,
    /// Rows of `frames.csv`, in file order.
    pub frames: Vec<FrameRow>,
    /// Path of `flight.tlog`.
    pub tlog: PathBuf,
}

impl FlightDir {
    /// Opens and checks a flight directory: `frames.csv` must parse, sequence numbers must be
    /// unique, image names relative; `flight.tlog` must exist. Missing image files are not an
    /// error here: such frames are dropped as `read` when their turn comes.
    pub fn open(dir: &Path) -> Result<Self, SourceError> {
        if !dir.is_dir() {
            return Err(SourceError::Missing {
                path: dir.to_path_buf(),
                what: "flight directory",
            });
        }
        let csv = dir.join("frames.csv");
        if !csv.is_file() {
            return Err(SourceError::Missing {
                path: csv,
                what: "frames.csv",
            });
        }
        let tlog = dir.join("flight.tlog");
        if !tlog.is_file() {
            return Err(SourceError::Missing {
                path: tlog,
                what: "flight.tlog",
            });
        }
        let frames = read_frames_csv(&csv)?;
        let mut first: BTreeMap<u32, usize> = BTreeMap::new();
        for (i, row) in frames.iter().enumerate() {
            // Data rows start on line 2 (after the header). Blank lines are skipped by the
            // parser, so this is the line among non-blank rows; frames.csv has none in practice.
            let line = i + 2;
            if let Some(&first_line) = first.get(&row.seq) {
                return Err(SourceError::DuplicateSeq {
                    path: csv,
                    line,
                    first_line,
                    seq: row.seq,
                });
            }
            first.insert(row.seq, line);
            let p = Path::new(&row.filename);
            if row.filename.is_empty()
                || p.is_absolute()
                || p.components()
                    .any(|c| !matches!(c, std::path::Component::Normal(_)))
            {
                return Err(SourceError::UnsafePath {
                    path: csv,
                    line,
                    filename: row.filename.clone(),
                });
            }
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            frames,
            tlog,
        })
    }

    /// The frames, in file order.
    pub fn source_frames(&self) -> Vec<SourceFrame> {
        self.frames
            .iter()
            .map(|r| SourceFrame {
                seq: r.seq,
                time: FrameTime::Stamped(r.time_usec),
                data: FrameData::File(self.dir.join(&r.filename)),
            })
            .collect()
    }

    /// Reads the whole telemetry log (damaged records are counted and skipped by the reader).
    pub fn read_telemetry(
        &self,
        cfg: TlogReaderConfig,
    ) -> Result<(Vec<StampedMessage>, TlogStats), SourceError> {
        let tlog_err = |source| SourceError::Tlog {
            path: self.tlog.clone(),
            source,
        };
        let mut reader = TlogReader::open(&self.tlog, cfg).map_err(tlog_err)?;
        let mut out = Vec::new();
        while let Some(m) = reader.next_message().map_err(tlog_err)? {
            out.push(m);
        }
        let stats = reader.stats();
        if out.is_empty() {
            return Err(SourceError::EmptyTlog {
                path: self.tlog.clone(),
                stats: Box::new(stats),
            });
        }
        Ok((out, stats))
    }
}

/// The sequence number in an image file name: the last run of ASCII digits of the file stem
/// (`0012.jpg` -> 12, `IMG_0034.JPG` -> 34); `None` without digits or when it overflows u32.
pub fn seq_from_filename(path: &Path) -> Option<u32> {
    let stem = path.file_stem()?.to_str()?;
    let bytes = stem.as_bytes();
    let end = bytes.iter().rposition(u8::is_ascii_digit)? + 1;
    let start = bytes[..end]
        .iter()
        .rposition(|b| !b.is_ascii_digit())
        .map_or(0, |i| i + 1);
    stem.get(start..end)?.parse().ok()
}

/// Whether `path` names a JPEG or PNG file (by extension, any case).
pub fn is_image_name(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .is_some_and(|e| matches!(e.as_str(), "jpg" | "jpeg" | "png"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequence_numbers_from_names() {
        assert_eq!(seq_from_filename(Path::new("frames/0012.jpg")), Some(12));
        assert_eq!(seq_from_filename(Path::new("IMG_0034.JPG")), Some(34));
        assert_eq!(seq_from_filename(Path::new("cam1_shot7.png")), Some(7));
        assert_eq!(seq_from_filename(Path::new("snapshot.jpg")), None);
        assert_eq!(seq_from_filename(Path::new("99999999999.jpg")), None);
    }

    #[test]
    fn opens_the_fixture_flight() {
        let dir = mapdelta_testdata::require_shared!("fixtures/chimney/flights/change");
        let f = FlightDir::open(&dir).expect("fixture flight");
        assert_eq!(f.frames.len(), 12);
        let frames = f.source_frames();
        assert_eq!(frames[3].seq, 3);
        assert_eq!(frames[3].time, FrameTime::Stamped(1_717_254_609_230_657));
        assert_eq!(frames[3].data, FrameData::File(dir.join("frames/0003.jpg")));
        let (msgs, stats) = f.read_telemetry(TlogReaderConfig::default()).expect("tlog");
        assert_eq!(msgs.len(), 2626, "{stats:?}");
    }

    #[tokio::test]
    async fn the_source_reads_the_bytes_and_keeps_a_read_failure() {
        let t = tempfile::tempdir().expect("tempdir");
        let path = t.path().join("0007.jpg");
        std::fs::write(&path, b"jpeg bytes").expect("write");
        let frame = |data| SourceFrame {
            seq: 7,
            time: FrameTime::Stamped(42),
            data,
        };
        let read = frame(FrameData::File(path.clone())).load().await;
        assert_eq!((read.seq, read.time), (7, FrameTime::Stamped(42)));
        assert_eq!(read.encoded.expect("read"), b"jpeg bytes");
        let inline = frame(FrameData::Encoded(vec![1, 2, 3])).load().await;
        assert_eq!(inline.encoded.expect("in memory"), vec![1, 2, 3]);
        let missing = t.path().join("0008.jpg");
        let err = frame(FrameData::File(missing.clone()))
            .load()
            .await
            .encoded
            .expect_err("no such file");
        assert_eq!(err.path, missing);
        assert!(
            err.to_string()
                .starts_with(&format!("{}: ", missing.display())),
            "{err}"
        );
    }

    fn write(dir: &Path, name: &str, text: &str) {
        std::fs::write(dir.join(name), text).expect("write");
    }

    #[test]
    fn malformed_flights_name_file_and_line() {
        let t = tempfile::tempdir().expect("tempdir");
        let d = t.path();
        let err = FlightDir::open(&d.join("nope")).expect_err("missing dir");
        assert!(
            err.to_string().contains("flight directory not found"),
            "{err}"
        );

        let err = FlightDir::open(d).expect_err("no csv");
        assert!(err.to_string().contains("frames.csv not found"), "{err}");

        write(
            d,
            "frames.csv",
            "seq,time_usec,filename\n0,1717254601936598,frames/0000.jpg\n",
        );
        let err = FlightDir::open(d).expect_err("no tlog");
        assert!(err.to_string().contains("flight.tlog not found"), "{err}");

        std::fs::write(d.join("flight.tlog"), b"").expect("write");
        write(
            d,
            "frames.csv",
            "seq,time_usec,filename\n0,1717254601936598,frames/0000.jpg\n1,17x,frames/0001.jpg\n",
        );
        let err = FlightDir::open(d).expect_err("bad time");
        let msg = err.to_string();
        assert!(
            msg.contains("frames.csv:3") && msg.contains("time_usec"),
            "{msg}"
        );

        write(
            d,
            "frames.csv",
            "seq,time_usec,filename\n4,1,frames/a.jpg\n5,2,frames/b.jpg\n4,3,frames/c.jpg\n",
        );
        let err = FlightDir::open(d).expect_err("duplicate seq");
        assert!(
            err.to_string()
                .contains("frames.csv:4: sequence number 4 already used on line 2"),
            "{err}"
        );

        write(
            d,
            "frames.csv",
            "seq,time_usec,filename\n4,1,../etc/passwd\n",
        );
        let err = FlightDir::open(d).expect_err("escaping path");
        assert!(err.to_string().contains("frames.csv:2"), "{err}");

        write(
            d,
            "frames.csv",
            "seq,time_usec,filename\n4,1,frames/a.jpg\n",
        );
        let f = FlightDir::open(d).expect("valid now");
        let err = f
            .read_telemetry(TlogReaderConfig::default())
            .expect_err("empty tlog");
        assert!(err.to_string().contains("flight.tlog"), "{err}");
    }
}
