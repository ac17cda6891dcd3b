//! `owas node`.

/// Arguments of `owas node`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `owas node`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`owas node` is not available in this build")
}
