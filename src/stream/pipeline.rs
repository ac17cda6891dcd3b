//! The online pipeline: frames → ring-buffer window → model every `hop` frames → one decision
//! per frame. The ROS node and the replay both drive this one type.
//!
//! # Window and the start of a stream
//! The window holds the last `window` (T) frames. While a stream is younger than that,
//! [`StartPolicy`] decides what the model sees: by default ([`StartPolicy::Pad`]) the window is
//! filled in front with copies of the stream's first frame, so every inference sees T frames,
//! the way training cuts its windows that reach before a take's start ([`pad_front`] serves
//! both). [`StartPolicy::Wait`] runs no inference before the window is full;
//! [`StartPolicy::Short`] shows the model only the frames there are. The model needs a time
//! length divisible by 4, so the pipeline appends zero frames up to the next multiple of 4,
//! passes the padded length to [`WindowModel::infer`], and reads only the columns of real
//! frames.
//!
//! # Decision policy
//! Frames are numbered 0, 1, 2, … in the order the assembler emits them. An inference runs
//! after every `hop`-th frame (after frames hop−1, 2·hop−1, …) on the window ending at the
//! newest frame n. Its column of each undecided frame is added to that frame's fused output
//! ([`Fusion::Mean`]: the mean over every inference that covered it; [`Fusion::Last`]: the
//! deciding one alone). It then decides every frame not yet decided whose index is
//! ≤ n − `lookahead`: each frame is decided exactly once, by the first inference in which it
//! has at least `lookahead` later frames of context, from about lookahead / hop + 1 windows.
//! With the default `lookahead = 0` that is the newest `hop` frames of the window (lowest
//! latency, one window). `hop + lookahead ≤ window` keeps every undecided frame inside the
//! window. [`Pipeline::flush`] (end of stream) runs one last inference on the current window
//! and decides every frame still pending, whatever its context. [`PipelineConfig::offline`]
//! is the paper's protocol in the same code: one window as long as the sequence, decided at
//! its end.
//!
//! With `novelty_pool` = P > 1 a frame's novelty score is pooled over the action it belongs
//! to: the mean raw score over the last P frames of its run of the same arg-max class, up to
//! the newest frame the pipeline has outputs for (the lookahead's frames included, no frame
//! waits for more). A novel action is novel over its whole extent while a false alarm is a
//! few frames' excursion, so the mean separates them better than any one frame's score; the
//! run stops at a change of predicted class, so the action before does not dilute a novel one
//! the model calls differently. Frames of one run that are undecided share one pooled score.
//!
//! [`SmoothingConfig`] then filters the decisions causally: the novelty flag changes after a
//! run of frames on the other side of the threshold (hysteresis in time), a known label after
//! a run of the new class.
//!
//! A decision reads the frame's columns of logits and features with [`Novelty::score`] under
//! the detector's score kind (logit scores, or feature scores against the model's feature
//! statistics); known frames get the model class (label id = index among the known classes),
//! novel frames get a pseudo-class from the [`Clusterer`] fed with their feature column, in
//! frame order (label id = number of known classes + pseudo-class, name `novel-<j>`; with
//! `cluster.m: auto` a novel frame that belongs to no pseudo-class yet has label id and
//! pseudo-class −1 and the name `novel`). Everything is a function of the input messages and the seeds, so the same
//! messages in the same order give the same decisions however they are batched.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::msg::{ActionSegmentation, FrameAction, Header, Objects, Skeleton};
use crate::novelty::Novelty;
use crate::openworld::{ClusterConfig, Clusterer, FrameScore, NoveltyDetector};

use super::sync::{Frame, FrameAssembler, RejectCounts, StreamInput, SyncConfig};

/// One inference's output for a window of `t` frames.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WindowOutput {
    /// Known-class logits `[K, t]`, row-major.
    pub logits: Vec<f32>,
    /// Per-frame features `[Cd, t]`, row-major (the decoder map averaged over nodes).
    pub feat: Vec<f32>,
}

