//! `owas import`.

/// Arguments of `owas import`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `owas import`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`owas import` is not available in this build")
}
