//! Training EPGCN (and the ablation rows) on bags, through the same frame assembly as the node.
//!
//! Recipe (EPGCN-SPEC §5): SGD with Nesterov momentum and weight decay, exponential learning
//! rate decay per epoch, windows of `window` frames cut every `stride` frames from training
//! takes (windows touching a novel-class frame are dropped), random rotation / scale / shift,
//! Mixup with λ ~ Beta(α, α), cross-entropy ignoring unlabelled frames plus β·(L_intra + L_inter)
//! on the decoder features. Validation each epoch keeps the best checkpoint (accuracy, ties by
//! loss); the novelty threshold is calibrated on validation ID frames at the end.
//!
//! Every random choice of epoch `e` comes from a generator seeded with `(seed, e)`, so a run
//! resumed after epoch `e` continues exactly as the uninterrupted run would have.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{backprop::GradStore, Device, Tensor, Var};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Beta, Distribution};
use serde::{Deserialize, Serialize};

use crate::bag::{BagHealth, BagStatus};
use crate::checkpoint::{self, ModelMeta};
use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::loss::{self, TcConfig, TemporalClustering, IGNORE};
use crate::model::{
    runner::batch_input, ClassifierKind, Config as ModelConfig, DecoderKind, Mode, Model,
};
use crate::openworld::{score_frame, NoveltyDetector, ScoreKind};
use crate::stream::{assemble_take, SyncConfig};

/// Where training data comes from and how it is cut.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Bags or folders of bags (`*.mcap`, searched recursively) for training.
    pub train: Vec<PathBuf>,
    /// Bags or folders of bags for validation.
    pub val: Vec<PathBuf>,
    /// Window length in frames.
    #[serde(default = "d_window")]
    pub window: usize,
    /// Frames between window starts.
    #[serde(default = "d_stride")]
    pub stride: usize,
    /// Novel classes (names) held out of training; default: the layout's.
    #[serde(default)]
    pub novel_classes: Option<Vec<String>>,
    /// Frame assembly from messages (the node's settings).
    #[serde(default)]
    pub sync: SyncConfig,
}
fn d_window() -> usize {
    120
}
fn d_stride() -> usize {
    10
}

/// The architecture to train (the classes come from the layout's known classes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArchConfig {
    pub decoder: DecoderKind,
    #[serde(default)]
    pub classifier: Option<ClassifierKind>,
    pub encoder_widths: [usize; 3],
    #[serde(default = "d_jpu")]
    pub jpu_width: usize,
    #[serde(default = "d_teu")]
    pub teu_width: usize,
}
fn d_jpu() -> usize {
    64
}
fn d_teu() -> usize {
    134
}

/// Which features the temporal clustering loss acts on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TcOn {
    /// The decoder map averaged over nodes (`feat`; EPGCN).
    Decoder,
    /// Encoder tap G4 averaged over nodes (an ablation row).
    G4,
}

/// Loss terms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    /// Mixup on inputs.
    pub mixup: bool,
    /// α of λ ~ Beta(α, α).
    #[serde(default = "d_alpha")]
    pub mixup_alpha: f64,
    /// The temporal clustering loss.
    pub temporal_clustering: bool,
    #[serde(default = "d_tc_on")]
    pub tc_on: TcOn,
    #[serde(default)]
    pub tc: TcConfig,
}
fn d_alpha() -> f64 {
    0.2
}
fn d_tc_on() -> TcOn {
    TcOn::Decoder
}

/// Optimiser and schedule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    pub lr: f64,
    pub momentum: f64,
    pub nesterov: bool,
    pub weight_decay: f64,
    /// Learning rate factor per epoch.
    pub lr_decay: f64,
    pub batch_size: usize,
    pub epochs: usize,
}

/// Random augmentation of each training window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AugmentConfig {
    /// Rotation about the vertical (y) axis, uniform in ±degrees.
    pub rotation_deg: f64,
    /// Scale, uniform in [lo, hi].
    pub scale: [f64; 2],
    /// Shift per axis, uniform in ±shift (data units: mm for bimacs, m for h2o).
    pub shift: f64,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            rotation_deg: 10.0,
            scale: [0.9, 1.1],
            shift: 0.0,
        }
    }
}

/// Novelty threshold calibration after training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationConfig {
    /// The default score; with `feature_stats`, the fallback that stays default unless
    /// another score separates held-out validation classes clearly better.
    pub score: ScoreKind,
    /// Fraction of validation ID frames that must stay known.
    pub target_id_recall: f64,
    /// Measure the decoder-feature statistics of the best model through the online pipeline
    /// (training bags), calibrate every score and choose the default one on validation
    /// ([`crate::novelty`]).
    #[serde(default = "d_true")]
    pub feature_stats: bool,
}

fn d_true() -> bool {
    true
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        Self {
            score: ScoreKind::MaxSoftmax,
            target_id_recall: 0.95,
            feature_stats: true,
        }
    }
}

/// A whole training run, as read from `config/*.yaml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub layout: String,
    pub seed: u64,
    /// Output folder: checkpoints, metrics log, curves.
    pub output: PathBuf,
    pub data: DataConfig,
    pub model: ArchConfig,
    pub loss: LossConfig,
    pub optim: OptimConfig,
    #[serde(default)]
    pub augment: AugmentConfig,
    #[serde(default)]
    pub calibration: CalibrationConfig,
}

impl TrainConfig {
    /// Reads and checks a YAML config ([`crate::config::load`] without overrides).
    pub fn from_file(path: &Path) -> Result<Self> {
        crate::config::load(Some(path), &[])
    }

