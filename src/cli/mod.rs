//! The `owas` command line. One file per subcommand; each has `Args` and `run`.

pub mod bag;
pub mod bench;
pub mod calibrate;
pub mod eval;
pub mod import;
pub mod info;
pub mod node;
pub mod replay;
pub mod synth;
pub mod train;

use clap::{Parser, Subcommand};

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
    /// Benchmarks (forward, training step, side by side with PyTorch).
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
