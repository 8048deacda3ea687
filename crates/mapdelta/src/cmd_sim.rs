//! `mapdelta sim` (being written; see the issue tracker).

/// Arguments of `mapdelta sim`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `mapdelta sim`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`mapdelta sim` is not available in this build yet")
}