    /// Consistency checks with messages that name the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(Error::Config(m.to_string()));
        let layout = Layout::by_name(&self.layout)?;
        if self.data.window == 0 || self.data.window % 4 != 0 {
            return bad("data.window must be a positive multiple of 4");
        }
        if self.data.stride == 0 {
            return bad("data.stride must be >= 1");
        }
        if self.optim.batch_size == 0 || self.optim.epochs == 0 {
            return bad("optim.batch_size and optim.epochs must be >= 1");
        }
        if !(self.optim.lr > 0.0) || !(0.0..1.0).contains(&self.optim.momentum) {
            return bad("optim.lr must be > 0 and optim.momentum in [0, 1)");
        }
        if !(self.loss.mixup_alpha > 0.0) {
            return bad("loss.mixup_alpha must be > 0");
        }
        if self.augment.scale[0] <= 0.0 || self.augment.scale[0] > self.augment.scale[1] {
            return bad("augment.scale must be [lo, hi] with 0 < lo <= hi");
        }
        if let Some(n) = &self.data.novel_classes {
            for c in n {
                if layout.class_id(c).is_none() {
                    return Err(Error::Config(format!(
                        "data.novel_classes: `{c}` is not a {} class",
                        layout.name
                    )));
                }
            }
        }
        self.model_config()?.validate()?;
        if self.calibration.score.needs_features() && !self.calibration.feature_stats {
            return bad("calibration.score needs calibration.feature_stats: true");
        }
        if self.loss.temporal_clustering {
            let d = self.tc_feat_dim()?;
            let k = self.known_classes()?.len();
            if d < k {
                return Err(Error::Config(format!(
                    "the clustering loss needs a feature width >= {k} classes, the model gives {d}"
                )));
            }
        }
        Ok(())
    }

    /// Names of the novel classes.
    pub fn novel_classes(&self) -> Result<Vec<String>> {
        let layout = Layout::by_name(&self.layout)?;
        Ok(match &self.data.novel_classes {
            Some(n) => n.clone(),
            None => layout
                .novel_classes
                .iter()
                .map(|&i| layout.class_names[i].clone())
                .collect(),
        })
    }

    /// Layout ids of the known classes, in layout order (= model class order).
    pub fn known_classes(&self) -> Result<Vec<usize>> {
        let layout = Layout::by_name(&self.layout)?;
        let novel = self.novel_classes()?;
        Ok((0..layout.num_classes())
            .filter(|&c| !novel.contains(&layout.class_names[c]))
            .collect())
    }

    /// Width of the features the temporal clustering loss acts on.
    pub fn tc_feat_dim(&self) -> Result<usize> {
        Ok(match self.loss.tc_on {
            TcOn::Decoder => self.model_config()?.feat_dim(),
            TcOn::G4 => self.model.encoder_widths[0],
        })
    }

    /// The model configuration this run trains.
    pub fn model_config(&self) -> Result<ModelConfig> {
        let layout = Layout::by_name(&self.layout)?;
        let classes = self
            .known_classes()?
            .iter()
            .map(|&c| layout.class_names[c].clone())
            .collect();
        Ok(ModelConfig {
            layout: self.layout.clone(),
            classes,
            decoder: self.model.decoder,
            classifier: self.model.classifier,
            encoder_widths: self.model.encoder_widths,
            jpu_width: self.model.jpu_width,
            teu_width: self.model.teu_width,
            in_channels: 3,
        })
    }
}

/// One take ready for training: coordinates `[T, V, 3]` and model-class labels (−1 = none).
#[derive(Debug, Clone)]
pub struct Sequence {
    pub name: String,
    pub coords: Vec<f32>,
    /// Model class per frame; −1 unlabelled; [`NOVEL`] for a novel-class frame.
    pub labels: Vec<i64>,
}

/// Label marking a frame of a novel class in a [`Sequence`].
pub const NOVEL: i64 = -2;

impl Sequence {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.labels.len()
    }
    /// True without frames.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }
}

