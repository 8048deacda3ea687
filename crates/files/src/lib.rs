//! Outside files, handled so that a wrong path can neither hang nor destroy anything.
//!
//! - [`open_regular`] and [`read_regular`] open only regular files. A FIFO, socket or device
//!   given where a map, image or log is expected would otherwise block the open (a FIFO waits
//!   for a writer) or stream without end; here it is an error naming the path and what it is.
//!   The open itself never blocks: it is non-blocking, and the file type is checked on the
//!   opened descriptor, so a file swapped between the check and the open is still caught.
//! - [`AtomicFile`] writes an output beside its destination (`NAME.partial`) and renames it
//!   over the destination only when the writer commits: a run that fails or is killed leaves
//!   the previous output intact, and what it had written (flushed) stays in `NAME.partial`.
//!   It refuses to replace anything but a regular file (a device node, a directory).
//! - [`check_output_not_input`] refuses an output path that is one of the inputs (the same
//!   file, through any link), so an output can never overwrite the map or the log it reads.

use std::fs::{File, FileType, OpenOptions};
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

/// A file that cannot be used as asked.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    /// The operating system refused.
    #[error("{}: cannot {action}: {source}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// What was being done (`open`, `read`, `rename over`, ...).
        action: &'static str,
        /// Cause.
        source: std::io::Error,
    },
    /// The path names a FIFO, socket, device or directory where a regular file is needed.
    #[error("{}: is a {kind}, not a regular file", path.display())]
    NotRegular {
        /// The path.
        path: PathBuf,
        /// What it is (`fifo`, `socket`, `character device`, `block device`, `directory`).
        kind: &'static str,
    },
    /// The file is larger than the caller accepts.
    #[error("{}: {len} bytes is more than the {max} bytes accepted for {what}", path.display())]
    TooLarge {
        /// The path.
        path: PathBuf,
        /// Its size, bytes.
        len: u64,
        /// The limit, bytes.
        max: u64,
        /// What the file was read as.
        what: &'static str,
    },
    /// An output path is one of the inputs.
    #[error("{}: is also the input {}; write the output elsewhere", output.display(), input.display())]
    OutputIsInput {
        /// The output path.
        output: PathBuf,
        /// The input it names.
        input: PathBuf,
    },
}

impl FileError {
    /// The path the error is about.
    pub fn path(&self) -> &Path {
        match self {
            Self::Io { path, .. } | Self::NotRegular { path, .. } | Self::TooLarge { path, .. } => {
                path
            }
            Self::OutputIsInput { output, .. } => output,
        }
    }

    /// The message without the leading path (for errors that name the file themselves).
    pub fn reason(&self) -> String {
        let full = self.to_string();
        let prefix = format!("{}: ", self.path().display());
        match full.strip_prefix(&prefix) {
            Some(rest) => rest.to_string(),
            None => full,
        }
    }
}

fn io_err<'a>(
    path: &'a Path,
    action: &'static str,
) -> impl FnOnce(std::io::Error) -> FileError + 'a {
    move |source| FileError::Io {
        path: path.to_path_buf(),
        action,
        source,
    }
}

/// What a file type is, in words.
fn kind_name(ft: FileType) -> &'static str {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if ft.is_fifo() {
            return "fifo";
        }
        if ft.is_socket() {
            return "socket";
        }
        if ft.is_char_device() {
            return "character device";
        }
        if ft.is_block_device() {
            return "block device";
        }
    }
    if ft.is_dir() {
        "directory"
    } else if ft.is_symlink() {
        "symbolic link"
    } else if ft.is_file() {
        "regular file"
    } else {
        "special file"
    }
}

/// Opens `path` for reading if it is a regular file (after following links); never blocks.
pub fn open_regular(path: &Path) -> Result<File, FileError> {
    let mut options = OpenOptions::new();
    options.read(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        // Non-blocking open: opening a FIFO for reading would otherwise wait for a writer.
        // On a regular file O_NONBLOCK has no effect on reads (or on mmap).
        options.custom_flags(libc::O_NONBLOCK);
    }
    let file = options.open(path).map_err(io_err(path, "open"))?;
    let ft = file.metadata().map_err(io_err(path, "stat"))?.file_type();
    if !ft.is_file() {
        return Err(FileError::NotRegular {
            path: path.to_path_buf(),
            kind: kind_name(ft),
        });
    }
    Ok(file)
}

