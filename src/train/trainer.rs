//! The training loop: [`Trainer`] with its one step, the epochs, validation, checkpoints and
//! the final calibration.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use candle_core::{Device, Tensor};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::checkpoint::{self, ModelMeta};
use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::loss::{self, TemporalClustering, IGNORE};
use crate::model::{runner::batch_input, Mode, Model};
use crate::openworld::{score_frame, NoveltyDetector, ScoreKind};
use crate::progress::Progress;

use super::config::{LossConfig, TcOn, TrainConfig};
use super::data::{
    cut_windows, Batch, Batcher, DamagedBags, Sequence, Split, TrainingData, WindowRef,
};
use super::optim::{Sgd, SgdConfig};

/// Trains one model. Owns the model with its variables, the optimiser with its momentum and
/// learning rate, and the clustering loss's class means; [`Trainer::step`] is the one
/// training step, for `owas train` and the training benchmarks alike.
pub struct Trainer {
    model: Model,
    sgd: Sgd,
    tc: TemporalClustering,
    loss: LossConfig,
}

impl Trainer {
    /// Trains `model` with [`Sgd`] over its trainable variables and the loss terms of
    /// `loss` (Mixup is not among them: it is applied to the [`Batch`]). The clustering
    /// loss's class means start at their anchors.
    pub fn new(model: Model, optim: SgdConfig, loss: LossConfig) -> Result<Self> {
        let mcfg = model.net.config();
        let tc = TemporalClustering::new(
            mcfg.num_classes(),
            loss.tc_on.feat_dim(mcfg),
            loss.tc,
            &model.device,
        )?;
        let sgd = Sgd::new(model.trainable(), optim);
        Ok(Self {
            model,
            sgd,
            tc,
            loss,
        })
    }

    /// A fresh model of `cfg`, its initial weights a function of the run seed, trained as
    /// `cfg` says.
    pub fn fresh(cfg: &TrainConfig, device: &Device) -> Result<Self> {
        let model = Model::init_seeded(&cfg.model_config()?, device, cfg.seed)?;
        Self::new(model, SgdConfig::from(&cfg.optim), cfg.loss.clone())
    }

    /// The model of the file at `path`, trained as `cfg` says (`init` in the training config).
    /// The file must describe `cfg`'s architecture and held-out classes. The clustering
    /// loss's class means start from the file's feature class means when the loss acts on
    /// that feature and the file has them (a calibrated model): starting at the anchors would
    /// pull a trained feature space towards them for the first epochs.
    pub fn from_model_file(cfg: &TrainConfig, path: &Path, device: &Device) -> Result<Self> {
        let loaded = checkpoint::load(path, device)?;
        let novel = cfg.novel_classes()?;
        if loaded.meta.novel_classes != novel {
            return Err(Error::Config(format!(
                "init: {} holds out {:?}, this config holds out {:?}",
                path.display(),
                loaded.meta.novel_classes,
                novel
            )));
        }
        let want = cfg.model_config()?;
        if loaded.meta.model != want {
            // Name the fields that differ, so the user sees which setting to change.
            let (have, need) = (
                serde_json::to_value(&loaded.meta.model).unwrap_or_default(),
                serde_json::to_value(&want).unwrap_or_default(),
            );
            let diff: Vec<String> = need
                .as_object()
                .into_iter()
                .flatten()
                .filter(|(k, v)| have.get(k.as_str()) != Some(v))
                .map(|(k, v)| {
                    let h = have.get(k.as_str()).cloned().unwrap_or_default();
                    format!("model.{k}: file {h}, config {v}")
                })
                .collect();
            return Err(Error::Config(format!(
                "init: {} has another architecture than this config ({})",
                path.display(),
                diff.join("; ")
            )));
        }
        let mut trainer = Self::new(loaded.model, SgdConfig::from(&cfg.optim), cfg.loss.clone())?;
        let dim = cfg.loss.tc_on.feat_dim(&want);
        let k = want.num_classes();
        // The file's means cover the classes that had training frames, in class order; the
        // others keep their anchors.
        let present: Vec<usize> = loaded
            .meta
            .feature_stats
            .as_ref()
            .filter(|i| i.frames_per_class.len() == k)
            .map(|i| {
                (0..i.frames_per_class.len())
                    .filter(|&c| i.frames_per_class[c] > 0)
                    .collect()
            })
            .unwrap_or_default();
        match &loaded.stats {
            Some(st)
                if cfg.loss.tc_on == TcOn::Decoder
                    && st.dim() == dim
                    && st.num_classes() == present.len() =>
            {
                let mut mu = trainer.tc.means().flatten_all()?.to_vec1::<f32>()?;
                for (j, &c) in present.iter().enumerate() {
                    mu[c * dim..(c + 1) * dim].copy_from_slice(&st.means()[j * dim..(j + 1) * dim]);
                }
                trainer
                    .tc
                    .set_means(Tensor::from_vec(mu, (k, dim), device)?)?;
                tracing::info!(path = %path.display(), classes = present.len(), "starting from a model file; class means from its feature statistics");
            }
            _ => {
                tracing::info!(path = %path.display(), "starting from a model file; class means at their anchors")
            }
        }
        Ok(trainer)
    }

