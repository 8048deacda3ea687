//! `mapdelta map` (being written; see the issue tracker).

/// Arguments of `mapdelta map`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `mapdelta map`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`mapdelta map` is not available in this build yet")
}
