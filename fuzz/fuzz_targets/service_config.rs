//! The service and pipeline config file (`mapdelta.toml`): TOML through the shared loader,
//! every section's checks, the service paths and MAVLink URL, and one environment override.

use std::path::Path;

use mapdelta_pipeline::PipelineConfig;

fn main() {
    afl::fuzz!(|data: &[u8]| {
        let Ok(text) = std::str::from_utf8(data) else {
            return;
        };
        // The first line, if it looks like KEY=VALUE, is an environment override.
        let (env, body) = match text.split_once('\n') {
            Some((first, rest)) if first.starts_with("MAPDELTA_") => {
                let (k, v) = first.split_once('=').unwrap_or((first, ""));
                (vec![(k.to_string(), v.to_string())], rest)
            }
            _ => (Vec::new(), text),
        };
        if let Ok(cfg) = PipelineConfig::from_toml_str_with_env(body, Path::new("fuzz.toml"), env)
        {
            let _ = cfg.mavlink.mavlink_url();
            let _ = cfg.camera.source();
        }
    });
}
