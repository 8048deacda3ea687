//! One message source for both inputs: a `.tlog` file or a live link, yielding the same
//! [`StampedMessage`] stream.

use std::fs::File;
use std::path::{Path, PathBuf};

use crate::live::{LinkConfig, LinkError, LiveLink};
use crate::message::StampedMessage;
use crate::tlog::{TlogError, TlogReader, TlogReaderConfig, TlogStats};

/// A source failure.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// `.tlog` I/O.
    #[error(transparent)]
    Tlog(#[from] TlogError),
    /// Live link.
    #[error(transparent)]
    Link(#[from] LinkError),
}

/// A `.tlog` file or a live link.
pub enum MessageSource {
    /// Recorded flight (reads are small blocking reads of a local file).
    Tlog(TlogReader<File>),
    /// Live link.
    Live(LiveLink),
}

/// Does `spec` name a `.tlog` file (`file:PATH`, or a path ending in `.tlog`) rather than a link?
pub fn tlog_path(spec: &str) -> Option<PathBuf> {
    if let Some(p) = spec.strip_prefix("file:") {
        return Some(PathBuf::from(p));
    }
    let p = Path::new(spec);
    p.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("tlog"))
        .then(|| p.to_path_buf())
}

impl MessageSource {
    /// Open `spec`: a `.tlog` path (or `file:PATH`), else a MAVLink URL (`udpin:`, `udpout:`,
    /// `tcpout:`, `tcpin:`, `serial:`) with the other settings from `link`.
    pub async fn open(
        spec: &str,
        tlog: TlogReaderConfig,
        link: LinkConfig,
    ) -> Result<Self, SourceError> {
        match tlog_path(spec) {
            Some(path) => Ok(MessageSource::Tlog(TlogReader::open(&path, tlog)?)),
            None => Ok(MessageSource::Live(
                LiveLink::connect(LinkConfig {
                    url: spec.to_string(),
                    ..link
                })
                .await?,
            )),
        }
    }

    /// The next message; `None` at the end of a `.tlog` (a live link never ends by itself).
    pub async fn next(&mut self) -> Option<Result<StampedMessage, SourceError>> {
        match self {
            MessageSource::Tlog(r) => r.next().map(|m| m.map_err(SourceError::from)),
            MessageSource::Live(l) => Some(l.recv().await.map_err(SourceError::from)),
        }
    }

    /// Counters of a `.tlog` source (damage found so far).
    pub fn tlog_stats(&self) -> Option<TlogStats> {
        match self {
            MessageSource::Tlog(r) => Some(r.stats()),
            MessageSource::Live(_) => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_kinds() {
        assert_eq!(tlog_path("flight.tlog"), Some(PathBuf::from("flight.tlog")));
        assert_eq!(tlog_path("file:/x/y.bin"), Some(PathBuf::from("/x/y.bin")));
        assert_eq!(tlog_path("udpin:0.0.0.0:14540"), None);
        assert_eq!(tlog_path("serial:/dev/ttyS1:921600"), None);
    }

    #[tokio::test]
    async fn tlog_source_yields_the_fixture_and_bad_urls_fail_clearly() {
        let path =
            mapdelta_testdata::require_shared!("fixtures/chimney/flights/nochange/flight.tlog");
        let path = path.to_str().expect("a UTF-8 fixture path");
        let mut src = tokio::time::timeout(
            std::time::Duration::from_secs(10),
            MessageSource::open(path, TlogReaderConfig::default(), LinkConfig::default()),
        )
        .await
        .expect("open timed out")
        .expect("open");
        let mut n = 0;
        while let Some(m) = tokio::time::timeout(std::time::Duration::from_secs(10), src.next())
            .await
            .expect("next timed out")
        {
            m.expect("message");
            n += 1;
        }
        assert_eq!(n, 1402);
        let bad = tokio::time::timeout(
            std::time::Duration::from_secs(10),
            MessageSource::open(
                "carrier-pigeon:1",
                TlogReaderConfig::default(),
                LinkConfig::default(),
            ),
        )
        .await
        .expect("open timed out");
        let msg = bad.map(|_| ()).expect_err("bad url").to_string();
        assert!(msg.contains("carrier-pigeon:1"), "{msg}");
        let missing = tokio::time::timeout(
            std::time::Duration::from_secs(10),
            MessageSource::open(
                "/nonexistent/x.tlog",
                TlogReaderConfig::default(),
                LinkConfig::default(),
            ),
        )
        .await
        .expect("open timed out")
        .map(|_| ())
        .expect_err("missing file")
        .to_string();
        assert!(missing.contains("/nonexistent/x.tlog"), "{missing}");
    }
}
