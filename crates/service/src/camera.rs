//! The live frame source: a folder a camera driver writes JPEG/PNG files into, watched with
//! inotify (through `notify`), never polled.
//!
//! A file counts when it is complete: closed after writing (`IN_CLOSE_WRITE`) or renamed into
//! the folder (`IN_MOVED_TO`, what a driver that writes `x.tmp` and renames it does). A file
//! being written is never read. Its sequence number is the last run of digits of its name
//! (`frame_0012.jpg` is frame 12, paired with CAMERA_TRIGGER seq 12); files without one, and
//! names that are not `.jpg`/`.jpeg`/`.png`, are skipped and counted. Each file is reported
//! once. The watcher's callback never blocks: a full queue drops the frame and counts it.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use mapdelta_pipeline::source::{
    is_image_name, seq_from_filename, FrameData, FrameTime, SourceFrame,
};
use notify::event::{AccessKind, AccessMode, ModifyKind, RenameMode};
use notify::{EventKind, RecursiveMode, Watcher};
use tokio::sync::mpsc;

/// The watched folder cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// The folder does not exist or is not a folder.
    #[error("{}: the camera folder does not exist or is not a folder", path.display())]
    NotAFolder {
        /// The folder.
        path: PathBuf,
    },
    /// inotify refused (too many watches, permissions).
    #[error("{}: cannot watch: {source}", path.display())]
    Watch {
        /// The folder.
        path: PathBuf,
        /// Cause.
        source: notify::Error,
    },
}

/// Counters of the camera source.
#[derive(Debug, Default)]
pub struct CameraStats {
    /// Complete image files seen (each once).
    pub frames: AtomicU64,
    /// Frames dropped because the source queue was full.
    pub queue_full: AtomicU64,
    /// Image files without a sequence number in their name.
    pub unnumbered: AtomicU64,
    /// inotify errors (e.g. its queue overflowed: events were lost).
    pub watch_errors: AtomicU64,
}

/// A running watch; dropping it stops the watch.
pub struct DirCamera {
    _watcher: notify::RecommendedWatcher,
    dir: PathBuf,
    stats: Arc<CameraStats>,
}