/// All `*.mcap` files under `paths` (files as given, folders recursively), sorted.
pub fn find_bags(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    fn walk(p: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
        if p.is_dir() {
            let mut entries: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(|e| Error::io(p, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .collect();
            entries.sort();
            for e in entries {
                walk(&e, out)?;
            }
        } else if p.extension().is_some_and(|e| e == "mcap") {
            out.push(p.to_path_buf());
        } else if !p.exists() {
            return Err(Error::Input(format!("{} does not exist", p.display())));
        }
        Ok(())
    }
    let mut out = Vec::new();
    for p in paths {
        walk(p, &mut out)?;
    }
    out.sort();
    out.dedup();
    Ok(out)
}

/// Reads bags into sequences, mapping layout class ids to model classes. Damaged bags are
/// salvaged (see [`load_sequences_salvaged`]).
pub fn load_sequences(
    bags: &[PathBuf],
    layout: &Layout,
    known: &[usize],
    sync: &SyncConfig,
) -> Result<Vec<Sequence>> {
    Ok(load_sequences_salvaged(bags, layout, known, sync)?.0)
}

/// Damaged bags with their status, in the order read.
pub type DamagedBags = Vec<(PathBuf, BagHealth)>;

/// [`load_sequences`], also returning the bags that were damaged, with their status. A
/// damaged bag contributes the messages read around its damage; one from which no take can
/// be read is left out. Each is logged once.
pub fn load_sequences_salvaged(
    bags: &[PathBuf],
    layout: &Layout,
    known: &[usize],
    sync: &SyncConfig,
) -> Result<(Vec<Sequence>, DamagedBags)> {
    let mut map = vec![NOVEL; layout.num_classes()];
    for (i, &c) in known.iter().enumerate() {
        map[c] = i as i64;
    }
    let mut out = Vec::with_capacity(bags.len());
    let mut damaged = Vec::new();
    for path in bags {
        let take = match crate::bag::read_take_salvaged(path) {
            Ok((take, salvage)) => {
                let health = salvage.health();
                health.log(path);
                if health.status != BagStatus::Ok {
                    damaged.push((path.clone(), health));
                }
                take
            }
            Err(e @ (Error::BagDamaged { .. } | Error::Io { .. })) => {
                let health = BagHealth::unreadable(e.to_string());
                health.log(path);
                damaged.push((path.clone(), health));
                continue;
            }
            Err(e) => return Err(e),
        };
        if take.layout != layout.name {
            return Err(Error::Input(format!(
                "{} holds `{}` data, the run is for `{}`",
                path.display(),
                take.layout,
                layout.name
            )));
        }
        let a = assemble_take(layout, &take, sync)?;
        let labels = a
            .labels
            .iter()
            .map(|&y| {
                if y < 0 || y as usize >= map.len() {
                    IGNORE
                } else {
                    map[y as usize]
                }
            })
            .collect();
        out.push(Sequence {
            name: take.name.clone(),
            coords: a.coords,
            labels,
        });
    }
    Ok((out, damaged))
}

/// A training window: `(sequence, start)`; frames past the end are zero-padded, unlabelled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WindowRef {
    pub seq: usize,
    pub start: usize,
}

/// Cuts windows of `window` frames every `stride` frames. Windows with a novel-class frame are
/// dropped (returned count); a take shorter than a window yields one padded window.
pub fn cut_windows(seqs: &[Sequence], window: usize, stride: usize) -> (Vec<WindowRef>, usize) {
    let mut out = Vec::new();
    let mut dropped = 0;
    for (si, s) in seqs.iter().enumerate() {
        let t = s.len();
        if t == 0 {
            continue;
        }
        let last = t.saturating_sub(window);
        let mut starts: Vec<usize> = (0..=last).step_by(stride).collect();
        if last > 0 && starts.last() != Some(&last) {
            // Keep the tail of the take too.
            starts.push(last);
        }
        for start in starts {
            let end = (start + window).min(t);
            if s.labels[start..end].contains(&NOVEL) {
                dropped += 1;
            } else {
                out.push(WindowRef { seq: si, start });
            }
        }
    }
    (out, dropped)
}

/// Copies a window's coordinates and labels (zero-padded to `window`).
fn window_data(s: &Sequence, start: usize, window: usize, v: usize) -> (Vec<f32>, Vec<i64>) {
    let end = (start + window).min(s.len());
    let mut coords = vec![0f32; window * v * 3];
    coords[..(end - start) * v * 3].copy_from_slice(&s.coords[start * v * 3..end * v * 3]);
    let mut labels = vec![IGNORE; window];
    labels[..end - start].copy_from_slice(&s.labels[start..end]);
    (coords, labels)
}

/// Rotates about y, scales and shifts every present (non-zero) node of a window in place.
pub fn augment(coords: &mut [f32], cfg: &AugmentConfig, rng: &mut impl Rng) {
    let th = rng.random_range(-1.0..=1.0) * cfg.rotation_deg.to_radians();
    let s = rng.random_range(cfg.scale[0]..=cfg.scale[1]);
    let sh: [f64; 3] = std::array::from_fn(|_| rng.random_range(-1.0..=1.0) * cfg.shift);
    let rot = nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::y_axis(), th);
    for p in coords.chunks_exact_mut(3) {
        if p.iter().all(|&c| c == 0.0) {
            // A missing node stays missing.
            continue;
        }
        let q = rot * nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) * s;
        p[0] = (q.x + sh[0]) as f32;
        p[1] = (q.y + sh[1]) as f32;
        p[2] = (q.z + sh[2]) as f32;
    }
}

/// SGD with (Nesterov) momentum and L2 weight decay, with PyTorch's update rule:
/// `d = g + wd·p; b = μ·b + d; p −= lr·(d + μ·b)` (Nesterov) or `lr·b`.
/// Written here because candle-nn's SGD has no momentum.
pub struct Sgd {
    vars: Vec<(String, Var)>,
    bufs: Vec<Option<Tensor>>,
    momentum: f64,
    weight_decay: f64,
    nesterov: bool,
}

impl Sgd {
    /// Optimises `vars`.
    pub fn new(vars: Vec<(String, Var)>, momentum: f64, weight_decay: f64, nesterov: bool) -> Self {
        let bufs = vec![None; vars.len()];
        Self {
            vars,
            bufs,
            momentum,
            weight_decay,
            nesterov,
        }
    }

