//! `owas info`: what a model file or a training config describes.

use std::path::PathBuf;

use candle_core::Device;

use owas::checkpoint;
use owas::model::{Config, Model};
use owas::train::TrainConfig;

/// Arguments of `owas info`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A model file (`*.safetensors`) or a training config (`*.yaml`).
    pub path: PathBuf,
    /// Overrides of a training config (e.g. `--set model.encoder_widths=[32,32,64]`).
    #[command(flatten)]
    pub sets: super::SetArgs,
}

fn summary(cfg: &Config) -> anyhow::Result<()> {
    let m = Model::init(cfg, &Device::Cpu)?;
    println!(
        "layout:        {} ({} nodes)",
        cfg.layout,
        m.net.num_nodes()
    );
    println!(
        "encoder:       {} (engine: {})",
        cfg.encoder.name(),
        if owas::model::fast::FastEpgcn::covers(cfg) {
            "fast"
        } else {
            "candle; the fast engine does not implement this encoder"
        }
    );
    if cfg.decoder == owas::model::DecoderKind::Tfgcn {
        let d = owas::model::tfgcn::decoder_widths(cfg.encoder_widths);
        println!(
            "decoder:       tfgcn (UQ-TFGCN's head: bottlenecks {d:?}, pyramid pooling, separable-conv classifier; spectral norm coefficient {})",
            owas::model::tfgcn::SN_COEFF
        );
        println!("widths:        encoder {:?}", cfg.encoder_widths);
        println!(
            "features:      feat {} channels (the classifier feature), feat_head the same",
            cfg.feat_dim()
        );
    } else {
        println!(
            "decoder:       {} ({}; classifier: {})",
            cfg.decoder.name(),
            cfg.decoder.describe(),
            cfg.classifier_kind().describe()
        );
        println!(
            "widths:        encoder {:?}, jpu {}, teu {}",
            cfg.encoder_widths, cfg.jpu_width, cfg.teu_width
        );
        println!(
            "features:      feat {} channels, feat_head {}",
            cfg.feat_dim(),
            cfg.feat_dim() / 4
        );
    }
    println!(
        "classes ({}):  {}",
        cfg.num_classes(),
        cfg.classes.join(", ")
    );
    println!("parameters:    {}", m.num_params());
    Ok(())
}

/// Runs `owas info`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let ext = args.path.extension().and_then(|e| e.to_str()).unwrap_or("");
    if ext == "yaml" || ext == "yml" {
        let cfg: TrainConfig = args
            .sets
            .load(Some(&args.path), super::Shorthands::default())?;
        println!("training config {}", args.path.display());
        summary(&cfg.model_config()?)?;
        println!("novel classes: {}", cfg.novel_classes()?.join(", "));
        return Ok(());
    }
    if !args.sets.set.is_empty() {
        anyhow::bail!("--set applies to a training config, not to a model file");
    }
    let meta = checkpoint::read_meta(&args.path)?;
    println!("model file {}", args.path.display());
    summary(&meta.model)?;
    println!("novel classes: {}", meta.novel_classes.join(", "));
    match &meta.novelty {
        Some(d) => println!(
            "novelty:       {} > {:.4} is novel (default){}",
            d.kind.name(),
            d.threshold,
            meta.calibration_recall
                .map(|r| format!(" (calibrated for {:.0}% ID recall)", 100.0 * r))
                .unwrap_or_default()
        ),
        None => println!("novelty:       not calibrated"),
    }
    for d in meta
        .thresholds
        .iter()
        .filter(|d| Some(d.kind) != meta.novelty.as_ref().map(|n| n.kind))
    {
        println!("               also {} > {:.4}", d.kind.name(), d.threshold);
    }
    if !meta.offline_thresholds.is_empty() {
        println!(
            "offline:       {} (the offline protocol's thresholds, whole sequences)",
            meta.offline_thresholds
                .iter()
                .map(|d| format!("{} > {:.4}", d.kind.name(), d.threshold))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    match &meta.feature_stats {
        Some(f) => println!(
            "feature stats: {} classes ({} training frames), shared covariance over {} \
             channels, k-NN bank {} (k = {}); decided frames of window {}, hop {}, lookahead {}; \
             thresholds at novelty pool {}",
            f.frames_per_class.len(),
            f.frames_per_class.iter().sum::<usize>(),
            f.dim,
            f.bank,
            f.knn_k,
            f.window,
            f.hop,
            f.lookahead,
            f.novelty_pool
        ),
        None => println!("feature stats: none (max_softmax, max_logit and energy only)"),
    }
    // What `cluster.m: auto` will work with: the known classes' spread in whitened units.
    let stats = checkpoint::load(&args.path, &Device::Cpu)?.stats;
    match &stats {
        Some(st) => println!(
            "pseudo-classes: cluster.m auto supported; known-class spread {:.3} whitened units ({})",
            st.spread(),
            if st.spread_measured() {
                "90th percentile measured on validation"
            } else {
                "assumed Gaussian: calibrated before the spread was stored; `owas calibrate` measures it"
            }
        ),
        None => println!(
            "pseudo-classes: cluster.m auto needs feature statistics; without them M is the novel classes' number"
        ),
    }
    if let Some(st) = &stats {
        let kinds = st.normalised_scores();
        if kinds.is_empty() {
            println!("class norm:    none (one threshold for every predicted class)");
        } else {
            println!(
                "class norm:    {} normalised per predicted class (mean and spread of the \
                 validation known frames given that class)",
                kinds
                    .iter()
                    .map(|k| k.name())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
    }
    if let Some(sel) = &meta.score_selection {
        println!(
            "score choice:  {} on validation, {} held-out classes: {}",
            sel.chosen.name(),
            sel.held_out.len(),
            sel.aurocs
                .iter()
                .map(|a| format!("{} {:.2}", a.score.name(), a.auroc))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    if let Some(t) = &meta.training {
        if let (Some(e), Some(a)) = (t.get("epoch"), t.get("val_acc")) {
            println!(
                "training:      epoch {e}, validation accuracy {:.2}%",
                100.0 * a.as_f64().unwrap_or(f64::NAN)
            );
        }
    }
    Ok(())
}