impl std::fmt::Debug for DirCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DirCamera")
            .field("dir", &self.dir)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl DirCamera {
    /// Watches `dir`; each complete image file becomes a [`SourceFrame`] (paired by its
    /// trigger sequence number) sent to `tx` without waiting. Files already in the folder are
    /// not frames of this flight and are not reported.
    pub fn start(dir: &Path, tx: mpsc::Sender<SourceFrame>) -> Result<Self, CameraError> {
        if !dir.is_dir() {
            return Err(CameraError::NotAFolder {
                path: dir.to_path_buf(),
            });
        }
        let stats = Arc::new(CameraStats::default());
        let seen = Arc::new(Mutex::new(HashSet::<PathBuf>::new()));
        let cb_stats = Arc::clone(&stats);
        let handler = move |res: notify::Result<notify::Event>| {
            let event = match res {
                Ok(e) => e,
                Err(e) => {
                    cb_stats.watch_errors.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(error = %e, "camera folder watch error: frames may be lost");
                    return;
                }
            };
            let complete = match event.kind {
                EventKind::Access(AccessKind::Close(AccessMode::Write)) => event.paths.first(),
                EventKind::Modify(ModifyKind::Name(RenameMode::To)) => event.paths.first(),
                EventKind::Modify(ModifyKind::Name(RenameMode::Both)) => event.paths.get(1),
                _ => None,
            };
            let Some(path) = complete else { return };
            if !is_image_name(path) {
                return;
            }
            let Some(seq) = seq_from_filename(path) else {
                cb_stats.unnumbered.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(path = %path.display(), "image without a sequence number in its name: skipped");
                return;
            };
            let first_time = seen
                .lock()
                .map(|mut s| s.insert(path.clone()))
                .unwrap_or(true);
            if !first_time {
                return;
            }
            cb_stats.frames.fetch_add(1, Ordering::Relaxed);
            let frame = SourceFrame {
                seq,
                time: FrameTime::Trigger,
                data: FrameData::File(path.clone()),
            };
            if tx.try_send(frame).is_err() {
                cb_stats.queue_full.fetch_add(1, Ordering::Relaxed);
                tracing::debug!(seq, "frame dropped: source queue full");
            }
        };
        let watch_err = |source| CameraError::Watch {
            path: dir.to_path_buf(),
            source,
        };
        let mut watcher = notify::recommended_watcher(handler).map_err(watch_err)?;
        watcher
            .watch(dir, RecursiveMode::NonRecursive)
            .map_err(watch_err)?;
        Ok(Self {
            _watcher: watcher,
            dir: dir.to_path_buf(),
            stats,
        })
    }

    /// Its counters.
    pub fn stats(&self) -> Arc<CameraStats> {
        Arc::clone(&self.stats)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;
    use std::time::Duration;

    async fn next(rx: &mut mpsc::Receiver<SourceFrame>) -> Option<SourceFrame> {
        tokio::time::timeout(Duration::from_secs(5), rx.recv())
            .await
            .ok()
            .flatten()
    }

    #[tokio::test]
    async fn complete_files_are_frames_and_half_written_ones_are_not() {
        let t = tempfile::tempdir().expect("tempdir");
        std::fs::write(t.path().join("0001.jpg"), b"before the start").expect("write");
        let (tx, mut rx) = mpsc::channel(8);
        let cam = DirCamera::start(t.path(), tx).expect("watch");

        // Written in two parts: reported once, after the close.
        let path = t.path().join("frame_0007.jpg");
        let mut f = std::fs::File::create(&path).expect("create");
        f.write_all(b"first half").expect("write");
        f.flush().expect("flush");
        assert!(
            tokio::time::timeout(Duration::from_millis(300), rx.recv())
                .await
                .is_err(),
            "an open file is not a frame yet"
        );
        f.write_all(b" second half").expect("write");
        drop(f);
        let got = next(&mut rx).await.expect("the closed file");
        assert_eq!(got.seq, 7);
        assert_eq!(got.time, FrameTime::Trigger);
        assert_eq!(got.data, FrameData::File(path));

        // Renamed in, as a driver writing a temporary file does.
        let tmp = t.path().join("incoming.tmp");
        std::fs::write(&tmp, b"jpeg").expect("write");
        std::fs::rename(&tmp, t.path().join("0008.jpg")).expect("rename");
        assert_eq!(next(&mut rx).await.expect("renamed in").seq, 8);

        // Skipped: no number, not an image.
        std::fs::write(t.path().join("snapshot.jpg"), b"x").expect("write");
        std::fs::write(t.path().join("0009.txt"), b"x").expect("write");
        std::fs::write(t.path().join("0010.png"), b"png").expect("write");
        assert_eq!(next(&mut rx).await.expect("png").seq, 10);
        let s = cam.stats();
        assert_eq!(s.frames.load(Ordering::Relaxed), 3);
        assert_eq!(s.unnumbered.load(Ordering::Relaxed), 1);
        assert!(DirCamera::start(&t.path().join("none"), mpsc::channel(1).0).is_err());
    }

    #[tokio::test]
    async fn a_full_queue_drops_and_counts_instead_of_blocking_the_watch() {
        let t = tempfile::tempdir().expect("tempdir");
        let (tx, mut rx) = mpsc::channel(1);
        let cam = DirCamera::start(t.path(), tx).expect("watch");
        for i in 0..5 {
            std::fs::write(t.path().join(format!("{i:04}.jpg")), b"x").expect("write");
        }
        let first = next(&mut rx).await.expect("one frame");
        assert_eq!(first.seq, 0);
        let s = cam.stats();
        let deadline = std::time::Instant::now() + Duration::from_secs(5);
        while s.frames.load(Ordering::Relaxed) < 5 && std::time::Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        assert_eq!(s.frames.load(Ordering::Relaxed), 5);
        assert!(s.queue_full.load(Ordering::Relaxed) >= 3);
    }
}
