//! `owas synth`.

/// Arguments of `owas synth`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `owas synth`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`owas synth` is not available in this build")
}