/// A model that segments one window (the candle EPGCN implements it; tests use fakes).
pub trait WindowModel {
    /// Runs the model on `coords` = `[t, V, 3]` row-major; `t` is divisible by 4.
    fn infer(&mut self, coords: &[f32], t: usize) -> Result<WindowOutput>;
    /// Number of known classes K (rows of `logits`).
    fn num_classes(&self) -> usize;
    /// Feature dimension Cd (rows of `feat`).
    fn feat_dim(&self) -> usize;
}

/// What the model sees while a stream is younger than one window.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum StartPolicy {
    /// The window is filled up in front with copies of the stream's first frame, so every
    /// inference sees `window` frames, the start as a person standing still before it. The
    /// trainer cuts windows reaching before a take's start the same way
    /// ([`pad_front`]), so this is a regime the model was trained for.
    #[default]
    Pad,
    /// No inference until the window is full; the first full window decides every frame up to
    /// its newest minus the lookahead (training windows start at a take's first frame, so
    /// this is trained for too, at up to one window of latency once per stream).
    Wait,
    /// The model sees only the frames there are (a window shorter than any trained one).
    Short,
}

/// How a frame's outputs from the inferences that cover it are combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Fusion {
    /// Mean logits and features over every inference that covered the frame before its
    /// decision (there are about lookahead / hop + 1 of them).
    #[default]
    Mean,
    /// Only the deciding inference's column.
    Last,
}

/// Window and hop of the online pipeline, plus the sync knobs of its assembler.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineConfig {
    /// Window length T in frames.
    pub window: usize,
    /// Frames between inferences.
    pub hop: usize,
    /// Later frames a frame waits for before it is decided (latency traded for context).
    pub lookahead: usize,
    /// The start of a stream.
    pub start: StartPolicy,
    /// Combination of the windows that cover a frame.
    pub fusion: Fusion,
    /// Hysteresis of the novelty flag and minimum duration of a known label.
    pub smoothing: SmoothingConfig,
    /// Frames of the current predicted-class run over which the novelty score is averaged
    /// (see the module docs); 0 or 1 = each frame's own score. The thresholds must be
    /// calibrated at the same value (`owas calibrate` measures them through this pipeline).
    pub novelty_pool: usize,
    /// Frame assembly.
    pub sync: SyncConfig,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        PipelineConfig {
            window: 120,
            hop: 10,
            lookahead: 0,
            start: StartPolicy::default(),
            fusion: Fusion::default(),
            smoothing: SmoothingConfig::default(),
            novelty_pool: 0,
            sync: SyncConfig::default(),
        }
    }
}

/// Smoothing of the per-frame decisions, in frames (1 everywhere = off). A change of state is
/// taken once it has lasted the given number of frames, counting the frames already held back
/// and the later frames the pipeline has outputs for (its lookahead): with enough lookahead a
/// confirmed change is taken where it starts, without it a few frames late. Smoothing never
/// holds a decision back, so it adds no latency.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SmoothingConfig {
    /// The novelty flag turns on after this many consecutive frames scored novel ...
    pub novel_enter: usize,
    /// ... and off after this many consecutive frames scored known.
    pub novel_exit: usize,
    /// A known label changes after this many consecutive frames of the new class.
    pub min_frames: usize,
}

impl Default for SmoothingConfig {
    fn default() -> Self {
        SmoothingConfig {
            novel_enter: 1,
            novel_exit: 1,
            min_frames: 1,
        }
    }
}

impl SmoothingConfig {
    /// Checks that every count is at least 1.
    pub fn validate(&self) -> Result<()> {
        if self.novel_enter == 0 || self.novel_exit == 0 || self.min_frames == 0 {
            return Err(Error::Config(
                "pipeline.smoothing counts must be >= 1 (1 = no smoothing)".into(),
            ));
        }
        Ok(())
    }
}

