//! `owas eval`.

/// Arguments of `owas eval`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `owas eval`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`owas eval` is not available in this build")
}