/// Reads a whole regular file of at most `max_bytes` bytes (`what` names it in the error).
pub fn read_regular(path: &Path, max_bytes: u64, what: &'static str) -> Result<Vec<u8>, FileError> {
    let file = open_regular(path)?;
    let len = file.metadata().map_err(io_err(path, "stat"))?.len();
    if len > max_bytes {
        return Err(FileError::TooLarge {
            path: path.to_path_buf(),
            len,
            max: max_bytes,
            what,
        });
    }
    let mut bytes = Vec::with_capacity(usize::try_from(len).unwrap_or(0));
    // `take` bounds the read should the file grow while it is read.
    file.take(max_bytes.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(io_err(path, "read"))?;
    if bytes.len() as u64 > max_bytes {
        return Err(FileError::TooLarge {
            path: path.to_path_buf(),
            len: bytes.len() as u64,
            max: max_bytes,
            what,
        });
    }
    Ok(bytes)
}

/// The identity of an existing file: device and inode on Unix, else the canonical path.
#[derive(Debug, PartialEq, Eq)]
enum Identity {
    #[cfg(unix)]
    Inode(u64, u64),
    #[cfg_attr(unix, allow(dead_code))]
    Canonical(PathBuf),
}

fn identity(path: &Path) -> Option<Identity> {
    let meta = std::fs::metadata(path).ok()?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        Some(Identity::Inode(meta.dev(), meta.ino()))
    }
    #[cfg(not(unix))]
    {
        let _ = meta;
        std::fs::canonicalize(path).ok().map(Identity::Canonical)
    }
}

/// Fails if `output` is the same file as one of `inputs` (through any symbolic or hard
/// link). An output that does not exist yet is none of the inputs.
pub fn check_output_not_input(output: &Path, inputs: &[&Path]) -> Result<(), FileError> {
    let Some(out_id) = identity(output) else {
        return Ok(());
    };
    for input in inputs {
        if identity(input).as_ref() == Some(&out_id) {
            return Err(FileError::OutputIsInput {
                output: output.to_path_buf(),
                input: input.to_path_buf(),
            });
        }
    }
    Ok(())
}

/// `NAME.partial` beside `path`.
pub fn partial_path(path: &Path) -> PathBuf {
    let mut name = path
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(".partial");
    path.with_file_name(name)
}

/// An output file written beside its destination and renamed over it on [`AtomicFile::commit`].
///
/// Until then the destination keeps its previous content; the bytes written so far are in
/// [`partial_path`] (flushed by [`AtomicFile::flush`], made durable by
/// [`AtomicFile::sync`]). Dropped without commit, the partial file stays when it holds data
/// (what a failed or interrupted run had done) and is removed when it is empty.
#[derive(Debug)]
pub struct AtomicFile {
    path: PathBuf,
    partial: PathBuf,
    out: Option<BufWriter<File>>,
    written: u64,
}

impl AtomicFile {
    /// Starts writing `path`. Fails, creating nothing, if `path` exists and is not a regular
    /// file (a device node, a directory, a FIFO), or if its folder cannot be written.
    pub fn create(path: &Path) -> Result<Self, FileError> {
        refuse_non_regular(path)?;
        let partial = partial_path(path);
        refuse_non_regular(&partial)?;
        let file = File::create(&partial).map_err(io_err(&partial, "create"))?;
        Ok(Self {
            path: path.to_path_buf(),
            partial,
            out: Some(BufWriter::new(file)),
            written: 0,
        })
    }

    /// The destination.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Where the bytes are until the commit.
    pub fn partial(&self) -> &Path {
        &self.partial
    }

    /// Bytes written so far.
    pub fn written(&self) -> u64 {
        self.written
    }