/// State of [`SmoothingConfig`] over one stream.
#[derive(Debug, Clone, Default)]
struct Smoother {
    /// Current (novel, class); `None` before a stream's first frame.
    state: Option<(bool, usize)>,
    /// Consecutive frames whose raw flag differs from the current one.
    flag_run: usize,
    /// Candidate class and its run of consecutive frames.
    class_run: (usize, usize),
}

impl Smoother {
    /// The smoothed (novel, class) of a frame whose raw decision is (`novel`, `class`);
    /// `ahead` holds the raw decisions of the frames after it that the pipeline already has
    /// outputs for (within the lookahead), so a change that the next frames confirm is taken
    /// at the frame where it starts, not frames later.
    fn step(
        &mut self,
        cfg: &SmoothingConfig,
        novel: bool,
        class: usize,
        ahead: &[(bool, usize)],
    ) -> (bool, usize) {
        let Some((cur_novel, cur_class)) = self.state else {
            self.state = Some((novel, class));
            self.class_run = (class, 1);
            return (novel, class);
        };
        let flag = if novel == cur_novel {
            self.flag_run = 0;
            cur_novel
        } else {
            self.flag_run += 1;
            let need = if novel {
                cfg.novel_enter
            } else {
                cfg.novel_exit
            };
            let later = ahead.iter().take_while(|a| a.0 == novel).count();
            if self.flag_run + later >= need {
                self.flag_run = 0;
                novel
            } else {
                cur_novel
            }
        };
        if self.class_run.0 == class {
            self.class_run.1 += 1;
        } else {
            self.class_run = (class, 1);
        }
        let later = ahead.iter().take_while(|a| a.1 == class).count();
        let class = if class == cur_class || self.class_run.1 + later >= cfg.min_frames {
            class
        } else {
            cur_class
        };
        self.state = Some((flag, class));
        (flag, class)
    }
}

/// Fills `coords` (`[window, v, 3]` row-major, the last `have` frames real) in front with
/// copies of the first real frame. The pipeline's [`StartPolicy::Pad`] and the trainer's
/// windows before a take's start both go through here.
pub fn pad_front(coords: &mut [f32], v: usize, have: usize) {
    let stride = v * 3;
    let window = coords.len() / stride;
    if have == 0 || have >= window {
        return;
    }
    let pad = window - have;
    let (front, real) = coords.split_at_mut(pad * stride);
    let first = &real[..stride];
    for row in front.chunks_exact_mut(stride) {
        row.copy_from_slice(first);
    }
}

/// Window of the offline protocol: a sequence up to this long goes through the model at once
/// (73 min at 15 fps, 36 min at 30 fps); a longer one in pieces of this length.
pub const OFFLINE_WINDOW: usize = 1 << 16;

impl PipelineConfig {
    /// The offline protocol's pipeline: one window of [`OFFLINE_WINDOW`] frames and a hop as
    /// long, so a sequence is decided at its end from one inference over all of it (a short
    /// start: the whole sequence is real). Sync and smoothing stay as configured.
    pub fn offline(&self) -> PipelineConfig {
        PipelineConfig {
            window: OFFLINE_WINDOW,
            hop: OFFLINE_WINDOW,
            lookahead: 0,
            start: StartPolicy::Short,
            fusion: Fusion::Last,
            // The paper's protocol scores each frame, and so do its thresholds.
            novelty_pool: 0,
            ..self.clone()
        }
    }

    /// Checks that the knobs are consistent.
    pub fn validate(&self) -> Result<()> {
        if self.window == 0 || self.hop == 0 {
            return Err(Error::Config("pipeline window and hop must be >= 1".into()));
        }
        if self.hop + self.lookahead > self.window {
            return Err(Error::Config(format!(
                "pipeline hop ({}) + lookahead ({}) must not exceed window ({})",
                self.hop, self.lookahead, self.window
            )));
        }
        self.smoothing.validate()?;
        self.sync.validate()
    }
}