    /// One update with learning rate `lr`.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let p = var.as_tensor();
            let mut d = if self.weight_decay != 0.0 {
                (g + (p * self.weight_decay)?)?
            } else {
                g.clone()
            };
            if self.momentum != 0.0 {
                let b = match &self.bufs[i] {
                    Some(b) => ((b * self.momentum)? + &d)?,
                    None => d.clone(),
                };
                d = if self.nesterov {
                    (&d + (&b * self.momentum)?)?
                } else {
                    b.clone()
                };
                self.bufs[i] = Some(b.detach());
            }
            var.set(&(p - (d * lr)?)?.detach())?;
        }
        Ok(())
    }

    /// Momentum buffers by variable name (for checkpoints).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        self.vars
            .iter()
            .zip(&self.bufs)
            .filter_map(|((n, _), b)| {
                b.as_ref()
                    .map(|b| (format!("train.momentum.{n}"), b.clone()))
            })
            .collect()
    }

    /// Restores momentum buffers saved by [`Sgd::state`].
    pub fn load_state(&mut self, extra: &std::collections::HashMap<String, Tensor>) {
        for (i, (n, _)) in self.vars.iter().enumerate() {
            self.bufs[i] = extra.get(&format!("train.momentum.{n}")).cloned();
        }
    }
}

/// One epoch's figures (a line of `metrics.jsonl`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    pub lr: f64,
    pub train_loss: f64,
    pub train_ce: f64,
    pub train_tc: f64,
    pub train_acc: f64,
    pub val_loss: f64,
    pub val_acc: f64,
    pub seconds: f64,
}

/// Validation figures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValResult {
    /// Frame accuracy over labelled frames.
    pub acc: f64,
    /// Mean CE over labelled frames.
    pub loss: f64,
}

/// Evaluates a model on whole sequences (eval mode, one sequence at a time). Also returns
/// the logits `[K]` of every labelled frame, for threshold calibration.
pub fn validate(model: &Model, seqs: &[Sequence], v: usize) -> Result<(ValResult, Vec<Vec<f32>>)> {
    let (mut right, mut total, mut loss_sum) = (0usize, 0usize, 0f64);
    let mut id_logits = Vec::new();
    for s in seqs {
        if s.is_empty() {
            continue;
        }
        let labels: Vec<i64> = s
            .labels
            .iter()
            .map(|&y| if y < 0 { IGNORE } else { y })
            .collect();
        let n_valid = labels.iter().filter(|&&y| y >= 0).count();
        if n_valid == 0 {
            continue;
        }
        let x = batch_input(&[&s.coords], s.len(), v, &model.device)?;
        let out = model.net.forward_t(&x, Mode::Eval)?;
        let ce = loss::cross_entropy(&out.logits, &labels)?.to_scalar::<f32>()? as f64;
        loss_sum += ce * n_valid as f64;
        let rows = out.logits.squeeze(0)?.t()?.contiguous()?.to_vec2::<f32>()?; // [T, K]
        for (row, &y) in rows.into_iter().zip(&labels) {
            if y < 0 {
                continue;
            }
            total += 1;
            if score_frame(&row, ScoreKind::MaxSoftmax).class as i64 == y {
                right += 1;
            }
            id_logits.push(row);
        }
    }
    let res = ValResult {
        acc: if total > 0 {
            right as f64 / total as f64
        } else {
            0.0
        },
        loss: if total > 0 {
            loss_sum / total as f64
        } else {
            f64::INFINITY
        },
    };
    Ok((res, id_logits))
}

/// What a finished run produced.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    pub best: PathBuf,
    pub last: PathBuf,
    pub best_epoch: usize,
    pub best_val: ValResult,
    pub history: Vec<EpochRecord>,
    pub windows: usize,
    pub windows_dropped_novel: usize,
    pub threshold: Option<NoveltyDetector>,
    /// Training and validation bags that were damaged (salvaged or unreadable).
    pub damaged_bags: DamagedBags,
}

/// How a run is driven from the CLI.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Continue from `output/last.safetensors`.
    pub resume: bool,
    /// Stop after this many epochs in total (for tests and interrupted runs).
    pub stop_after: Option<usize>,
    /// Show a progress bar.
    pub progress: bool,
}

fn epoch_rng(seed: u64, epoch: usize) -> ChaCha8Rng {
    // Distinct, fixed stream per (seed, epoch).
    ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (epoch as u64 + 1))
}

/// A new model whose initial weights follow from the run seed.
fn init_model(cfg: &TrainConfig, device: &Device) -> Result<Model> {
    Model::init_seeded(&cfg.model_config()?, device, cfg.seed)
}

/// Wall time of one training epoch, as [`run`] trains it (data loading excluded, no validation).
#[derive(Debug, Clone)]
pub struct EpochTiming {
    /// Training windows in the epoch.
    pub windows: usize,
    /// Batches run (all of the epoch's unless capped).
    pub batches: usize,
    /// Batches in the whole epoch.
    pub batches_per_epoch: usize,
    /// Seconds for the batches run.
    pub seconds: f64,
    /// Summed phase times of those batches.
    pub times: StepTimes,
}

impl EpochTiming {
    /// Seconds for the whole epoch, extrapolated from the batches run.
    pub fn epoch_seconds(&self) -> f64 {
        self.seconds * self.batches_per_epoch as f64 / self.batches.max(1) as f64
    }
}

/// The bags under `paths`, which must hold at least one (`what` names them in the error).
fn bags_of(paths: &[PathBuf], what: &str) -> Result<Vec<PathBuf>> {
    let bags = find_bags(paths)?;
    if bags.is_empty() {
        return Err(Error::Input(format!("no {what} bags under {paths:?}")));
    }
    Ok(bags)
}

/// The Beta(α, α) that Mixup draws λ from.
fn mixup_beta(loss: &LossConfig) -> Result<Beta<f64>> {
    Beta::new(loss.mixup_alpha, loss.mixup_alpha)
        .map_err(|e| Error::Config(format!("loss.mixup_alpha: {e}")))
}