    fn writer(&mut self) -> std::io::Result<&mut BufWriter<File>> {
        self.out
            .as_mut()
            .ok_or_else(|| std::io::Error::other("the file was already committed"))
    }

    /// Appends bytes (buffered).
    pub fn write_all(&mut self, bytes: &[u8]) -> Result<(), FileError> {
        let partial = self.partial.clone();
        self.writer()
            .and_then(|w| w.write_all(bytes))
            .map_err(io_err(&partial, "write"))?;
        self.written += bytes.len() as u64;
        Ok(())
    }

    /// Hands the buffered bytes to the operating system (they survive the process being
    /// killed, not the machine losing power).
    pub fn flush(&mut self) -> Result<(), FileError> {
        let partial = self.partial.clone();
        self.writer()
            .and_then(|w| w.flush())
            .map_err(io_err(&partial, "write"))
    }

    /// [`AtomicFile::flush`], then waits until the bytes are on the disk.
    pub fn sync(&mut self) -> Result<(), FileError> {
        self.flush()?;
        let partial = self.partial.clone();
        self.writer()
            .and_then(|w| w.get_ref().sync_data())
            .map_err(io_err(&partial, "sync"))
    }

    /// Makes the written bytes the destination's content: flush, sync, rename over the
    /// destination (which must still be a regular file or absent), sync the folder.
    pub fn commit(mut self) -> Result<PathBuf, FileError> {
        self.sync()?;
        self.out = None;
        refuse_non_regular(&self.path)?;
        std::fs::rename(&self.partial, &self.path).map_err(io_err(&self.path, "rename over"))?;
        if let Some(dir) = self.path.parent() {
            let dir = if dir.as_os_str().is_empty() {
                Path::new(".")
            } else {
                dir
            };
            // Best effort: a folder that cannot be opened or synced still has the file.
            if let Ok(d) = File::open(dir) {
                let _ = d.sync_all();
            }
        }
        Ok(std::mem::take(&mut self.path))
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.writer()?.write(buf)?;
        self.written += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.writer()?.flush()
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if let Some(mut w) = self.out.take() {
            let _ = w.flush();
            drop(w);
            if self.written == 0 {
                let _ = std::fs::remove_file(&self.partial);
            }
        }
    }
}

/// Fails if `path` exists and is not a regular file: what an output may replace by rename (a
/// symbolic link to a regular file is fine: the rename replaces the link, not its target).
pub fn check_replaceable(path: &Path) -> Result<(), FileError> {
    refuse_non_regular(path)
}

