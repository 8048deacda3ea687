//! `mapdelta classify` (being written; see the issue tracker).

/// Arguments of `mapdelta classify`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `mapdelta classify`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`mapdelta classify` is not available in this build yet")
}