/// One decided frame: the published decision plus the raw model output behind it.
#[derive(Debug, Clone, PartialEq)]
pub struct DecidedFrame {
    /// Frame number in the stream (0-based, order of assembly).
    pub index: u64,
    /// The decision as published on `/owas/actions`.
    pub action: FrameAction,
    /// The frame's known-class logits `[K]`.
    pub logits: Vec<f32>,
    /// The frame's feature vector `[Cd]` (what offline evaluation clusters).
    pub feat: Vec<f32>,
}

/// Counters of the pipeline's work.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PipelineStats {
    /// Frames that entered the window.
    pub frames_in: u64,
    /// Frames decided.
    pub frames_decided: u64,
    /// Model runs.
    pub inferences: u64,
    /// Frames that left the window undecided because an inference had failed.
    pub frames_dropped_undecided: u64,
}

/// The online pipeline (see the module docs for window, padding and decision policy).
pub struct Pipeline {
    cfg: PipelineConfig,
    assembler: FrameAssembler,
    model: Box<dyn WindowModel + Send>,
    class_names: Vec<String>,
    novelty: Novelty,
    clusterer: Clusterer,
    num_nodes: usize,
    window: VecDeque<Frame>,
    /// Fused outputs of the undecided frames, oldest (= `next_decide`) first.
    pending: VecDeque<Fused>,
    smoother: Smoother,
    /// The decided part of the current predicted-class run, for `novelty_pool`.
    run: PoolRun,
    /// Index of the next frame to decide; all earlier frames are decided.
    next_decide: u64,
    since_inference: usize,
    stats: PipelineStats,
    /// Assembly counts of streams ended by [`Pipeline::new_stream`].
    past_rejects: RejectCounts,
}

impl Pipeline {
    /// A pipeline for `layout` around `model`, whose known classes are named `class_names`
    /// (in model order), with a logit-based novelty score.
    pub fn new(
        layout: &Layout,
        model: Box<dyn WindowModel + Send>,
        class_names: Vec<String>,
        detector: NoveltyDetector,
        cluster: &ClusterConfig,
        cfg: &PipelineConfig,
    ) -> Result<Self> {
        let novelty = Novelty::new(detector, None)?;
        Self::with_novelty(layout, model, class_names, novelty, cluster, cfg)
    }

    /// [`Pipeline::new`] with any novelty rule, feature-based ones included.
    pub fn with_novelty(
        layout: &Layout,
        model: Box<dyn WindowModel + Send>,
        class_names: Vec<String>,
        novelty: Novelty,
        cluster: &ClusterConfig,
        cfg: &PipelineConfig,
    ) -> Result<Self> {
        cfg.validate()?;
        if let Some(st) = novelty.stats() {
            if st.dim() != model.feat_dim() {
                return Err(Error::Config(format!(
                    "feature statistics of dimension {} for a model with {} feature channels",
                    st.dim(),
                    model.feat_dim()
                )));
            }
        }
        if class_names.len() != model.num_classes() {
            return Err(Error::Config(format!(
                "{} class names for a model with {} classes",
                class_names.len(),
                model.num_classes()
            )));
        }
        if model.num_classes() == 0 || model.feat_dim() == 0 {
            return Err(Error::Config(
                "model has no classes or no feature channels".into(),
            ));
        }
        Ok(Pipeline {
            assembler: FrameAssembler::new(layout, &cfg.sync)?,
            clusterer: Clusterer::new(cluster, model.feat_dim(), novelty.shared_stats())?,
            num_nodes: layout.num_nodes(),
            // Grown on demand beyond that: the offline window is far longer than most streams.
            window: VecDeque::with_capacity(cfg.window.min(1024)),
            pending: VecDeque::with_capacity(cfg.window.min(1024)),
            smoother: Smoother::default(),
            run: PoolRun::default(),
            cfg: cfg.clone(),
            model,
            class_names,
            novelty,
            next_decide: 0,
            since_inference: 0,
            stats: PipelineStats::default(),
            past_rejects: RejectCounts::default(),
        })
    }