    /// The model being trained.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// The optimiser.
    pub fn optimiser(&self) -> &Sgd {
        &self.sgd
    }

    /// Moves the learning rate schedule to `epoch` (from 0).
    pub fn set_epoch(&mut self, epoch: usize) {
        self.sgd.set_epoch(epoch);
    }

    /// The state besides the model's weights that training continues from, by name: the
    /// momentum buffers and the class means (for `last.safetensors`).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = self.sgd.state();
        out.push(("train.tc_mu".into(), self.tc.means().clone()));
        out
    }

    /// Restores what [`Trainer::state`] saved; what `extra` lacks starts fresh.
    pub fn load_state(&mut self, extra: &HashMap<String, Tensor>) -> Result<()> {
        if let Some(mu) = extra.get("train.tc_mu") {
            self.tc.set_means(mu.clone())?;
        }
        self.sgd.load_state(extra);
        Ok(())
    }

    /// One optimisation step on `batch`: forward in training mode, (Mixup) cross-entropy
    /// plus β·(L_intra + L_inter) when the clustering loss is on, backward, and the
    /// optimiser's update at its current learning rate.
    pub fn step(&mut self, batch: &Batch) -> Result<StepResult> {
        let t0 = Instant::now();
        let out = self.model.net.forward_t(batch.x(), Mode::Train)?;
        let ce = loss::mixup_cross_entropy(
            &out.logits,
            batch.labels(),
            batch.mixed_labels(),
            batch.lam(),
        )?;
        // The clustering loss and the training accuracy both go by the dominant labels.
        let y = batch.dominant_labels();
        let mut total = ce.clone();
        let mut tc_val = 0.0;
        if self.loss.temporal_clustering {
            let feat = match self.loss.tc_on {
                TcOn::Decoder => out.feat.clone(),
                TcOn::G4 => out.taps.g4.narrow(2, 0, batch.frames())?.mean(3)?,
            };
            let terms = self.tc.forward(&feat, y, true)?;
            let t = ((&terms.intra + &terms.inter)? * self.loss.tc.beta)?;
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
        self.sgd.step(&grads)?;
        let t3 = Instant::now();
        let pred = out.logits.argmax(1)?.flatten_all()?.to_vec1::<u32>()?;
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

    /// Trains epoch `epoch` (from 0) of `plan` at the epoch's learning rate: the windows in
    /// the order the epoch's generator shuffles them, in batches, at most `max_batches` of
    /// them; `each` sees every step's result.
    fn train_epoch(
        &mut self,
        plan: &Epochs,
        epoch: usize,
        max_batches: Option<usize>,
        mut each: impl FnMut(&StepResult),
    ) -> Result<EpochSums> {
        let mut rng = epoch_rng(plan.seed, epoch);
        self.set_epoch(epoch);
        let mut order = plan.windows.to_vec();
        order.shuffle(&mut rng);
        let mut sums = EpochSums::default();
        for chunk in order
            .chunks(plan.batch_size)
            .take(max_batches.unwrap_or(usize::MAX))
        {
            let batch = plan.batcher.batch(chunk, &mut rng)?;
            let st = self.step(&batch)?;
            sums.add(chunk.len(), &st);
            each(&st);
        }
        Ok(sums)
    }
}

/// What the epochs of a run train on and how they cut it.
struct Epochs<'a> {
    batcher: Batcher<'a>,
    windows: &'a [WindowRef],
    batch_size: usize,
    seed: u64,
}

