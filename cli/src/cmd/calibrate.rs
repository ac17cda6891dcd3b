//! `owas calibrate`: adds feature statistics, a threshold per novelty score and the default
//! score (chosen on validation) to an existing model file, without retraining.

use std::path::PathBuf;

use anyhow::Context;

use super::{SetArgs, Shorthands};
use owas::bag::BagReader;
use owas::calibrate::calibrate_model_file;
use owas::config::RuntimeConfig;
use owas::novelty::CalibrationOptions;
use owas::openworld::ScoreKind;
use owas::take::Split;
use owas::train::find_bags;

/// Arguments of `owas calibrate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Model file to calibrate.
    #[arg(long, short)]
    pub model: PathBuf,
    /// Training bags or folders (searched recursively) for the class statistics; bags of the
    /// test split are refused.
    #[arg(long, short, required = true, num_args = 1..)]
    pub data: Vec<PathBuf>,
    /// Validation bags or folders for the thresholds and the choice of the default score.
    #[arg(long, required = true, num_args = 1..)]
    pub val: Vec<PathBuf>,
    /// Runtime config whose pipeline (window, hop, lookahead, sync) decides the frames that
    /// are measured; defaults apply without it.
    #[arg(long, short)]
    pub config: Option<PathBuf>,
    #[command(flatten)]
    pub sets: SetArgs,
    /// Output model file (default: overwrite --model).
    #[arg(long, short)]
    pub out: Option<PathBuf>,
    /// Share of validation ID frames every threshold keeps known.
    #[arg(long, default_value_t = owas::openworld::DEFAULT_TARGET_ID_RECALL)]
    pub target_id_recall: f64,
    /// Default score unless another separates held-out classes clearly better.
    #[arg(long, default_value = "max_softmax", value_parser = parse_score)]
    pub fallback: ScoreKind,
    /// One threshold on the raw scores, without the per-predicted-class normalisation.
    #[arg(long)]
    pub no_class_norm: bool,
}

fn parse_score(s: &str) -> Result<ScoreKind, String> {
    ScoreKind::ALL
        .into_iter()
        .find(|k| k.name() == s)
        .ok_or_else(|| {
            format!(
                "unknown score `{s}` (one of {})",
                ScoreKind::ALL.map(|k| k.name()).join(", ")
            )
        })
}

/// Runs `owas calibrate`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg: RuntimeConfig = args
        .sets
        .load(args.config.as_deref(), Shorthands::default())?;
    let train = find_bags(&args.data)?;
    let val = find_bags(&args.val)?;
    if train.is_empty() || val.is_empty() {
        anyhow::bail!(
            "calibration needs training and validation bags ({} and {} found)",
            train.len(),
            val.len()
        );
    }
    for b in train.iter().chain(&val) {
        let r = BagReader::open(b)?;
        let split = r
            .owas_metadata()
            .and_then(|m| m.get("split"))
            .and_then(|s| Split::parse(s));
        if split == Some(Split::Test) {
            anyhow::bail!(
                "{} is a test-split bag: calibrating on it would leak the test set",
                b.display()
            );
        }
    }
    let opts = CalibrationOptions {
        target_id_recall: args.target_id_recall,
        fallback: args.fallback,
        class_norm: !args.no_class_norm,
        ..CalibrationOptions::default()
    };
    let out = args.out.clone().unwrap_or_else(|| args.model.clone());
    let cal = calibrate_model_file(&args.model, &out, &train, &val, &cfg, &opts)
        .with_context(|| format!("calibrating {}", args.model.display()))?;
    println!(
        "feature statistics: {} classes, {} training frames, k-NN bank {}",
        cal.info.frames_per_class.len(),
        cal.info.frames_per_class.iter().sum::<usize>(),
        cal.info.bank
    );
    println!("held-out-class AUROC on validation (mean over classes):");
    for a in &cal.selection.aurocs {
        println!("  {:<12} {:.2}", a.score.name(), a.auroc);
    }
    for d in &cal.thresholds {
        println!(
            "threshold {:<12} {:.4} ({:.0}% ID recall)",
            d.kind.name(),
            d.threshold,
            100.0 * opts.target_id_recall
        );
    }
    println!(
        "default score: {} (fallback {}, margin {} points)",
        cal.selection.chosen.name(),
        cal.selection.fallback.name(),
        cal.selection.margin
    );
    println!("model: {}", out.display());
    Ok(())
}