    /// Assembly counts of the current stream (rejected and skipped input by reason).
    pub fn rejects(&self) -> &RejectCounts {
        self.assembler.rejects()
    }

    /// Work counters so far.
    pub fn stats(&self) -> PipelineStats {
        self.stats
    }

    /// The configuration in use.
    pub fn config(&self) -> &PipelineConfig {
        &self.cfg
    }

    /// The novelty rule in effect.
    pub fn novelty(&self) -> &Novelty {
        &self.novelty
    }

    /// Changes the novelty threshold from the next decision on (frames already decided keep
    /// theirs).
    pub fn set_threshold(&mut self, threshold: f32) -> Result<()> {
        if !threshold.is_finite() {
            return Err(Error::Config(format!(
                "novelty threshold must be finite, got {threshold}"
            )));
        }
        self.novelty.set_threshold(threshold);
        Ok(())
    }

    /// Changes the decision smoothing from the next decision on; the run counts so far are
    /// kept, so a flag that is on stays on until the new exit count is met.
    pub fn set_smoothing(&mut self, smoothing: SmoothingConfig) -> Result<()> {
        smoothing.validate()?;
        self.cfg.smoothing = smoothing;
        Ok(())
    }

    /// Names of the model's known classes.
    pub fn class_names(&self) -> &[String] {
        &self.class_names
    }

    /// Frames assembled but not decided yet (inside the window), plus skeletons still waiting
    /// for their objects.
    pub fn num_pending(&self) -> usize {
        (self.stats.frames_in - self.next_decide) as usize + self.assembler.num_pending()
    }

    /// Takes one skeleton message; returns the frames decided because of it.
    pub fn push_skeleton(&mut self, msg: &Skeleton) -> Result<Vec<DecidedFrame>> {
        let frames = self.assembler.push_skeleton(msg);
        self.push_frames(frames)
    }

    /// Takes one objects message; returns the frames decided because of it.
    pub fn push_objects(&mut self, msg: &Objects) -> Result<Vec<DecidedFrame>> {
        let frames = self.assembler.push_objects(msg);
        self.push_frames(frames)
    }

    /// Takes one message of either kind.
    pub fn push(&mut self, input: StreamInput<'_>) -> Result<Vec<DecidedFrame>> {
        let frames = self.assembler.push(input);
        self.push_frames(frames)
    }