/// The optimiser of `cfg` over `model`'s trainable variables, with empty momentum.
fn fresh_sgd(cfg: &OptimConfig, model: &Model) -> Sgd {
    Sgd::new(
        model.trainable(),
        cfg.momentum,
        cfg.weight_decay,
        cfg.nesterov,
    )
}

/// Times the first epoch of `cfg` from a fresh model, through the trainer's own batch step;
/// `max_batches` caps the batches run (the full epoch is then extrapolated).
pub fn time_epoch(
    cfg: &TrainConfig,
    device: &Device,
    max_batches: Option<usize>,
) -> Result<EpochTiming> {
    cfg.validate()?;
    let layout = Layout::by_name(&cfg.layout)?;
    let v = layout.num_nodes();
    let known = cfg.known_classes()?;
    let train_bags = bags_of(&cfg.data.train, "training")?;
    // The trainer's own loader, damaged bags salvaged as in training.
    let (train, _) = load_sequences_salvaged(&train_bags, &layout, &known, &cfg.data.sync)?;
    let (windows, _) = cut_windows(&train, cfg.data.window, cfg.data.stride);
    let feat_dim = cfg.tc_feat_dim()?;
    let model = init_model(cfg, device)?;
    let mut tc = TemporalClustering::new(known.len(), feat_dim, cfg.loss.tc, device)?;
    let mut sgd = fresh_sgd(&cfg.optim, &model);
    let beta = mixup_beta(&cfg.loss)?;
    let mut rng = epoch_rng(cfg.seed, 0);
    let mut order = windows.clone();
    order.shuffle(&mut rng);
    let batches_per_epoch = order.len().div_ceil(cfg.optim.batch_size);
    let cap = max_batches
        .unwrap_or(batches_per_epoch)
        .min(batches_per_epoch);
    let mut times = StepTimes::default();
    let t0 = Instant::now();
    for batch in order.chunks(cfg.optim.batch_size).take(cap) {
        let st = train_step(
            cfg,
            &model,
            &mut tc,
            &mut sgd,
            batch,
            &train,
            v,
            cfg.optim.lr,
            &beta,
            &mut rng,
        )?;
        times.forward += st.times.forward;
        times.backward += st.times.backward;
        times.optimiser += st.times.optimiser;
    }
    Ok(EpochTiming {
        windows: order.len(),
        batches: cap,
        batches_per_epoch,
        seconds: t0.elapsed().as_secs_f64(),
        times,
    })
}

