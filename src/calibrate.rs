//! Calibrating a model file: the novelty statistics and thresholds of [`crate::novelty`],
//! measured on frames decided exactly as the node decides them (the runtime's pipeline over
//! training and validation bags), written back into the model. Used by `owas calibrate` and
//! at the end of `owas train`.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

use crate::checkpoint;
use crate::config::{Protocol, RuntimeConfig};
use crate::error::Result;
use crate::novelty::{calibrate, thresholds_on, Calibration, CalibrationOptions, Frames};
use crate::openworld::ScoreKind;
use crate::openworld::{ClusterM, NoveltyDetector};
use crate::replay::{replay_bags, ReplayOptions};
use crate::runtime::Runtime;

/// A replay that writes nothing and keeps every frame, with (`outputs`) or without their
/// logits and features, on every core (the frames are the same for any number of threads).
fn measuring(outputs: bool) -> ReplayOptions {
    ReplayOptions {
        out_dir: None,
        keep_features: outputs,
        keep_logits: outputs,
        feature_frames: None,
        progress: None,
        rosbag2: false,
        jobs: crate::replay::jobs_or_cores(0),
    }
}

/// Labelled frames of bags as the runtime's pipeline decides them, with model classes
/// (unlabelled and novel-class frames left out).
pub fn labelled_frames(rt: &Runtime, bags: &[PathBuf]) -> Result<Frames> {
    let opts = measuring(true);
    let k = rt.class_names.len();
    let dim = rt.meta.model.feat_dim();
    let mut out = Frames::default();
    for r in replay_bags(rt, bags, &opts)? {
        let labelled = r.frames.iter().filter(|f| f.truth >= 0);
        for (j, f) in labelled.enumerate() {
            let Some(c) = rt.classes.known.iter().position(|&c| c as i64 == f.truth) else {
                continue;
            };
            out.feats
                .extend_from_slice(&r.features[j * dim..(j + 1) * dim]);
            out.logits.extend_from_slice(&r.logits[j * k..(j + 1) * k]);
            out.labels.push(c);
        }
    }
    Ok(out)
}

/// The published novelty scores of the known frames of `bags`, as the runtime's pipeline
/// decides them (pooled when it pools).
fn known_scores(rt: &Runtime, bags: &[PathBuf]) -> Result<Vec<f32>> {
    let opts = measuring(false);
    let known = |t: i64| rt.classes.known.iter().any(|&c| c as i64 == t);
    Ok(replay_bags(rt, bags, &opts)?
        .iter()
        .flat_map(|r| &r.frames)
        .filter(|f| f.truth >= 0 && known(f.truth))
        .map(|f| f.score)
        .collect())
}

/// Adds feature statistics, per-score thresholds and the chosen default score to the model
/// at `model`, measured through the pipeline of `config` on `train` and `val` bags, and writes
/// the result to `out` (which may be `model`). The weights are not changed.
pub fn calibrate_model_file(
    model: &Path,
    out: &Path,
    train: &[PathBuf],
    val: &[PathBuf],
    config: &RuntimeConfig,
    opts: &CalibrationOptions,
) -> Result<Calibration> {
    let mut cfg = config.clone();
    // Collection flags nothing novel (a model already normalised may score above 1).
    cfg.novelty.score = Some(ScoreKind::MaxSoftmax);
    cfg.novelty.threshold = Some(f32::MAX);
    // Nothing flagged, nothing clustered: a fixed M spares the warning that `m: auto` needs
    // the statistics this call is about to measure.
    cfg.cluster.m = ClusterM::Fixed(0);
    let mut rt = Runtime::load(&cfg, Some(model))?;
    let train_frames = labelled_frames(&rt, train)?;
    let val_frames = labelled_frames(&rt, val)?;
    tracing::info!(
        train = train_frames.len(),
        val = val_frames.len(),
        "decided frames for the feature statistics"
    );
    let k = rt.class_names.len();
    let dim = rt.meta.model.feat_dim();
    let mut cal = calibrate(&train_frames, &val_frames, dim, k, opts)?;
    cal.info.window = cfg.pipeline.window;
    cal.info.hop = cfg.pipeline.hop;
    cal.info.lookahead = cfg.pipeline.lookahead;
    cal.info.novelty_pool = cfg.pipeline.novelty_pool;
    // The offline protocol's scores have their own distribution (every frame sees its whole
    // sequence), so its thresholds are measured on the same validation bags decided offline.
    let mut off_cfg = cfg.clone();
    off_cfg.protocol = Protocol::Offline;
    off_cfg.novelty.threshold = Some(f32::MAX);
    let off_rt = Runtime::load(&off_cfg, Some(model))?;
    let off_val = labelled_frames(&off_rt, val)?;
    let mut offline = thresholds_on(&cal.stats, &off_val, k, opts.target_id_recall)?;
    if cfg.pipeline.novelty_pool > 1 {
        // Pooled scores depend on the order of the frames, so their thresholds come from the
        // validation bags replayed through the pipeline under the new statistics.
        let stats = std::sync::Arc::new(cal.stats.clone());
        let mut pooled = Vec::with_capacity(cal.thresholds.len());
        for d in &cal.thresholds {
            let collect = NoveltyDetector {
                kind: d.kind,
                threshold: f32::MAX,
            };
            rt.set_novelty(collect, Some(stats.clone()))?;
            let scores = known_scores(&rt, val)?;
            pooled.push(NoveltyDetector::calibrate(
                d.kind,
                &scores,
                opts.target_id_recall,
            )?);
        }
        cal.default = pooled
            .iter()
            .find(|d| d.kind == cal.default.kind)
            .cloned()
            .unwrap_or(cal.default);
        cal.thresholds = pooled;
    }
    // The default score's threshold first.
    offline.sort_by_key(|d| d.kind != cal.default.kind);
    let loaded = checkpoint::load(model, &Device::Cpu)?;
    let mut meta = loaded.meta;
    meta.feature_stats = Some(cal.info.clone());
    meta.thresholds = cal.thresholds.clone();
    meta.score_selection = Some(cal.selection.clone());
    meta.novelty = Some(cal.default.clone());
    meta.calibration_recall = Some(opts.target_id_recall);
    meta.offline_thresholds = offline;
    let extra: Vec<(String, Tensor)> = loaded.extra.into_iter().collect();
    checkpoint::save_with_stats(out, &loaded.model, &meta, Some(&cal.stats), &extra)?;
    Ok(cal)
}