fn refuse_non_regular(path: &Path) -> Result<(), FileError> {
    match std::fs::symlink_metadata(path) {
        Err(_) => Ok(()),
        Ok(m) if m.file_type().is_file() => Ok(()),
        Ok(m) if m.file_type().is_symlink() => match std::fs::metadata(path) {
            Ok(t) if !t.file_type().is_file() => Err(FileError::NotRegular {
                path: path.to_path_buf(),
                kind: kind_name(t.file_type()),
            }),
            _ => Ok(()),
        },
        Ok(m) => Err(FileError::NotRegular {
            path: path.to_path_buf(),
            kind: kind_name(m.file_type()),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(unix)]
    fn mkfifo(path: &Path) {
        let ok = std::process::Command::new("mkfifo")
            .arg(path)
            .status()
            .expect("run mkfifo")
            .success();
        assert!(ok, "mkfifo {}", path.display());
    }

    #[cfg(unix)]
    #[test]
    fn a_fifo_is_refused_at_once_instead_of_blocking() {
        let dir = tempfile::tempdir().expect("tempdir");
        let fifo = dir.path().join("map.mdm");
        mkfifo(&fifo);
        let e = open_regular(&fifo).expect_err("a fifo is no regular file");
        assert!(
            matches!(e, FileError::NotRegular { kind: "fifo", .. }),
            "{e}"
        );
        assert!(e.to_string().contains("map.mdm: is a fifo"), "{e}");
        assert_eq!(e.reason(), "is a fifo, not a regular file");
        let e = read_regular(&fifo, 10, "an image").expect_err("fifo");
        assert!(matches!(e, FileError::NotRegular { .. }), "{e}");
    }

    #[test]
    fn directories_and_devices_are_not_regular_files() {
        let dir = tempfile::tempdir().expect("tempdir");
        let e = open_regular(dir.path()).expect_err("directory");
        assert!(
            matches!(
                e,
                FileError::NotRegular {
                    kind: "directory",
                    ..
                }
            ),
            "{e}"
        );
        #[cfg(unix)]
        {
            let e = open_regular(Path::new("/dev/null")).expect_err("device");
            assert!(
                matches!(
                    e,
                    FileError::NotRegular {
                        kind: "character device",
                        ..
                    }
                ),
                "{e}"
            );
        }
    }

    #[test]
    fn read_regular_enforces_its_size_limit() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("a.jpg");
        std::fs::write(&p, [7u8; 100]).expect("write");
        assert_eq!(read_regular(&p, 100, "an image").expect("fits").len(), 100);
        let e = read_regular(&p, 99, "an image").expect_err("too large");
        assert!(
            e.to_string().contains("100 bytes is more than the 99"),
            "{e}"
        );
    }

    #[test]
    fn the_output_cannot_be_an_input_even_through_a_link() {
        let dir = tempfile::tempdir().expect("tempdir");
        let map = dir.path().join("site.mdm");
        std::fs::write(&map, b"map").expect("write");
        let other = dir.path().join("flight.tlog");
        std::fs::write(&other, b"log").expect("write");
        let e = check_output_not_input(&map, &[&other, &map]).expect_err("same file");
        assert!(matches!(e, FileError::OutputIsInput { .. }), "{e}");
        #[cfg(unix)]
        {
            let link = dir.path().join("link.jsonl");
            std::os::unix::fs::symlink(&map, &link).expect("symlink");
            assert!(check_output_not_input(&link, &[&map]).is_err());
        }
        let fresh = dir.path().join("detections.jsonl");
        check_output_not_input(&fresh, &[&map, &other]).expect("a new file is no input");
        check_output_not_input(&other, &[&map]).expect("different files");
    }

    #[test]
    fn an_uncommitted_file_leaves_the_old_output_and_keeps_its_partial() {
        let dir = tempfile::tempdir().expect("tempdir");
        let out = dir.path().join("detections.jsonl");
        std::fs::write(&out, b"last good run\n").expect("write");
        {
            let mut f = AtomicFile::create(&out).expect("create");
            f.write_all(b"frame 1\n").expect("write");
            f.flush().expect("flush");
            // Visible before the commit, as a killed run would leave it.
            assert_eq!(
                std::fs::read(partial_path(&out)).expect("partial"),
                b"frame 1\n"
            );
            assert_eq!(std::fs::read(&out).expect("old"), b"last good run\n");
        }
        assert_eq!(std::fs::read(&out).expect("old"), b"last good run\n");
        assert!(partial_path(&out).exists(), "what was written is kept");

        let f = AtomicFile::create(&out).expect("create");
        drop(f);
        assert!(!partial_path(&out).exists(), "an empty partial is removed");

        let mut f = AtomicFile::create(&out).expect("create");
        f.write_all(b"new run\n").expect("write");
        assert_eq!(f.commit().expect("commit"), out);
        assert_eq!(std::fs::read(&out).expect("new"), b"new run\n");
        assert!(!partial_path(&out).exists());
    }

    #[cfg(unix)]
    #[test]
    fn a_device_or_directory_is_never_replaced() {
        let e = AtomicFile::create(Path::new("/dev/full")).expect_err("device");
        assert!(
            e.to_string().contains("/dev/full: is a character device"),
            "{e}"
        );
        let dir = tempfile::tempdir().expect("tempdir");
        let e = AtomicFile::create(dir.path()).expect_err("directory");
        assert!(
            matches!(
                e,
                FileError::NotRegular {
                    kind: "directory",
                    ..
                }
            ),
            "{e}"
        );
    }
}