/// Trains as configured. See the module docs for the recipe.
pub fn run(cfg: &TrainConfig, device: &Device, opts: &RunOptions) -> Result<TrainSummary> {
    cfg.validate()?;
    let layout = Layout::by_name(&cfg.layout)?;
    let v = layout.num_nodes();
    let known = cfg.known_classes()?;
    let k = known.len();
    let train_bags = bags_of(&cfg.data.train, "training")?;
    let val_bags = bags_of(&cfg.data.val, "validation")?;
    let (train, mut damaged_bags) =
        load_sequences_salvaged(&train_bags, &layout, &known, &cfg.data.sync)?;
    let (mut val, damaged_val) =
        load_sequences_salvaged(&val_bags, &layout, &known, &cfg.data.sync)?;
    // A bag in both sets is counted once.
    for d in damaged_val {
        if !damaged_bags.iter().any(|(p, _)| *p == d.0) {
            damaged_bags.push(d);
        }
    }
    // Validation measures the known classes only.
    for s in &mut val {
        for y in &mut s.labels {
            if *y == NOVEL {
                *y = IGNORE;
            }
        }
    }
    let (windows, dropped) = cut_windows(&train, cfg.data.window, cfg.data.stride);
    if windows.is_empty() {
        return Err(Error::Input(
            "no training window without novel-class frames".into(),
        ));
    }
    tracing::info!(
        train_takes = train.len(),
        val_takes = val.len(),
        windows = windows.len(),
        dropped_novel = dropped,
        "training data"
    );

    std::fs::create_dir_all(&cfg.output).map_err(|e| Error::io(&cfg.output, e))?;
    let last_path = cfg.output.join("last.safetensors");
    let best_path = cfg.output.join("best.safetensors");
    let log_path = cfg.output.join("metrics.jsonl");
    let mcfg = cfg.model_config()?;
    let feat_dim = cfg.tc_feat_dim()?;

    let (model, mut tc, mut sgd, mut history, mut best, start_epoch);
    if opts.resume && last_path.exists() {
        let loaded = checkpoint::load(&last_path, device)?;
        if loaded.meta.model != mcfg {
            return Err(Error::Config(format!(
                "{} was trained with another model configuration than this config",
                last_path.display()
            )));
        }
        let state: TrainState = loaded
            .meta
            .training
            .as_ref()
            .and_then(|t| serde_json::from_value(t["state"].clone()).ok())
            .ok_or_else(|| {
                Error::Input(format!(
                    "{} has no training state to resume",
                    last_path.display()
                ))
            })?;
        model = loaded.model;
        tc = TemporalClustering::new(k, feat_dim, cfg.loss.tc, device)?;
        if let Some(mu) = loaded.extra.get("train.tc_mu") {
            tc.set_means(mu.clone())?;
        }
        sgd = fresh_sgd(&cfg.optim, &model);
        sgd.load_state(&loaded.extra);
        history = state.history;
        best = state.best;
        start_epoch = state.epochs_done;
        tracing::info!(epoch = start_epoch, "resuming");
    } else {
        model = init_model(cfg, device)?;
        tc = TemporalClustering::new(k, feat_dim, cfg.loss.tc, device)?;
        sgd = fresh_sgd(&cfg.optim, &model);
        history = Vec::new();
        best = None;
        start_epoch = 0;
        // A fresh run starts a fresh log.
        let _ = std::fs::remove_file(&log_path);
    }
    let end_epoch = opts
        .stop_after
        .map_or(cfg.optim.epochs, |s| s.min(cfg.optim.epochs));
    let beta = mixup_beta(&cfg.loss)?;

    for epoch in start_epoch..end_epoch {
        let t0 = Instant::now();
        let mut rng = epoch_rng(cfg.seed, epoch);
        let lr = cfg.optim.lr * cfg.optim.lr_decay.powi(epoch as i32);
        let mut order = windows.clone();
        order.shuffle(&mut rng);
        let nb = order.len().div_ceil(cfg.optim.batch_size);
        let bar = progress_bar(opts.progress, nb as u64, epoch, end_epoch);
        let (mut sum_loss, mut sum_ce, mut sum_tc, mut right, mut counted) =
            (0f64, 0f64, 0f64, 0usize, 0usize);
        for batch in order.chunks(cfg.optim.batch_size) {
            let step = train_step(
                cfg, &model, &mut tc, &mut sgd, batch, &train, v, lr, &beta, &mut rng,
            )?;
            sum_loss += step.loss * batch.len() as f64;
            sum_ce += step.ce * batch.len() as f64;
            sum_tc += step.tc * batch.len() as f64;
            right += step.right;
            counted += step.counted;
            if let Some(b) = &bar {
                b.inc(1);
                b.set_message(format!(
                    "loss {:.3} acc {:.1}%",
                    step.loss,
                    100.0 * step.right as f64 / step.counted.max(1) as f64
                ));
            }
        }
        if let Some(b) = bar {
            b.finish_and_clear();
        }
        let (val_res, _) = validate(&model, &val, v)?;
        let n = order.len() as f64;
        let rec = EpochRecord {
            epoch: epoch + 1,
            lr,
            train_loss: sum_loss / n,
            train_ce: sum_ce / n,
            train_tc: sum_tc / n,
            train_acc: right as f64 / counted.max(1) as f64,
            val_loss: val_res.loss,
            val_acc: val_res.acc,
            seconds: t0.elapsed().as_secs_f64(),
        };
        tracing::info!(
            "epoch {}/{}: loss {:.4} (ce {:.4}, tc {:.4}) train acc {:.2}% | val loss {:.4} acc {:.2}% | {:.1}s",
            rec.epoch,
            end_epoch,
            rec.train_loss,
            rec.train_ce,
            rec.train_tc,
            100.0 * rec.train_acc,
            rec.val_loss,
            100.0 * rec.val_acc,
            rec.seconds
        );
        append_jsonl(&log_path, &rec)?;
        history.push(rec.clone());
        let improved = match &best {
            None => true,
            Some(b) => {
                rec.val_acc > b.val_acc || (rec.val_acc == b.val_acc && rec.val_loss < b.val_loss)
            }
        };
        let meta_for = |state: Option<&TrainState>| -> Result<ModelMeta> {
            let mut meta = ModelMeta::new(mcfg.clone());
            meta.novel_classes = cfg.novel_classes()?;
            let mut training = serde_json::json!({
                "config": cfg,
                "epoch": rec.epoch,
                "val_acc": rec.val_acc,
                "val_loss": rec.val_loss,
            });
            if let Some(s) = state {
                training["state"] =
                    serde_json::to_value(s).map_err(|e| Error::Other(e.to_string()))?;
            }
            meta.training = Some(training);
            Ok(meta)
        };
        if improved {
            best = Some(BestRecord {
                epoch: rec.epoch,
                val_acc: rec.val_acc,
                val_loss: rec.val_loss,
            });
            checkpoint::save(&best_path, &model, &meta_for(None)?, &[])?;
        }
        let state = TrainState {
            epochs_done: epoch + 1,
            history: history.clone(),
            best: best.clone(),
        };
        let mut extra = sgd.state();
        extra.push(("train.tc_mu".into(), tc.means().clone()));
        checkpoint::save(&last_path, &model, &meta_for(Some(&state))?, &extra)?;
        if let Err(e) = plot_curves(&cfg.output.join("curves.png"), &history) {
            tracing::warn!("could not draw the training curves: {e}");
        }
    }

    let best_rec = best
        .clone()
        .ok_or_else(|| Error::Other("no epoch was run".into()))?;
    // Calibrate the novelty threshold on validation ID frames with the best model: on logits
    // alone, or, with feature statistics, in the pipeline for every score at once.
    let mut threshold = None;
    let done = end_epoch == cfg.optim.epochs;
    if done && !cfg.calibration.feature_stats && !cfg.calibration.score.needs_features() {
        let loaded = checkpoint::load(&best_path, device)?;
        let (_, id_logits) = validate(&loaded.model, &val, v)?;
        let scores: Vec<f32> = id_logits
            .iter()
            .map(|r| score_frame(r, cfg.calibration.score).novelty)
            .collect();
        let det = NoveltyDetector::calibrate(
            cfg.calibration.score,
            &scores,
            cfg.calibration.target_id_recall,
        )?;
        let mut meta = loaded.meta.clone();
        meta.novelty = Some(det.clone());
        meta.calibration_recall = Some(cfg.calibration.target_id_recall);
        checkpoint::save(&best_path, &loaded.model, &meta, &[])?;
        tracing::info!(threshold = det.threshold, kind = ?det.kind, frames = scores.len(), "calibrated novelty threshold");
        threshold = Some(det);
    }
    if done && cfg.calibration.feature_stats {
        let mut rc = crate::config::RuntimeConfig::default();
        rc.pipeline.sync = cfg.data.sync.clone();
        let opts = crate::novelty::CalibrationOptions {
            target_id_recall: cfg.calibration.target_id_recall,
            fallback: cfg.calibration.score,
            ..Default::default()
        };
        let cal = crate::novelty::calibrate_model_file(
            &best_path,
            &best_path,
            &train_bags,
            &val_bags,
            &rc,
            &opts,
        )?;
        threshold = Some(cal.default);
    }
    Ok(TrainSummary {
        best: best_path,
        last: last_path,
        best_epoch: best_rec.epoch,
        best_val: ValResult {
            acc: best_rec.val_acc,
            loss: best_rec.val_loss,
        },
        history,
        windows: windows.len(),
        windows_dropped_novel: dropped,
        threshold,
        damaged_bags,
    })
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct BestRecord {
    epoch: usize,
    val_acc: f64,
    val_loss: f64,
}

/// Resumable state stored in `last.safetensors`.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainState {
    epochs_done: usize,
    history: Vec<EpochRecord>,
    best: Option<BestRecord>,
}