impl Epochs<'_> {
    /// Batches in a whole epoch.
    fn batches(&self) -> usize {
        self.windows.len().div_ceil(self.batch_size)
    }
}

/// Figures summed over the steps of an epoch; the losses weighted by the windows per batch.
#[derive(Debug, Default)]
struct EpochSums {
    windows: usize,
    loss: f64,
    ce: f64,
    tc: f64,
    right: usize,
    counted: usize,
    times: StepTimes,
}

impl EpochSums {
    fn add(&mut self, windows: usize, st: &StepResult) {
        self.windows += windows;
        self.loss += st.loss * windows as f64;
        self.ce += st.ce * windows as f64;
        self.tc += st.tc * windows as f64;
        self.right += st.right;
        self.counted += st.counted;
        self.times.forward += st.times.forward;
        self.times.backward += st.times.backward;
        self.times.optimiser += st.times.optimiser;
    }
}

/// One epoch's figures (a line of `metrics.jsonl`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// The epoch, from 1.
    pub epoch: usize,
    /// Its learning rate.
    pub lr: f64,
    /// Mean training loss per window (CE plus the clustering terms).
    pub train_loss: f64,
    /// Mean training cross-entropy per window.
    pub train_ce: f64,
    /// Mean weighted clustering loss per window.
    pub train_tc: f64,
    /// Training frame accuracy against the dominant Mixup labels.
    pub train_acc: f64,
    /// Validation cross-entropy per labelled frame.
    pub val_loss: f64,
    /// Validation frame accuracy.
    pub val_acc: f64,
    /// Wall time of the epoch, validation included.
    pub seconds: f64,
    /// The smallest and largest distance between the clustering loss's class means at the
    /// epoch's end (with the clustering loss on; absent in logs written before it was kept).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tc_mean_distance: Option<[f64; 2]>,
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
    /// The best model (`best.safetensors`), calibrated when the run finished.
    pub best: PathBuf,
    /// The resumable last state (`last.safetensors`).
    pub last: PathBuf,
    /// The best epoch, from 1.
    pub best_epoch: usize,
    /// Its validation figures.
    pub best_val: ValResult,
    /// Every epoch so far, resumed ones included.
    pub history: Vec<EpochRecord>,
    /// Training windows per epoch.
    pub windows: usize,
    /// Training windows left out for touching a novel-class frame.
    pub windows_dropped_novel: usize,
    /// The default novelty detector, when the run finished and calibrated it.
    pub threshold: Option<NoveltyDetector>,
    /// Training and validation bags that were damaged (salvaged or unreadable).
    pub damaged_bags: DamagedBags,
}

/// Called after each epoch of a run, once its line is logged and its checkpoints are saved,
/// with every epoch so far (the CLI draws the training curves).
pub type EpochDone = Arc<dyn Fn(&[EpochRecord]) + Send + Sync>;

/// How a run is driven from the CLI.
#[derive(Clone, Default)]
pub struct RunOptions {
    /// Continue from `output/last.safetensors`.
    pub resume: bool,
    /// Stop after this many epochs in total (for tests and interrupted runs).
    pub stop_after: Option<usize>,
    /// Where to report each epoch's batches; `None` reports nothing.
    pub progress: Option<Arc<dyn Progress>>,
    /// Told about every finished epoch.
    pub epoch_done: Option<EpochDone>,
}

impl std::fmt::Debug for RunOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunOptions")
            .field("resume", &self.resume)
            .field("stop_after", &self.stop_after)
            .field("progress", &self.progress)
            .field("epoch_done", &self.epoch_done.as_ref().map(|_| "Fn"))
            .finish()
    }
}

