//! `mapdelta features` (being written; see the issue tracker).

/// Arguments of `mapdelta features`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `mapdelta features`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`mapdelta features` is not available in this build yet")
}