/// What one training step measured.
#[derive(Debug, Clone)]
pub struct StepResult {
    /// Total loss (CE plus the weighted clustering terms).
    pub loss: f64,
    /// Cross-entropy (Mixup-weighted when Mixup is on).
    pub ce: f64,
    /// β·(L_intra + L_inter), 0 without the clustering loss.
    pub tc: f64,
    /// Frames whose prediction matched the dominant label.
    pub right: usize,
    /// Labelled frames.
    pub counted: usize,
    /// Wall time of the phases.
    pub times: StepTimes,
}

/// Wall time of one step's phases, in seconds.
#[derive(Debug, Clone, Copy, Default)]
pub struct StepTimes {
    /// Mixup, forward pass and losses.
    pub forward: f64,
    /// `backward()`.
    pub backward: f64,
    /// The optimiser update.
    pub optimiser: f64,
}

/// Builds the (augmented) batch of `batch` and runs one [`step`] on it.
#[allow(clippy::too_many_arguments)]
fn train_step(
    cfg: &TrainConfig,
    model: &Model,
    tc: &mut TemporalClustering,
    sgd: &mut Sgd,
    batch: &[WindowRef],
    seqs: &[Sequence],
    v: usize,
    lr: f64,
    beta: &Beta<f64>,
    rng: &mut ChaCha8Rng,
) -> Result<StepResult> {
    let w = cfg.data.window;
    let mut coords = Vec::with_capacity(batch.len());
    let mut labels = Vec::with_capacity(batch.len() * w);
    for wr in batch {
        let (mut c, l) = window_data(&seqs[wr.seq], wr.start, w, v);
        augment(&mut c, &cfg.augment, rng);
        coords.push(c);
        labels.extend(l);
    }
    let refs: Vec<&[f32]> = coords.iter().map(|c| c.as_slice()).collect();
    let x = batch_input(&refs, w, v, &model.device)?;
    step(model, &cfg.loss, tc, sgd, x, &labels, lr, beta, rng)
}

/// One optimisation step on a batch `x [N, C, W, V]` with per-frame model-class `labels`
/// (`N·W`, −1 = none): Mixup (when on and `N > 1`), forward in training mode, Mixup
/// cross-entropy plus β·(L_intra + L_inter), backward, optimiser update. The trainer and the
/// training benchmark both run exactly this.
#[allow(clippy::too_many_arguments)]
pub fn step(
    model: &Model,
    loss_cfg: &LossConfig,
    tc: &mut TemporalClustering,
    sgd: &mut Sgd,
    x: Tensor,
    labels: &[i64],
    lr: f64,
    beta: &Beta<f64>,
    rng: &mut impl Rng,
) -> Result<StepResult> {
    let t0 = Instant::now();
    let n = x.dim(0)?;
    let w = x.dim(2)?;
    if labels.len() != n * w {
        return Err(Error::Other(format!(
            "training batch of {n} windows of {w} frames has {} labels",
            labels.len()
        )));
    }
    let mut x = x;
    let (y_b, lam) = if loss_cfg.mixup && n > 1 {
        let lam = beta.sample(rng);
        let mut perm: Vec<usize> = (0..n).collect();
        perm.shuffle(rng);
        let idx = Tensor::from_vec(
            perm.iter().map(|&p| p as u32).collect::<Vec<_>>(),
            n,
            &model.device,
        )?;
        x = ((&x * lam)? + (x.index_select(&idx, 0)? * (1.0 - lam))?)?;
        (loss::permute_labels(labels, &perm, w), lam)
    } else {
        (labels.to_vec(), 1.0)
    };
    let out = model.net.forward_t(&x, Mode::Train)?;
    let ce = loss::mixup_cross_entropy(&out.logits, labels, &y_b, lam)?;
    let mut total = ce.clone();
    let mut tc_val = 0.0;
    if loss_cfg.temporal_clustering {
        let feat = match loss_cfg.tc_on {
            TcOn::Decoder => out.feat.clone(),
            TcOn::G4 => out.taps.g4.narrow(2, 0, w)?.mean(3)?,
        };
        let y_tc = loss::dominant_labels(labels, &y_b, lam);
        let terms = tc.forward(&feat, y_tc, true)?;
        let t = ((&terms.intra + &terms.inter)? * loss_cfg.tc.beta)?;
        tc_val = t.to_scalar::<f32>()? as f64;
        total = (total + t)?;
    }
    let loss_val = total.to_scalar::<f32>()? as f64;
    if !loss_val.is_finite() {
        return Err(Error::Other(format!(
            "training diverged: loss is {loss_val} (try a lower optim.lr)"
        )));
    }
    let t1 = Instant::now();
    let grads = total.backward()?;
    let t2 = Instant::now();
    sgd.step(&grads, lr)?;
    let t3 = Instant::now();
    // Training accuracy against the dominant label set.
    let pred = out.logits.argmax(1)?.flatten_all()?.to_vec1::<u32>()?;
    let y = loss::dominant_labels(labels, &y_b, lam);
    let (mut right, mut counted) = (0, 0);
    for (p, &t) in pred.iter().zip(y) {
        if t >= 0 {
            counted += 1;
            if *p as i64 == t {
                right += 1;
            }
        }
    }
    Ok(StepResult {
        loss: loss_val,
        ce: ce.to_scalar::<f32>()? as f64,
        tc: tc_val,
        right,
        counted,
        times: StepTimes {
            forward: (t1 - t0).as_secs_f64(),
            backward: (t2 - t1).as_secs_f64(),
            optimiser: (t3 - t2).as_secs_f64(),
        },
    })
}