fn epoch_rng(seed: u64, epoch: usize) -> ChaCha8Rng {
    // Distinct, fixed stream per (seed, epoch).
    ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (epoch as u64 + 1))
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

/// Times the first epoch of `cfg` from a fresh model, through the trainer's own batches and
/// step; `max_batches` caps the batches run (the full epoch is then extrapolated).
pub fn time_epoch(
    cfg: &TrainConfig,
    device: &Device,
    max_batches: Option<usize>,
) -> Result<EpochTiming> {
    cfg.validate()?;
    // The trainer's own loader, damaged bags salvaged as in training.
    let train = Split::training(cfg)?;
    let (windows, _) = cut_windows(
        &train.seqs,
        cfg.data.window,
        cfg.data.stride,
        cfg.data.start_windows,
    );
    let mut trainer = Trainer::fresh(cfg, device)?;
    let plan = Epochs {
        batcher: Batcher::new(cfg, &train.seqs, device)?,
        windows: &windows,
        batch_size: cfg.optim.batch_size,
        seed: cfg.seed,
    };
    let batches_per_epoch = plan.batches();
    let cap = max_batches
        .unwrap_or(batches_per_epoch)
        .min(batches_per_epoch);
    let t0 = Instant::now();
    let sums = trainer.train_epoch(&plan, 0, Some(cap), |_| {})?;
    Ok(EpochTiming {
        windows: windows.len(),
        batches: cap,
        batches_per_epoch,
        seconds: t0.elapsed().as_secs_f64(),
        times: sums.times,
    })
}

/// Trains as configured. See the module docs for the recipe.
pub fn run(cfg: &TrainConfig, device: &Device, opts: &RunOptions) -> Result<TrainSummary> {
    cfg.validate()?;
    let v = Layout::by_name(&cfg.layout)?.num_nodes();
    let data = TrainingData::load(cfg)?;
    let files = RunFiles::create(&cfg.output)?;
    let (mut trainer, mut state) = start(cfg, device, opts.resume, &files)?;
    let end_epoch = opts
        .stop_after
        .map_or(cfg.optim.epochs, |s| s.min(cfg.optim.epochs));
    let plan = Epochs {
        batcher: Batcher::new(cfg, &data.train.seqs, device)?,
        windows: &data.windows,
        batch_size: cfg.optim.batch_size,
        seed: cfg.seed,
    };
    for epoch in state.epochs_done..end_epoch {
        let rec = train_and_validate(
            &mut trainer,
            &plan,
            &data.val.seqs,
            v,
            epoch,
            end_epoch,
            crate::progress::or_quiet(&opts.progress),
        )?;
        append_jsonl(&files.log, &rec)?;
        let improved = state.record(rec);
        save_epoch(cfg, &files, &trainer, &state, improved)?;
        if let Some(f) = &opts.epoch_done {
            f(&state.history);
        }
    }
    let best = state
        .best
        .clone()
        .ok_or_else(|| Error::Other("no epoch was run".into()))?;
    let collapsed: Vec<usize> = state
        .history
        .iter()
        .filter(|r| {
            r.tc_mean_distance
                .is_some_and(|[_, max]| crate::loss::collapsed(max, cfg.loss.tc.delta))
        })
        .map(|r| r.epoch)
        .collect();
    if collapsed.contains(&best.epoch) {
        tracing::warn!(
            best_epoch = best.epoch,
            ?collapsed,
            "the kept model comes from an epoch whose clustering loss had collapsed (see the \
             epoch warnings): its features will separate neither known nor novel classes well"
        );
    }
    let threshold = if end_epoch == cfg.optim.epochs {
        calibrate(cfg, &files.best, &data, device, v)?
    } else {
        None
    };
    Ok(TrainSummary {
        best: files.best,
        last: files.last,
        best_epoch: best.epoch,
        best_val: ValResult {
            acc: best.val_acc,
            loss: best.val_loss,
        },
        history: state.history,
        windows: data.windows.len(),
        windows_dropped_novel: data.dropped_novel,
        threshold,
        damaged_bags: data.damaged(),
    })
}