    /// Takes a batch of messages in order; the same as pushing them one by one.
    pub fn push_all<'a>(
        &mut self,
        inputs: impl IntoIterator<Item = StreamInput<'a>>,
    ) -> Result<Vec<DecidedFrame>> {
        let mut out = Vec::new();
        for input in inputs {
            out.extend(self.push(input)?);
        }
        Ok(out)
    }

    /// Takes an already assembled frame (bypasses the assembler; its node count must match).
    pub fn push_frame(&mut self, frame: Frame) -> Result<Vec<DecidedFrame>> {
        if frame.nodes.len() != self.num_nodes {
            return Err(Error::Input(format!(
                "frame at {:?} has {} nodes, layout has {}",
                frame.stamp,
                frame.nodes.len(),
                self.num_nodes
            )));
        }
        let mut out = Vec::new();
        self.enter(frame, &mut out)?;
        Ok(out)
    }

    /// End of stream: resolves pending skeletons and decides every frame still pending.
    /// Pushing more afterwards continues the same stream (the window is kept).
    pub fn flush(&mut self) -> Result<Vec<DecidedFrame>> {
        let frames = self.assembler.flush();
        let mut out = self.push_frames(frames)?;
        if self.next_decide < self.stats.frames_in {
            self.infer_and_decide(self.stats.frames_in, &mut out)?;
        }
        Ok(out)
    }

    /// Ends the current stream like [`Pipeline::flush`], then starts a new one (a new take
    /// or recording): the window and the time sync start afresh, so stamps may restart, while
    /// the novel-frame clusterer keeps its state so pseudo-class ids stay stable across
    /// streams. Frame indices keep counting up.
    pub fn new_stream(&mut self) -> Result<Vec<DecidedFrame>> {
        let out = self.flush()?;
        let fresh = FrameAssembler::new_like(&self.assembler)?;
        let old = std::mem::replace(&mut self.assembler, fresh);
        self.past_rejects.add(old.rejects());
        self.window.clear();
        self.pending.clear();
        self.smoother = Smoother::default();
        self.run = PoolRun::default();
        self.clusterer.end_run();
        self.since_inference = 0;
        Ok(out)
    }

    /// Assembly counts over all streams since the pipeline was made.
    pub fn total_rejects(&self) -> RejectCounts {
        let mut r = self.past_rejects.clone();
        r.add(self.assembler.rejects());
        r
    }

    /// The online clusterer of novel-frame features (for reports).
    pub fn clusterer(&self) -> &Clusterer {
        &self.clusterer
    }

    fn push_frames(&mut self, frames: Vec<Frame>) -> Result<Vec<DecidedFrame>> {
        let mut out = Vec::new();
        for f in frames {
            self.enter(f, &mut out)?;
        }
        Ok(out)
    }

    fn enter(&mut self, frame: Frame, out: &mut Vec<DecidedFrame>) -> Result<()> {
        if self.window.len() == self.cfg.window {
            self.window.pop_front();
            let evicted = self.stats.frames_in - self.window.len() as u64 - 1;
            if evicted >= self.next_decide {
                // Only after a failed inference: the frame can no longer be decided.
                self.next_decide = evicted + 1;
                self.pending.pop_front();
                self.stats.frames_dropped_undecided += 1;
                tracing::warn!(
                    frame = evicted,
                    "frame left the window undecided (an inference failed)"
                );
            }
        }
        self.window.push_back(frame);
        self.stats.frames_in += 1;
        self.since_inference += 1;
        let waiting = self.cfg.start == StartPolicy::Wait && self.window.len() < self.cfg.window;
        if self.since_inference >= self.cfg.hop && !waiting {
            let until = self
                .stats
                .frames_in
                .saturating_sub(self.cfg.lookahead as u64);
            self.infer_and_decide(until, out)?;
        }
        Ok(())
    }

    /// Runs the model on the window, adds its columns to every undecided frame's fused
    /// output, and decides frames `next_decide..until`.
    fn infer_and_decide(&mut self, until: u64, out: &mut Vec<DecidedFrame>) -> Result<()> {
        self.since_inference = 0;
        let t = self.window.len();
        if t == 0 {
            return Ok(());
        }
        let v = self.num_nodes;
        let stride = v * 3;
        // Columns of the model input before the window's first real frame.
        let (lead, t_in) = match self.cfg.start {
            StartPolicy::Pad if t < self.cfg.window => {
                let t_in = self.cfg.window.div_ceil(4) * 4;
                (self.cfg.window - t, t_in)
            }
            _ => (0, t.div_ceil(4) * 4),
        };
        let mut coords = vec![0f32; t_in * stride];
        for (i, f) in self.window.iter().enumerate() {
            let row = &mut coords[(lead + i) * stride..(lead + i + 1) * stride];
            for (dst, src) in row.chunks_exact_mut(3).zip(&f.nodes) {
                dst.copy_from_slice(src);
            }
        }
        pad_front(&mut coords[..(lead + t) * stride], v, t);
        let y = self.model.infer(&coords, t_in)?;
        self.stats.inferences += 1;
        let k = self.model.num_classes();
        let cd = self.model.feat_dim();
        if y.logits.len() != k * t_in || y.feat.len() != cd * t_in {
            return Err(Error::Other(format!(
                "model returned {} logits and {} features for t = {t_in}; expected {k}×{t_in} and {cd}×{t_in}",
                y.logits.len(),
                y.feat.len()
            )));
        }
        let first = self.stats.frames_in - t as u64;
        // Every undecided frame in the window gets this inference's column.
        let start = self.next_decide.max(first);
        for idx in start..self.stats.frames_in {
            let col = lead + (idx - first) as usize;
            let slot = (idx - self.next_decide) as usize;
            if slot == self.pending.len() {
                self.pending.push_back(Fused::new(k, cd));
            }
            let fused = &mut self.pending[slot];
            if self.cfg.fusion == Fusion::Last {
                fused.clear();
            }
            fused.add(&y, t_in, col);
        }
        let until = until.min(self.stats.frames_in);
        let pool = self.cfg.novelty_pool;
        // Scores of every undecided frame: pooling reads the run ahead, smoothing the raw
        // decisions ahead.
        let smoothing = self.cfg.smoothing != SmoothingConfig::default();
        let ahead_scores: Vec<FrameScore> = if smoothing || pool > 1 {
            self.pending
                .iter()
                .map(|f| {
                    let (l, x) = f.peek_mean();
                    self.novelty.score(&l, &x)
                })
                .collect()
        } else {
            Vec::new()
        };
        let pooled = if pool > 1 {
            pooled_scores(&ahead_scores, &self.run, pool)
        } else {
            Vec::new()
        };
        let raw: Vec<(bool, usize)> = if smoothing {
            ahead_scores
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    let mut s = *s;
                    if let Some(&p) = pooled.get(i) {
                        s.novelty = p;
                    }
                    (self.novelty.is_novel(&s), s.class)
                })
                .collect()
        } else {
            Vec::new()
        };
        let mut decided = 0usize;
        while self.next_decide < until {
            let idx = self.next_decide;
            let Some(fused) = self.pending.pop_front() else {
                break;
            };
            self.next_decide += 1;
            let (logits, feat) = fused.mean();
            let stamp = self.window[(idx - first) as usize].stamp;
            // The same sums as the lookahead's mean: scored there already when it was needed.
            let mut s = match ahead_scores.get(decided) {
                Some(s) => *s,
                None => self.novelty.score(&logits, &feat),
            };
            if pool > 1 {
                // The raw score joins the run; the decision reads the pooled one.
                self.run.push(s.class, s.novelty, pool);
                if let Some(&p) = pooled.get(decided) {
                    s.novelty = p;
                }
            }
            decided += 1;
            let ahead = raw.get(decided..).unwrap_or(&[]);
            let (novel, class) = self.smoother.step(
                &self.cfg.smoothing,
                self.novelty.is_novel(&s),
                s.class,
                ahead,
            );
            let action = if novel {
                // With `m: auto` a novel frame may belong to no pseudo-class yet.
                let j = self.clusterer.assign(&feat);
                FrameAction {
                    stamp,
                    label_id: j.map_or(-1, |j| (k + j) as i32),
                    label_name: j.map_or_else(|| "novel".to_string(), |j| format!("novel-{j}")),
                    novel: true,
                    novelty_score: s.novelty,
                    known_confidence: s.known_confidence,
                    pseudo_class: j.map_or(-1, |j| j as i32),
                }
            } else {
                self.clusterer.end_run();
                FrameAction {
                    stamp,
                    label_id: class as i32,
                    label_name: self.class_names.get(class).cloned().unwrap_or_default(),
                    novel: false,
                    novelty_score: s.novelty,
                    known_confidence: s.known_confidence,
                    pseudo_class: -1,
                }
            };
            out.push(DecidedFrame {
                index: idx,
                action,
                logits,
                feat,
            });
            self.stats.frames_decided += 1;
        }
        Ok(())
    }
}

