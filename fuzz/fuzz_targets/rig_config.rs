//! The camera-and-mount file (`rig.toml`): TOML through the shared config loader and the
//! rig's own checks.

use std::path::Path;

fn main() {
    afl::fuzz!(|data: &[u8]| {
        if let Ok(text) = std::str::from_utf8(data) {
            let _ = mapdelta_mav::RigConfig::from_toml_str(text, Path::new("rig.toml"));
        }
    });
}