/// Trains epoch `epoch` (from 0) of `end_epoch`, then validates the model on `val`: the
/// epoch's line of the log.
fn train_and_validate(
    trainer: &mut Trainer,
    plan: &Epochs,
    val: &[Sequence],
    v: usize,
    epoch: usize,
    end_epoch: usize,
    progress: &dyn Progress,
) -> Result<EpochRecord> {
    let t0 = Instant::now();
    progress.start(
        plan.batches() as u64,
        "batches",
        &format!("epoch {}/{end_epoch}", epoch + 1),
    );
    let sums = trainer.train_epoch(plan, epoch, None, |st| {
        progress.inc(1);
        progress.message(&format!(
            "loss {:.3} acc {:.1}%",
            st.loss,
            100.0 * st.right as f64 / st.counted.max(1) as f64
        ));
    })?;
    progress.finish();
    let (val, _) = validate(trainer.model(), val, v)?;
    let n = sums.windows as f64;
    let spread = if trainer.loss.temporal_clustering {
        trainer.tc.mean_distances()?
    } else {
        None
    };
    let rec = EpochRecord {
        epoch: epoch + 1,
        lr: trainer.optimiser().lr(),
        train_loss: sums.loss / n,
        train_ce: sums.ce / n,
        train_tc: sums.tc / n,
        train_acc: sums.right as f64 / sums.counted.max(1) as f64,
        val_loss: val.loss,
        val_acc: val.acc,
        seconds: t0.elapsed().as_secs_f64(),
        tc_mean_distance: spread.map(|d| [d.min, d.max]),
    };
    let delta = trainer.tc.config().delta;
    if let Some(d) = spread.filter(|d| crate::loss::collapsed(d.max, delta)) {
        // At one point L_intra is 0 and L_inter's gradient vanishes, so only the
        // cross-entropy can spread the features again. Runs often pass through this in
        // their first epochs and recover; one that stays there gives a model whose feature
        // statistics (novelty scores, clustering) cannot tell classes apart.
        tracing::warn!(
            epoch = rec.epoch,
            max_distance = d.max,
            "the clustering loss has collapsed: every class mean lies within {:.2e} of every \
             other, so L_inter sits at its ceiling (K − 1)/δ and no longer separates the \
             classes: the features it acts on have shrunk to one point. Runs often recover \
             within a few epochs; feature-based novelty scores and clustering of a model from \
             a collapsed epoch will be poor, so if it persists, train again with another seed",
            d.max
        );
    }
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
    Ok(rec)
}

/// The files of a run in its output folder.
struct RunFiles {
    /// The resumable state after the latest epoch.
    last: PathBuf,
    /// The best model by validation.
    best: PathBuf,
    /// One line per epoch.
    log: PathBuf,
}

impl RunFiles {
    /// The files under `output`, which is created.
    fn create(output: &Path) -> Result<Self> {
        std::fs::create_dir_all(output).map_err(|e| Error::io(output, e))?;
        Ok(Self {
            last: output.join("last.safetensors"),
            best: output.join("best.safetensors"),
            log: output.join("metrics.jsonl"),
        })
    }
}

/// The trainer and state a run starts from: `last.safetensors` when resuming and there is
/// one, else a fresh model and a fresh log.
fn start(
    cfg: &TrainConfig,
    device: &Device,
    resume: bool,
    files: &RunFiles,
) -> Result<(Trainer, TrainState)> {
    if !(resume && files.last.exists()) {
        let _ = std::fs::remove_file(&files.log);
        let trainer = match &cfg.init {
            Some(path) => Trainer::from_model_file(cfg, path, device)?,
            None => Trainer::fresh(cfg, device)?,
        };
        return Ok((trainer, TrainState::default()));
    }
    let loaded = checkpoint::load(&files.last, device)?;
    if loaded.meta.model != cfg.model_config()? {
        return Err(Error::Config(format!(
            "{} was trained with another model configuration than this config",
            files.last.display()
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
                files.last.display()
            ))
        })?;
    let mut trainer = Trainer::new(loaded.model, SgdConfig::from(&cfg.optim), cfg.loss.clone())?;
    trainer.load_state(&loaded.extra)?;
    tracing::info!(epoch = state.epochs_done, "resuming");
    Ok((trainer, state))
}