/// The decided frames of the current run of one predicted class: their raw novelty scores,
/// the last `novelty_pool` of them.
#[derive(Debug, Clone, Default)]
struct PoolRun {
    class: Option<usize>,
    scores: VecDeque<f32>,
}

impl PoolRun {
    /// A decided frame's raw score; a new class starts a new run.
    fn push(&mut self, class: usize, score: f32, pool: usize) {
        if self.class != Some(class) {
            self.class = Some(class);
            self.scores.clear();
        }
        if self.scores.len() == pool {
            self.scores.pop_front();
        }
        self.scores.push_back(score);
    }
}

/// The pooled novelty score of every undecided frame (see the module docs): `scores` are the
/// undecided frames' raw scores, oldest first; `run` the decided part of the current run,
/// which the first undecided run continues if its class is the same. Each run's frames get
/// the mean of its last `pool` raw scores.
fn pooled_scores(scores: &[FrameScore], run: &PoolRun, pool: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(scores.len());
    let mut i = 0;
    while i < scores.len() {
        let c = scores[i].class;
        let end = i + scores[i..].iter().take_while(|s| s.class == c).count();
        // The run's raw scores in order, its decided part first; the mean of the last `pool`.
        let decided = if i == 0 && run.class == Some(c) {
            run.scores.len()
        } else {
            0
        };
        let all = run
            .scores
            .iter()
            .take(decided)
            .chain(scores[i..end].iter().map(|s| &s.novelty));
        let n = decided + (end - i);
        let skip = n.saturating_sub(pool);
        let take = n - skip;
        let mean = (all.skip(skip).map(|&v| v as f64).sum::<f64>() / take as f64) as f32;
        out.extend(std::iter::repeat_n(mean, end - i));
        i = end;
    }
    out
}

