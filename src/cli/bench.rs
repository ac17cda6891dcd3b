//! `owas bench`.

/// Arguments of `owas bench`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `owas bench`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`owas bench` is not available in this build")
}