/// Saves the model after an epoch: as the best one when it `improved`, and always as the
/// resumable last state.
fn save_epoch(
    cfg: &TrainConfig,
    files: &RunFiles,
    trainer: &Trainer,
    state: &TrainState,
    improved: bool,
) -> Result<()> {
    let rec = state
        .history
        .last()
        .ok_or_else(|| Error::Other("no epoch to save".into()))?;
    let meta_for = |state: Option<&TrainState>| -> Result<ModelMeta> {
        let mut meta = ModelMeta::new(cfg.model_config()?);
        meta.novel_classes = cfg.novel_classes()?;
        let mut training = serde_json::json!({
            "config": cfg,
            "epoch": rec.epoch,
            "val_acc": rec.val_acc,
            "val_loss": rec.val_loss,
        });
        if let Some(s) = state {
            training["state"] = serde_json::to_value(s).map_err(|e| Error::Other(e.to_string()))?;
        }
        meta.training = Some(training);
        Ok(meta)
    };
    if improved {
        checkpoint::save(&files.best, trainer.model(), &meta_for(None)?, &[])?;
    }
    checkpoint::save(
        &files.last,
        trainer.model(),
        &meta_for(Some(state))?,
        &trainer.state(),
    )
}

/// Calibrates the novelty threshold of the best model on validation ID frames: on logits
/// alone, or, with feature statistics, in the pipeline for every score at once.
fn calibrate(
    cfg: &TrainConfig,
    best_path: &Path,
    data: &TrainingData,
    device: &Device,
    v: usize,
) -> Result<Option<NoveltyDetector>> {
    let mut threshold = None;
    if !cfg.calibration.feature_stats && !cfg.calibration.score.needs_features() {
        let loaded = checkpoint::load(best_path, device)?;
        let (_, id_logits) = validate(&loaded.model, &data.val.seqs, v)?;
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
        checkpoint::save(best_path, &loaded.model, &meta, &[])?;
        tracing::info!(threshold = det.threshold, kind = ?det.kind, frames = scores.len(), "calibrated novelty threshold");
        threshold = Some(det);
    }
    if cfg.calibration.feature_stats {
        let mut rc: crate::config::RuntimeConfig =
            crate::config::load(cfg.calibration.runtime.as_deref(), &[])?;
        rc.pipeline.sync = cfg.data.sync.clone();
        let opts = crate::novelty::CalibrationOptions {
            target_id_recall: cfg.calibration.target_id_recall,
            fallback: cfg.calibration.score,
            class_norm: cfg.calibration.class_norm,
            ..Default::default()
        };
        let cal = crate::calibrate::calibrate_model_file(
            best_path,
            best_path,
            &data.train.bags,
            &data.val.bags,
            &rc,
            &opts,
        )?;
        threshold = Some(cal.default);
    }
    Ok(threshold)
}

/// The best epoch so far, by validation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct BestRecord {
    epoch: usize,
    val_acc: f64,
    val_loss: f64,
}

/// Resumable state stored in `last.safetensors`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct TrainState {
    epochs_done: usize,
    history: Vec<EpochRecord>,
    best: Option<BestRecord>,
}

impl TrainState {
    /// Adds epoch `rec`; true when it is the best so far (accuracy, ties by loss).
    fn record(&mut self, rec: EpochRecord) -> bool {
        let improved = match &self.best {
            None => true,
            Some(b) => {
                rec.val_acc > b.val_acc || (rec.val_acc == b.val_acc && rec.val_loss < b.val_loss)
            }
        };
        if improved {
            self.best = Some(BestRecord {
                epoch: rec.epoch,
                val_acc: rec.val_acc,
                val_loss: rec.val_loss,
            });
        }
        self.epochs_done = rec.epoch;
        self.history.push(rec);
        improved
    }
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
    /// Forward pass and losses (Mixup belongs to the batch).
    pub forward: f64,
    /// `backward()`.
    pub backward: f64,
    /// The optimiser update.
    pub optimiser: f64,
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
