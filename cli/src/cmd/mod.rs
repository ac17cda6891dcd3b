//! The subcommands. One file per subcommand; each has `Args` and `run`.

pub mod bag;
pub mod bench;
pub mod calibrate;
pub mod eval;
pub mod import;
pub mod info;
pub mod node;
pub mod replay;
pub mod synth;
pub mod table;
pub mod train;

use std::path::Path;

use clap::{Parser, Subcommand};

use owas::config::{Loadable, Override};

/// Open-world action segmentation for robots (EPGCN).
#[derive(Debug, Parser)]
#[command(name = "owas", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Describe a model file or config: layout, widths, classes, parameter counts.
    Info(info::Args),
    /// Generate the synthetic open-world benchmark as MCAP bags.
    Synth(synth::Args),
    /// Import a real dataset (Bimacs, H2O) into MCAP bags.
    Import(import::Args),
    /// Train a model on bags.
    Train(train::Args),
    /// Run the online pipeline over bags and write outputs (and a report with ground truth).
    Replay(replay::Args),
    /// Add feature statistics, per-score thresholds and a default score to a model file.
    Calibrate(calibrate::Args),
    /// The paper's evaluation protocol: closed-set, open-set and OOD tests.
    Eval(eval::Args),
    /// Run the ROS 2 node.
    Node(node::Args),
    /// Benchmarks (forward, training step, side by side with PyTorch; the node over DDS).
    Bench(bench::Args),
    /// Inspect a bag, or repair a damaged one.
    Bag(bag::Args),
}

/// Runs the parsed command.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Info(a) => info::run(a),
        Command::Synth(a) => synth::run(a),
        Command::Import(a) => import::run(a),
        Command::Train(a) => train::run(a),
        Command::Replay(a) => replay::run(a),
        Command::Calibrate(a) => calibrate::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Node(a) => node::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Bag(a) => bag::run(a),
    }
}

/// `--set KEY=VALUE`, flattened into every command that reads a config file.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct SetArgs {
    /// Override a config key: a dotted key (`pipeline.hop=8`, `data.train.0=bags/train`) and
    /// a YAML value (`noise_mm=[2,4]`, `novelty.threshold=~`). Repeatable; applied in order,
    /// after the config file and the command's dedicated flags, so a later one wins.
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = parse_override)]
    pub set: Vec<Override>,
}

pub(crate) fn parse_override(s: &str) -> Result<Override, String> {
    s.parse().map_err(|e| match e {
        owas::Error::Config(m) => m,
        other => other.to_string(),
    })
}

impl SetArgs {
    /// Loads the config at `path` (none: the defaults) with the command's dedicated flags
    /// (`shorthands`, each the same as a `--set`) and then the `--set` overrides applied.
    pub(crate) fn load<T: Loadable>(
        &self,
        path: Option<&Path>,
        shorthands: Shorthands,
    ) -> anyhow::Result<T> {
        let mut sets = shorthands.0;
        sets.extend(self.set.iter().cloned());
        Ok(owas::config::load(path, &sets)?)
    }
}

/// The dedicated flags of a command that were given, as the overrides they stand for.
#[derive(Debug, Default)]
pub(crate) struct Shorthands(Vec<Override>);

impl Shorthands {
    /// Adds `key=value` when the flag was given.
    pub(crate) fn flag<V: serde::Serialize>(
        mut self,
        key: &str,
        value: Option<V>,
    ) -> anyhow::Result<Self> {
        if let Some(v) = value {
            self.0.push(Override::new(key, v)?);
        }
        Ok(self)
    }
}
