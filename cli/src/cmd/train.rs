//! `owas train`.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;

use owas_train::{device_by_name, RunOptions, TrainConfig};

use super::{SetArgs, Shorthands};
use owas::train as owas_train;

/// Arguments of `owas train`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Training config (YAML), e.g. config/train_bimacs_small.yaml.
    #[arg(long)]
    pub config: PathBuf,
    /// Continue from the output folder's last.safetensors.
    #[arg(long)]
    pub resume: bool,
    /// Compute device: cpu, cuda or cuda:N (cuda needs a build with --features cuda).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Output folder (shorthand for `--set output=DIR`).
    #[arg(long)]
    pub output: Option<PathBuf>,
    /// Number of epochs (shorthand for `--set optim.epochs=N`).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Seed (shorthand for `--set seed=N`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Start from this model file's weights (shorthand for `--set init=MODEL`): fine-tune a
    /// model, or train a finished one on, with a fresh optimiser.
    #[arg(long, value_name = "MODEL")]
    pub init: Option<PathBuf>,
    #[command(flatten)]
    pub sets: SetArgs,
    /// Stop after this many epochs in total (resume later with --resume).
    #[arg(long)]
    pub stop_after: Option<usize>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Exit 0 when damaged bags were salvaged (every bag readable); without it, any damaged
    /// or unreadable bag makes the command fail after training.
    #[arg(long)]
    pub allow_damaged: bool,
}

/// Runs `owas train`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let flags = Shorthands::default()
        .flag("output", args.output.as_ref())?
        .flag("optim.epochs", args.epochs)?
        .flag("seed", args.seed)?
        .flag("init", args.init.as_ref())?;
    let cfg: TrainConfig = args.sets.load(Some(&args.config), flags)?;
    let device = device_by_name(&args.device)?;
    let curves = cfg.output.join("curves.png");
    let opts = RunOptions {
        resume: args.resume,
        stop_after: args.stop_after,
        progress: if args.quiet {
            None
        } else {
            crate::progress::Bars::shared()
        },
        // Redrawn after every epoch, so an interrupted run still has its curves.
        epoch_done: Some(Arc::new(move |history| {
            if let Err(e) = crate::plot::training_curves(&curves, history) {
                tracing::warn!("could not draw the training curves: {e}");
            }
        })),
    };
    let s = owas_train::run(&cfg, &device, &opts)
        .with_context(|| format!("training with {}", args.config.display()))?;
    println!(
        "trained {} epochs on {} windows ({} dropped for novel-class frames)",
        s.history.len(),
        s.windows,
        s.windows_dropped_novel
    );
    println!(
        "best epoch {}: validation accuracy {:.2}%, loss {:.4}",
        s.best_epoch,
        100.0 * s.best_val.acc,
        s.best_val.loss
    );
    if let Some(t) = &s.threshold {
        println!(
            "novelty threshold ({:?}) = {:.4} for {:.0}% ID recall",
            t.kind,
            t.threshold,
            100.0 * cfg.calibration.target_id_recall
        );
    }
    println!(
        "model: {}\nlast:  {}\nlog:   {}",
        s.best.display(),
        s.last.display(),
        cfg.output.join("metrics.jsonl").display()
    );
    if !s.damaged_bags.is_empty() {
        let unreadable = s
            .damaged_bags
            .iter()
            .filter(|(_, h)| h.status == owas::bag::BagStatus::Unreadable)
            .count();
        for (p, h) in &s.damaged_bags {
            println!("damaged bag {}: {}", p.display(), h.describe());
        }
        if !(args.allow_damaged && unreadable == 0) {
            anyhow::bail!(
                "{} bags damaged ({} salvaged, {unreadable} unreadable); the model was trained \
                 on what could be read{}",
                s.damaged_bags.len(),
                s.damaged_bags.len() - unreadable,
                if unreadable == 0 {
                    "; --allow-damaged accepts a salvage"
                } else {
                    ""
                }
            );
        }
    }
    Ok(())
}
