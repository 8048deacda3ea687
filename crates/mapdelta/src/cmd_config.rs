//! `mapdelta config`: check a config file, or print the commented default.

use std::path::PathBuf;

use anyhow::Context as _;
use mapdelta_pipeline::PipelineConfig;
use mapdelta_service::ServicePaths;

/// The commented default configuration (config/mapdelta.toml), built in.
const DEFAULT_CONFIG: &str = include_str!("../../../config/mapdelta.toml");

/// Arguments of `mapdelta config`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: ConfigCommand,
}

#[derive(Debug, clap::Subcommand)]
enum ConfigCommand {
    /// Parse and check a config file (with the environment's MAPDELTA_<SECTION>__<KEY>
    /// overrides); print the paths it resolves to.
    Check {
        /// The config file.
        file: PathBuf,
    },
    /// Print the default configuration, every key commented.
    Default,
}

/// Runs `mapdelta config`.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        ConfigCommand::Default => {
            outln!("{}", DEFAULT_CONFIG.trim_end());
            Ok(())
        }
        ConfigCommand::Check { file } => {
            let cfg = PipelineConfig::from_file(&file).context("checking the config")?;
            let dir = file
                .parent()
                .map(std::path::Path::to_path_buf)
                .unwrap_or_default();
            let paths = ServicePaths::resolve(&cfg, &dir)
                .with_context(|| format!("in {}", file.display()))?;
            outln!("{}: OK", file.display());
            outln!("  map      {}", paths.map.display());
            outln!("  rig      {}", paths.rig.display());
            outln!("  journal  {}", paths.journal.display());
            outln!("  camera   {}", paths.camera_dir.display());
            outln!(
                "  mavlink  {}",
                cfg.mavlink
                    .mavlink_url()
                    .map_err(|e| anyhow::anyhow!("{}: {}", e.key, e.reason))?
            );
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_built_in_default_parses() {
        PipelineConfig::from_toml_str(DEFAULT_CONFIG, std::path::Path::new("default"))
            .expect("the default config");
    }
}
