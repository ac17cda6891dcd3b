//! `owas info`.

/// Arguments of `owas info`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `owas info`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`owas info` is not available in this build")
}
