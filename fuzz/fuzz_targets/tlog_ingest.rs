//! A QGroundControl `.tlog` through the reader, every message through MAVLink ingest, then
//! pairing of the first frames: the whole telemetry path of `replay`.

use std::path::Path;

use mapdelta_geom::geodesy::Geodetic;
use mapdelta_mav::ingest::{IngestConfig, TelemetryState};
use mapdelta_mav::tlog::{TlogReader, TlogReaderConfig};
use mapdelta_mav::RigConfig;

fn main() {
    let rig = RigConfig::from_toml_str(
        include_str!("../../config/rig.toml"),
        Path::new("config/rig.toml"),
    )
    .expect("the bundled rig parses");
    let origin = Geodetic {
        lat_deg: 30.2862,
        lon_deg: -97.7365,
        h_ellipsoid_m: 180.0,
    };
    afl::fuzz!(|data: &[u8]| {
        let mut reader = TlogReader::with_name(
            std::io::Cursor::new(data),
            Path::new("fuzz.tlog"),
            TlogReaderConfig::default(),
        );
        let mut state = TelemetryState::new(IngestConfig::default(), origin);
        let mut n = 0u32;
        while let Ok(Some(m)) = reader.next_message() {
            state.handle(&m);
            n += 1;
            if n > 100_000 {
                break;
            }
        }
        let _ = reader.stats();
        for seq in 0..4 {
            let _ = state.pair_trigger(seq, &rig);
            let _ = state.pair_frame(seq, 1_717_254_601_936_598 + u64::from(seq) * 100_000, &rig);
        }
    });
}