/// Sums of one frame's outputs over the inferences that covered it.
#[derive(Debug, Clone)]
struct Fused {
    logits: Vec<f32>,
    feat: Vec<f32>,
    count: u32,
}

impl Fused {
    fn new(k: usize, cd: usize) -> Self {
        Fused {
            logits: vec![0.0; k],
            feat: vec![0.0; cd],
            count: 0,
        }
    }

    fn clear(&mut self) {
        self.logits.fill(0.0);
        self.feat.fill(0.0);
        self.count = 0;
    }

    /// Adds column `col` of an output of `t` columns.
    fn add(&mut self, y: &WindowOutput, t: usize, col: usize) {
        for (c, l) in self.logits.iter_mut().enumerate() {
            *l += y.logits[c * t + col];
        }
        for (c, f) in self.feat.iter_mut().enumerate() {
            *f += y.feat[c * t + col];
        }
        self.count += 1;
    }

    /// The mean so far, leaving the sums as they are.
    fn peek_mean(&self) -> (Vec<f32>, Vec<f32>) {
        self.clone().mean()
    }

    /// The mean (a single inference's column exactly as it came).
    fn mean(mut self) -> (Vec<f32>, Vec<f32>) {
        if self.count > 1 {
            let inv = 1.0 / self.count as f32;
            self.logits.iter_mut().for_each(|x| *x *= inv);
            self.feat.iter_mut().for_each(|x| *x *= inv);
        }
        (self.logits, self.feat)
    }
}

/// The `/owas/actions` message for a batch of decided frames (header stamp = the newest
/// frame's stamp; `None` for an empty batch).
pub fn actions_message(frame_id: &str, frames: &[DecidedFrame]) -> Option<ActionSegmentation> {
    let last = frames.last()?;
    Some(ActionSegmentation {
        header: Header {
            stamp: last.action.stamp,
            frame_id: frame_id.to_string(),
        },
        frames: frames.iter().map(|f| f.action.clone()).collect(),
    })
}