fn progress_bar(show: bool, n: u64, epoch: usize, epochs: usize) -> Option<indicatif::ProgressBar> {
    if !show {
        return None;
    }
    let b = indicatif::ProgressBar::new(n);
    let style = indicatif::ProgressStyle::with_template(
        "epoch {prefix} [{bar:30}] {pos}/{len} batches {elapsed_precise} eta {eta} {msg}",
    )
    .map(|s| s.progress_chars("=> "))
    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    b.set_style(style);
    b.set_prefix(format!("{}/{}", epoch + 1, epochs));
    Some(b)
}

fn append_jsonl(path: &Path, rec: &EpochRecord) -> Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| Error::io(path, e))?;
    let line = serde_json::to_string(rec).map_err(|e| Error::Other(e.to_string()))?;
    writeln!(f, "{line}").map_err(|e| Error::io(path, e))
}

/// Loss and accuracy curves of a run as a PNG.
pub fn plot_curves(path: &Path, history: &[EpochRecord]) -> Result<()> {
    use crate::plot::{line_panels, Panel, Series};
    let s = |name: &str, f: &dyn Fn(&EpochRecord) -> f64| Series {
        name: name.into(),
        points: history.iter().map(|r| (r.epoch as f64, f(r))).collect(),
    };
    line_panels(
        path,
        &[
            Panel {
                title: "loss".into(),
                x_label: "epoch".into(),
                y_label: "loss".into(),
                series: vec![
                    s("train (total)", &|r| r.train_loss),
                    s("train CE", &|r| r.train_ce),
                    s("val CE", &|r| r.val_loss),
                ],
            },
            Panel {
                title: "frame accuracy".into(),
                x_label: "epoch".into(),
                y_label: "%".into(),
                series: vec![
                    s("train", &|r| 100.0 * r.train_acc),
                    s("val", &|r| 100.0 * r.val_acc),
                ],
            },
        ],
    )
}

/// Selects the compute device by name (`cpu`, `cuda`, `cuda:N`).
pub fn device_by_name(name: &str) -> Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        n if n == "cuda" || n.starts_with("cuda:") => {
            let idx: usize = n
                .strip_prefix("cuda:")
                .map_or(Ok(0), |i| i.parse())
                .map_err(|_| Error::Config(format!("bad device `{n}`")))?;
            if !candle_core::utils::cuda_is_available() {
                return Err(Error::Config(
                    "this owas was built without CUDA (build with --features cuda)".into(),
                ));
            }
            Ok(Device::new_cuda(idx)?)
        }
        other => Err(Error::Config(format!(
            "unknown device `{other}` (cpu, cuda, cuda:N)"
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nesterov_sgd_matches_hand_computation() {
        // One variable, loss = x²/2 ⇒ grad = x. With lr 0.1, μ 0.9, wd 1e-3, starting at 1:
        // d = 1 + 1e-3; b = d; p −= lr·(d + 0.9·b) = 1 − 0.1·1.9·1.001 = 0.80981. A second
        // step at p: d = 1.001·p, b = 0.9·b + d, p −= lr·(d + 0.9·b).
        let x = Var::new(&[1f32], &Device::Cpu).unwrap();
        let mut opt = Sgd::new(vec![("x".into(), x.clone())], 0.9, 1e-3, true);
        let grad_step = |opt: &mut Sgd| {
            let loss = (x.as_tensor().sqr().unwrap() * 0.5)
                .unwrap()
                .sum_all()
                .unwrap();
            opt.step(&loss.backward().unwrap(), 0.1).unwrap();
            x.as_tensor().to_vec1::<f32>().unwrap()[0] as f64
        };
        let p1 = grad_step(&mut opt);
        assert!((p1 - 0.80981).abs() < 1e-6, "{p1}");
        let d = 1.001 * p1;
        let b = 0.9 * 1.001 + d;
        let want = p1 - 0.1 * (d + 0.9 * b);
        let p2 = grad_step(&mut opt);
        assert!((p2 - want).abs() < 1e-6, "{p2} vs {want}");
    }
}
