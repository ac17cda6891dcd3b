//! `owas train`.

/// Arguments of `owas train`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `owas train`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`owas train` is not available in this build")
}
