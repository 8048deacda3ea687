//! A flight's `frames.csv`.

use std::path::Path;

fn main() {
    afl::fuzz!(|data: &[u8]| {
        if let Ok(text) = std::str::from_utf8(data) {
            let _ = mapdelta_mav::ingest::parse_frames_csv(text, Path::new("frames.csv"));
        }
    });
}
