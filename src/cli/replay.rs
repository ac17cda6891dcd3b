//! `owas replay`.

/// Arguments of `owas replay`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `owas replay`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`owas replay` is not available in this build")
}
