//! Evaluation reports of a replay (or `owas eval`): `report.json`, `report.md`, the figures
//! (as data, for the caller to draw) and the per-frame export `frames.csv`.
//!
//! Every number in the report comes from [`crate::metrics::Evaluator`] over the replayed
//! frames, one sequence at a time ([`ReportBuilder`]), with ACC_OOD's K-means using M = the
//! number of novel classes the model was trained without (the paper's protocol).
//! `report.json` holds only deterministic values (no times, no output paths), so two runs over
//! the same input give the same bytes; there are figures only when ground truth is present.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::bag::{BagHealth, BagStatus};
use crate::config::Protocol;
use crate::error::{Error, Result};
use crate::figure::{Figure, Lane, Plot, ScatterGroup, Swatch};
use crate::layout::Layout;
use crate::metrics::{self, EvalConfig, Report, TABLE_HEADER, UNKNOWN};
use crate::openworld::{ClusterConfig, NoveltyDetector};
use crate::replay::SequenceResult;
use crate::runtime::Runtime;
use crate::stream::{PipelineConfig, RejectCounts};

/// Most points the t-SNE plot embeds (a stratified subsample of the labelled frames).
pub const DEFAULT_TSNE_POINTS: usize = 1500;

/// The model behind a report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    /// Model file as given.
    pub path: String,
    /// Layout name.
    pub layout: String,
    /// Output (known) class names in model order.
    pub classes: Vec<String>,
    /// Novel class names.
    pub novel_classes: Vec<String>,
    /// Novelty decision in effect.
    pub detector: NoveltyDetector,
    /// ID recall the model's threshold was calibrated for.
    pub calibration_recall: Option<f64>,
}

/// What happened in one replayed sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SequenceSummary {
    /// Sequence name.
    pub name: String,
    /// Input bag as given.
    pub bag: String,
    /// File name of the output bag, when written (in the output folder).
    pub output_bag: Option<String>,
    /// Split from the bag's metadata.
    pub split: Option<String>,
    /// Decided frames.
    pub frames: usize,
    /// Frames with ground truth.
    pub labelled_frames: usize,
    /// Frames flagged novel.
    pub flagged_frames: usize,
    /// Closed segments.
    pub segments: usize,
    /// `/owas/actions` messages.
    pub action_messages: usize,
    /// Open-set frame accuracy of this sequence (percent), with ground truth.
    pub acc_open: Option<f64>,
    /// Assembly and label-matching counts.
    pub rejects: RejectCounts,
    /// Messages that did not decode.
    pub undecodable_messages: u64,
    /// Messages of other topics or types.
    pub other_messages: u64,
    /// Messages fed out of log-time order.
    pub out_of_order_messages: u64,
    /// The bag's status: ok, salvaged (with counts and the damage) or unreadable (why).
    #[serde(default)]
    pub bag_status: BagHealth,
    /// The bag was damaged and messages were or may have been lost: the sequence may end
    /// early or have a gap. Its frames are scored like any others.
    #[serde(default)]
    pub cut_short: bool,
    /// The task (scene) from the bag's metadata.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task: Option<String>,
    /// Frames whose truth is a known class.
    #[serde(default)]
    pub known_frames: usize,
    /// Known-class frames flagged novel.
    #[serde(default)]
    pub known_flagged: usize,
    /// Frames whose truth is a novel class.
    #[serde(default)]
    pub novel_frames: usize,
}

/// The ID recall of one group of tasks.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TaskGroup {
    /// The tasks, sorted.
    pub tasks: Vec<String>,
    /// Known-class frames of their sequences.
    pub known_frames: usize,
    /// Share of those kept known (percent); `None` without such frames.
    pub id_recall: Option<f64>,
}

/// The ID recall split by task (scene): the tasks none of whose sequences holds a novel
/// action, where the calibration's regime (validation takes of known actions) applies, and
/// the tasks with a novel action, where the known frames share the scene (the other hand,
/// the neighbouring steps) with it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct IdRecallByTask {
    /// Tasks of known actions only.
    pub known_only: TaskGroup,
    /// Tasks with a novel action in some sequence.
    pub with_novel: TaskGroup,
    /// Labelled sequences without a task in their metadata (in neither group).
    pub without_task: usize,
}

impl IdRecallByTask {
    /// The split over the labelled sequences that name their task; `None` when none does.
    pub fn of(sequences: &[SequenceSummary]) -> Option<Self> {
        use std::collections::BTreeMap;
        let labelled = sequences.iter().filter(|s| s.labelled_frames > 0);
        // task -> (has a novel frame, known frames, known flagged)
        let mut tasks: BTreeMap<&str, (bool, usize, usize)> = BTreeMap::new();
        let mut without_task = 0;
        for seq in labelled {
            let Some(task) = seq.task.as_deref() else {
                without_task += 1;
                continue;
            };
            let t = tasks.entry(task).or_default();
            t.0 |= seq.novel_frames > 0;
            t.1 += seq.known_frames;
            t.2 += seq.known_flagged;
        }
        if tasks.is_empty() {
            return None;
        }
        let group = |novel: bool| {
            let mut g = TaskGroup::default();
            let mut flagged = 0;
            for (name, &(has_novel, known, fl)) in &tasks {
                if has_novel == novel {
                    g.tasks.push(name.to_string());
                    g.known_frames += known;
                    flagged += fl;
                }
            }
            g.id_recall = (g.known_frames > 0)
                .then(|| 100.0 * (g.known_frames - flagged) as f64 / g.known_frames as f64);
            g
        };
        Some(IdRecallByTask {
            known_only: group(false),
            with_novel: group(true),
            without_task,
        })
    }
}

/// Sums over all sequences.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Totals {
    /// Bags replayed.
    pub bags: usize,
    /// Decided frames.
    pub frames: usize,
    /// Frames with ground truth.
    pub labelled_frames: usize,
    /// Frames flagged novel.
    pub flagged_frames: usize,
    /// Closed segments.
    pub segments: usize,
    /// `/owas/actions` messages.
    pub action_messages: usize,
    /// Assembly and label-matching counts.
    pub rejects: RejectCounts,
    /// Messages that did not decode.
    pub undecodable_messages: u64,
    /// Messages of other topics or types.
    pub other_messages: u64,
    /// Bags read in full.
    #[serde(default)]
    pub bags_ok: usize,
    /// Damaged bags whose readable messages were used.
    #[serde(default)]
    pub bags_salvaged: usize,
    /// Bags from which nothing could be read.
    #[serde(default)]
    pub bags_unreadable: usize,
}

impl Totals {
    /// The sums over the sequences' summaries.
    pub fn of(sequences: &[SequenceSummary]) -> Self {
        let mut t = Totals {
            bags: sequences.len(),
            ..Totals::default()
        };
        for q in sequences {
            t.frames += q.frames;
            t.labelled_frames += q.labelled_frames;
            t.flagged_frames += q.flagged_frames;
            t.segments += q.segments;
            t.action_messages += q.action_messages;
            t.rejects.add(&q.rejects);
            t.undecodable_messages += q.undecodable_messages;
            t.other_messages += q.other_messages;
            match q.bag_status.status {
                BagStatus::Ok => t.bags_ok += 1,
                BagStatus::Salvaged => t.bags_salvaged += 1,
                BagStatus::Unreadable => t.bags_unreadable += 1,
            }
        }
        t
    }

    /// `3 ok, 1 salvaged, 0 unreadable`.
    pub fn bag_counts(&self) -> String {
        format!(
            "{} ok, {} salvaged, {} unreadable",
            self.bags_ok, self.bags_salvaged, self.bags_unreadable
        )
    }
}

/// Frame counts of truth classes (rows) against predictions (columns).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Confusion {
    /// Truth class names (layout classes that occur).
    pub rows: Vec<String>,
    /// Prediction names: the model's classes, then `novel-j` for each pseudo-class.
    pub cols: Vec<String>,
    /// `counts[row][col]`.
    pub counts: Vec<Vec<u64>>,
}

/// The whole report (`report.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Program and version.
    pub tool: String,
    /// The model.
    pub model: ModelInfo,
    /// Pipeline settings.
    pub pipeline: PipelineConfig,
    /// Online clusterer settings (`m` resolved).
    pub cluster: ClusterConfig,
    /// Settings of the metrics (K-means M, seed, restarts).
    pub eval: EvalConfig,
    /// Per-sequence summaries, in replay order.
    pub sequences: Vec<SequenceSummary>,
    /// Sums.
    pub totals: Totals,
    /// Every metric of the protocol; `None` without ground truth.
    pub metrics: Option<Report>,
    /// Confusion counts; `None` without ground truth.
    pub confusion: Option<Confusion>,
    /// The protocol of `metrics`, `sequences` and `confusion`.
    #[serde(default)]
    pub protocol: Protocol,
    /// Every protocol evaluated (`owas eval --protocol both`), this report's first.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub protocols: Vec<ProtocolMetrics>,
    /// This protocol's ID recall by task, when the bags name their tasks.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub id_recall_by_task: Option<IdRecallByTask>,
}

/// The Table I metrics of one protocol over the same test takes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProtocolMetrics {
    /// Online or offline.
    pub protocol: Protocol,
    /// The novelty decision in effect (each protocol has its calibrated threshold).
    pub detector: NoveltyDetector,
    /// Pipeline settings under this protocol.
    pub pipeline: PipelineConfig,
    /// Every metric; `None` without ground truth.
    pub metrics: Option<Report>,
}

impl EvalReport {
    /// The report with the Table I rows of `others` (other protocols over the same takes)
    /// after its own.
    pub fn with_protocols(mut self, others: &[ProtocolMetrics]) -> Self {
        if !others.is_empty() {
            self.protocols = std::iter::once(self.protocol_metrics())
                .chain(others.iter().cloned())
                .collect();
        }
        self
    }

    /// This report's own protocol as a [`ProtocolMetrics`].
    pub fn protocol_metrics(&self) -> ProtocolMetrics {
        ProtocolMetrics {
            protocol: self.protocol,
            detector: self.model.detector.clone(),
            pipeline: self.pipeline.clone(),
            metrics: self.metrics.clone(),
        }
    }
}

/// Metric settings for `rt`'s model: M = its number of novel classes.
pub fn eval_config(rt: &Runtime) -> EvalConfig {
    EvalConfig {
        m: (!rt.classes.novel.is_empty()).then_some(rt.classes.novel.len()),
        stats: rt.stats.clone(),
        ..EvalConfig::default()
    }
}

/// Open-set label sequences (truth, prediction) of one sequence, as the metrics read them.
fn open_labels(rt: &Runtime, r: &SequenceResult) -> (Vec<i64>, Vec<i64>) {
    r.frames
        .iter()
        .map(|f| {
            let t = if f.truth >= 0 && rt.classes.novel.contains(&(f.truth as usize)) {
                UNKNOWN
            } else {
                f.truth
            };
            let p = if f.novel {
                UNKNOWN
            } else {
                rt.classes.known.get(f.closed_set).map_or(-3, |&c| c as i64)
            };
            (t, p)
        })
        .unzip()
}

/// Builds the report of a replay (metrics only when some sequence has ground truth): a
/// [`ReportBuilder`] over `results`.
pub fn build(rt: &Runtime, results: &[SequenceResult]) -> Result<EvalReport> {
    let mut b = ReportBuilder::new(rt, None, false);
    for r in results {
        b.add(r.clone())?;
    }
    Ok(b.finish(0)?.0)
}

/// Novelty scores kept per group for the score histogram, at most (a uniform sample beyond).
pub const HISTOGRAM_SCORES: usize = 100_000;

/// A prediction column of the confusion counts and the timelines, before the number of
/// pseudo-class columns is known.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Predicted {
    /// A model (known) class.
    Model(usize),
    /// A pseudo-class id.
    Pseudo(usize),
    /// Novel, in no pseudo-class yet (`m: auto`).
    Ungrouped,
}

impl Predicted {
    fn of(f: &crate::replay::FrameRow) -> Self {
        if f.novel && f.pseudo_class < 0 {
            Predicted::Ungrouped
        } else if f.novel {
            Predicted::Pseudo(f.pseudo_class as usize)
        } else {
            Predicted::Model(f.closed_set)
        }
    }
}

/// A uniform sample of at most `cap` values of a stream (Vitter's algorithm R, seeded):
/// every value while they fit. Hand-written because `rand`'s samplers take the whole
/// iterator at once.
#[derive(Debug)]
struct Reservoir {
    cap: usize,
    seen: u64,
    values: Vec<f32>,
    rng: rand::rngs::StdRng,
}

impl Reservoir {
    fn new(cap: usize, seed: u64) -> Self {
        Reservoir {
            cap,
            seen: 0,
            values: Vec::new(),
            rng: rand::rngs::StdRng::seed_from_u64(seed),
        }
    }

    fn push(&mut self, v: f32) {
        use rand::Rng;
        if self.values.len() < self.cap {
            self.values.push(v);
        } else {
            let j = self.rng.random_range(0..=self.seen);
            if let Some(slot) = self.values.get_mut(j as usize) {
                *slot = v;
            }
        }
        self.seen += 1;
    }
}

/// One sequence's timeline, labels as [`Predicted`] until the columns are known.
#[derive(Debug)]
struct TimelineRuns {
    name: String,
    truth: Lane,
    pred: Vec<(Predicted, usize)>,
}

/// The report of a replay, built one sequence at a time: each [`SequenceResult`] is digested
/// as it comes (its summary, the streaming metrics of [`metrics::Evaluator`], the
/// confusion counts and, for the figures, run-length timelines and a bounded sample of
/// novelty scores), and only the sequences whose features are kept stay whole: all of them
/// without a feature budget, else the budget's [`crate::replay::FeatureSample`]. With a
/// budget, memory grows with the number of sequences (their summaries), not with their
/// frames.
pub struct ReportBuilder<'a> {
    rt: &'a Runtime,
    eval: EvalConfig,
    evaluator: metrics::Evaluator,
    sequences: Vec<SequenceSummary>,
    any_truth: bool,
    confusion: std::collections::BTreeMap<(usize, Predicted), u64>,
    /// Over every frame of the sequences with truth: pseudo-class columns (one more than the
    /// largest id published) and whether some novel frame had none.
    pseudo_columns: usize,
    ungrouped: bool,
    sample: Option<crate::replay::FeatureSample>,
    /// Sequences with truth whose features are kept, by arrival index.
    kept: std::collections::BTreeMap<usize, SequenceResult>,
    /// Figure data, when figures are wanted.
    scores: Option<Vec<Reservoir>>,
    timelines: Vec<TimelineRuns>,
}

impl<'a> ReportBuilder<'a> {
    /// A report of no sequence yet. `feature_frames` is the feature budget (`None`: every
    /// sequence's features are kept); `figures` collects what [`ReportBuilder::finish`] needs
    /// for the figures.
    pub fn new(rt: &'a Runtime, feature_frames: Option<usize>, figures: bool) -> Self {
        let eval = eval_config(rt);
        ReportBuilder {
            rt,
            evaluator: metrics::Evaluator::new(rt.classes.clone(), eval.clone()),
            eval,
            sequences: Vec::new(),
            any_truth: false,
            confusion: Default::default(),
            pseudo_columns: 0,
            ungrouped: false,
            sample: feature_frames.map(crate::replay::FeatureSample::new),
            kept: Default::default(),
            // ID first, then each novel class.
            scores: figures.then(|| {
                (0..=rt.classes.novel.len())
                    .map(|g| Reservoir::new(HISTOGRAM_SCORES, g as u64))
                    .collect()
            }),
            timelines: Vec::new(),
        }
    }

    /// Digests the next sequence of the replay; it is kept (frames and features) only if its
    /// features are.
    pub fn add(&mut self, r: SequenceResult) -> Result<()> {
        let rt = self.rt;
        let labelled = r.frames.iter().filter(|f| f.truth >= 0).count();
        let flagged = r.frames.iter().filter(|f| f.novel).count();
        let is_known = |f: &&crate::replay::FrameRow| {
            f.truth >= 0 && rt.classes.known.contains(&(f.truth as usize))
        };
        let known_frames = r.frames.iter().filter(is_known).count();
        let known_flagged = r.frames.iter().filter(is_known).filter(|f| f.novel).count();
        let novel_frames = r
            .frames
            .iter()
            .filter(|f| f.truth >= 0 && rt.classes.novel.contains(&(f.truth as usize)))
            .count();
        let acc_open = if labelled > 0 {
            let (t, p) = open_labels(rt, &r);
            Some(metrics::frame_accuracy(&[p], &[t])?)
        } else {
            None
        };
        self.sequences.push(SequenceSummary {
            name: r.name.clone(),
            bag: r.bag.display().to_string(),
            output_bag: r
                .output_bag
                .as_ref()
                .and_then(|p| p.file_name())
                .map(|s| s.to_string_lossy().into_owned()),
            split: r.split.map(|s| s.as_str().to_string()),
            frames: r.frames.len(),
            labelled_frames: labelled,
            flagged_frames: flagged,
            segments: r.segments,
            action_messages: r.action_messages,
            acc_open,
            rejects: r.rejects.clone(),
            undecodable_messages: r.undecodable_messages,
            other_messages: r.other_messages,
            out_of_order_messages: r.out_of_order_messages,
            bag_status: r.health.clone(),
            cut_short: r.cut_short(),
            task: r.task.clone(),
            known_frames,
            known_flagged,
            novel_frames,
        });
        if !r.has_truth() {
            return Ok(());
        }
        self.any_truth = true;
        let feat_dim = rt.meta.model.feat_dim();
        self.evaluator.push(&r.records(feat_dim))?;
        for f in r.frames.iter().filter(|f| f.novel) {
            match Predicted::of(f) {
                Predicted::Pseudo(j) => self.pseudo_columns = self.pseudo_columns.max(j + 1),
                Predicted::Ungrouped => self.ungrouped = true,
                Predicted::Model(_) => {}
            }
        }
        for f in r.frames.iter().filter(|f| f.truth >= 0) {
            *self
                .confusion
                .entry((f.truth as usize, Predicted::of(f)))
                .or_default() += 1;
        }
        if let Some(groups) = self.scores.as_mut() {
            for f in r.frames.iter().filter(|f| f.truth >= 0) {
                let c = f.truth as usize;
                let g = if rt.classes.known.contains(&c) {
                    Some(0)
                } else {
                    rt.classes.novel.iter().position(|&n| n == c).map(|i| i + 1)
                };
                if let Some(g) = g {
                    groups[g].push(f.score);
                }
            }
            let mut truth = Lane::new("truth");
            let mut pred = Vec::new();
            for f in &r.frames {
                truth.push((f.truth >= 0).then_some(f.truth as usize));
                crate::figure::push_run(&mut pred, Predicted::of(f));
            }
            self.timelines.push(TimelineRuns {
                name: r.name.clone(),
                truth,
                pred,
            });
        }
        if !r.features.is_empty() {
            let id = self.sequences.len() - 1;
            let keep = match self.sample.as_mut() {
                None => true,
                Some(s) => {
                    let o = s.offer_id(id, &r.name, &r.bag, labelled);
                    for i in o.evicted {
                        self.kept.remove(&i);
                    }
                    o.kept
                }
            };
            if keep {
                self.kept.insert(id, r);
            }
        }
        Ok(())
    }

    /// The report, and with ground truth and figures asked for at [`ReportBuilder::new`] its
    /// figures (t-SNE of at most `max_tsne_points` frames of the kept sequences).
    pub fn finish(self, max_tsne_points: usize) -> Result<(EvalReport, Vec<Figure>)> {
        let rt = self.rt;
        let layout = &rt.layout;
        if let Some(s) = &self.sample {
            s.log();
        }
        let (m, ungrouped) = (self.pseudo_columns, self.ungrouped);
        let k = rt.class_names.len();
        let (metrics, confusion) = if !self.any_truth {
            (None, None)
        } else {
            let feat_dim = rt.meta.model.feat_dim();
            let records: Vec<metrics::SequenceRecords> =
                self.kept.values().map(|r| r.records(feat_dim)).collect();
            let report = self.evaluator.finish(&records)?;
            drop(records);
            // Confusion: truth classes that occur × model classes, pseudo-classes and, with
            // `m: auto`, the novel frames of no pseudo-class.
            let mut cols = rt.class_names.clone();
            cols.extend((0..m).map(|j| format!("novel-{j}")));
            if ungrouped {
                cols.push("novel".into());
            }
            let mut counts = vec![vec![0u64; cols.len()]; layout.num_classes()];
            for (&(truth, p), &n) in &self.confusion {
                let col = match p {
                    Predicted::Ungrouped => k + m,
                    Predicted::Pseudo(j) => k + j.min(m.saturating_sub(1)),
                    Predicted::Model(c) => c.min(k.saturating_sub(1)),
                };
                if let Some(row) = counts.get_mut(truth) {
                    row[col] += n;
                }
            }
            let present: Vec<usize> = (0..layout.num_classes())
                .filter(|&c| counts[c].iter().any(|&n| n > 0))
                .collect();
            let confusion = Confusion {
                rows: present
                    .iter()
                    .map(|&c| layout.class_names[c].clone())
                    .collect(),
                cols,
                counts: present.iter().map(|&c| counts[c].clone()).collect(),
            };
            (Some(report), Some(confusion))
        };
        let totals = Totals::of(&self.sequences);
        let id_recall_by_task = IdRecallByTask::of(&self.sequences);
        let report = EvalReport {
            tool: concat!("owas ", env!("CARGO_PKG_VERSION")).to_string(),
            model: ModelInfo {
                path: rt.model_path.display().to_string(),
                layout: layout.name.clone(),
                classes: rt.class_names.clone(),
                novel_classes: rt
                    .classes
                    .novel
                    .iter()
                    .map(|&c| layout.class_names[c].clone())
                    .collect(),
                detector: rt.detector.clone(),
                calibration_recall: rt.meta.calibration_recall,
            },
            pipeline: rt.config.pipeline.clone(),
            cluster: rt.cluster.clone(),
            eval: self.eval,
            sequences: self.sequences,
            totals,
            metrics,
            confusion,
            protocol: rt.config.protocol,
            protocols: Vec::new(),
            id_recall_by_task,
        };
        let figures = match (self.scores, &report.confusion) {
            (Some(scores), Some(conf)) => {
                let kept: Vec<&SequenceResult> = self.kept.values().collect();
                let groups = std::iter::once("ID (known classes)".to_string())
                    .chain(
                        rt.classes
                            .novel
                            .iter()
                            .map(|&c| format!("novel: {}", layout.class_names[c])),
                    )
                    .zip(scores)
                    .enumerate()
                    .filter(|(g, (_, r))| *g == 0 || !r.values.is_empty())
                    .map(|(_, (name, r))| {
                        let name = if r.seen > r.values.len() as u64 {
                            format!("{name}, a sample of {} of {}", r.values.len(), r.seen)
                        } else {
                            name
                        };
                        (name, r.values)
                    })
                    .collect();
                let timelines = self
                    .timelines
                    .into_iter()
                    .map(|t| {
                        let nc = layout.num_classes();
                        let runs = t
                            .pred
                            .into_iter()
                            .map(|(p, n)| {
                                let l = match p {
                                    Predicted::Ungrouped => Some(nc + m.max(1)),
                                    Predicted::Pseudo(j) => Some(nc + j.min(m.max(1) - 1)),
                                    Predicted::Model(c) => rt.classes.known.get(c).copied(),
                                };
                                (l, n)
                            })
                            .collect();
                        let pred = Lane {
                            name: "prediction".into(),
                            runs,
                        };
                        (t.name, t.truth, pred)
                    })
                    .collect();
                figures(rt, conf, groups, &kept, timelines, m, max_tsne_points)
            }
            _ => Vec::new(),
        };
        Ok((report, figures))
    }
}

/// Writes `report.json` (pretty, trailing newline).
pub fn write_json(path: &Path, report: &EvalReport) -> Result<()> {
    let mut s = serde_json::to_string_pretty(report)
        .map_err(|e| Error::Other(format!("serialising the report: {e}")))?;
    s.push('\n');
    crate::fsutil::write_atomic(path, s)
}

/// Reads a `report.json` back.
pub fn read_json(path: &Path) -> Result<EvalReport> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Input(format!("{}: {e}", path.display())))
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |v| format!("{v:.2}"))
}

/// Non-zero fields of a set of counts, `name: n`, in declaration order.
pub fn nonzero_counts(c: &RejectCounts) -> Vec<(String, u64)> {
    let v = serde_json::to_value(c).unwrap_or_default();
    // serde_json keeps declaration order only with its preserve_order feature; sort by the
    // order of a fixed list instead would duplicate the struct, so names are sorted here.
    let mut out: Vec<(String, u64)> = v
        .as_object()
        .map(|m| {
            m.iter()
                .filter_map(|(k, v)| v.as_u64().filter(|&n| n > 0).map(|n| (k.clone(), n)))
                .collect()
        })
        .unwrap_or_default();
    out.sort();
    out
}

/// The input problems of a set of counts (everything except the plain in/out counters).
fn problems(c: &RejectCounts) -> Vec<(String, u64)> {
    const PLAIN: [&str; 4] = ["skeletons_in", "objects_in", "frames_out", "objects_paired"];
    nonzero_counts(c)
        .into_iter()
        .filter(|(k, _)| !PLAIN.contains(&k.as_str()))
        .collect()
}

/// `report.md`: the Table I row, every metric, the sequences, input problems and the plots.
pub fn markdown(report: &EvalReport, plots: &[String]) -> String {
    let mut s = String::new();
    let m = &report.model;
    let _ = writeln!(s, "# owas evaluation report\n");
    let _ = writeln!(
        s,
        "- model: `{}` (layout `{}`, {} known classes; novel: {})",
        m.path,
        m.layout,
        m.classes.len(),
        if m.novel_classes.is_empty() {
            "none".to_string()
        } else {
            m.novel_classes.join(", ")
        }
    );
    let _ = writeln!(
        s,
        "- novelty: `{:?}` score, novel iff score > {}",
        m.detector.kind, m.detector.threshold
    );
    let p = &report.pipeline;
    if report.protocol == Protocol::Offline {
        let _ = writeln!(
            s,
            "- protocol: offline (each sequence through the model at once); online clusterer M = {}",
            report.cluster.m
        );
    } else {
        let _ = writeln!(
            s,
            "- protocol: online; pipeline: window {}, hop {}, lookahead {}, start {:?}, fusion \
             {:?}, smoothing {}/{}/{} (novel enter/exit, min frames); online clusterer M = {}",
            p.window,
            p.hop,
            p.lookahead,
            p.start,
            p.fusion,
            p.smoothing.novel_enter,
            p.smoothing.novel_exit,
            p.smoothing.min_frames,
            report.cluster.m
        );
    }
    let t = &report.totals;
    let _ = writeln!(
        s,
        "- {} sequences, {} frames ({} labelled, {} flagged novel), {} segments",
        t.bags, t.frames, t.labelled_frames, t.flagged_frames, t.segments
    );
    let _ = writeln!(s, "- bags: {}\n", t.bag_counts());
    match &report.metrics {
        Some(r) => {
            let _ = writeln!(s, "## Table I row (paper's metrics)\n");
            let cols: Vec<&str> = TABLE_HEADER.split(" | ").collect();
            let own = [report.protocol_metrics()];
            let rows = if report.protocols.is_empty() {
                &own[..]
            } else {
                &report.protocols[..]
            };
            let _ = writeln!(
                s,
                "| protocol | {} | ACC_OOD e2e | h e2e |",
                cols.join(" | ")
            );
            let _ = writeln!(s, "|{}", " --- |".repeat(cols.len() + 3));
            for pm in rows {
                if let Some(m) = &pm.metrics {
                    let _ = writeln!(
                        s,
                        "| {} | {} | {} | {} |",
                        pm.protocol.name(),
                        m.table_row(),
                        fmt_opt(m.acc_ood_e2e),
                        fmt_opt(m.h_score_e2e)
                    );
                }
            }
            s.push('\n');
            if let Some(target) = report.model.calibration_recall {
                let _ = writeln!(
                    s,
                    "ID recall (known frames kept known): target {:.2} (the threshold calibrated on \
                     the validation bags; `owas info` names the pipeline it was measured under), \
                     reached {}.\n",
                    100.0 * target,
                    fmt_opt(r.id_recall)
                );
            }
            if let Some(by) = &report.id_recall_by_task {
                let _ = writeln!(
                    s,
                    "ID recall by task (the bags' `task`): {} on the {} task(s) of known actions \
                     only ({} known frames: the regime of the calibration), {} on the {} task(s) \
                     with a novel action ({} known frames, sharing the scene with it){}.\n",
                    fmt_opt(by.known_only.id_recall),
                    by.known_only.tasks.len(),
                    by.known_only.known_frames,
                    fmt_opt(by.with_novel.id_recall),
                    by.with_novel.tasks.len(),
                    by.with_novel.known_frames,
                    if by.without_task > 0 {
                        format!("; {} sequence(s) name no task", by.without_task)
                    } else {
                        String::new()
                    }
                );
            }
            let _ = writeln!(s, "## All metrics ({} protocol)\n", report.protocol.name());
            let _ = writeln!(s, "| metric | value |\n| --- | --- |");
            let mut rows: Vec<(&str, String)> = vec![
                ("ACC_close (known frames, arg-max)", fmt_opt(r.acc_close)),
                ("ACC_open", fmt_opt(r.acc_open)),
                ("F1@10", fmt_opt(Some(r.f1_10))),
                ("F1@25", fmt_opt(Some(r.f1_25))),
                ("F1@50", fmt_opt(Some(r.f1_50))),
                ("edit score", fmt_opt(Some(r.edit))),
                ("ID recall (known kept known)", fmt_opt(r.id_recall)),
                ("novel recall (novel flagged)", fmt_opt(r.novel_recall)),
                ("AUROC", fmt_opt(r.auroc)),
                ("ACC_OOD oracle (K-means M)", fmt_opt(r.acc_ood)),
            ];
            if r.acc_ood_raw.is_some() {
                rows.push((
                    "ACC_OOD oracle, K-means on raw features",
                    fmt_opt(r.acc_ood_raw),
                ));
            }
            rows.extend([
                ("ACC_OOD end-to-end", fmt_opt(r.acc_ood_e2e)),
                ("ACC_OOD online pseudo-classes", fmt_opt(r.acc_ood_online)),
                ("h-score (oracle)", fmt_opt(r.h_score)),
                ("h-score (end-to-end)", fmt_opt(r.h_score_e2e)),
                ("K-means clusters M", r.clusters.to_string()),
                (
                    "K-means feature space",
                    match r.kmeans_space {
                        metrics::KmeansSpace::Whitened => {
                            "whitened (the model's feature statistics)".to_string()
                        }
                        metrics::KmeansSpace::Raw => "raw features".to_string(),
                    },
                ),
                ("labelled frames", r.frames.to_string()),
                (
                    "known / novel / other frames",
                    format!(
                        "{} / {} / {}",
                        r.known_frames, r.novel_frames, r.other_frames
                    ),
                ),
                ("flagged frames", r.flagged_frames.to_string()),
            ]);
            for (k, v) in rows {
                let _ = writeln!(s, "| {k} | {v} |");
            }
            s.push('\n');
            if r.feature_sequences < r.sequences {
                let _ = writeln!(
                    s,
                    "The ACC_OOD variants, their h-scores and the estimate of M cover the {} of \
                     {} sequences whose features the feature budget kept (a sample of whole \
                     sequences; `owas eval --feature-frames`).\n",
                    r.feature_sequences, r.sequences
                );
            }
            if let Some(bits) = r.auroc_rounded_to_bits {
                let _ = writeln!(
                    s,
                    "The AUROC counts the novelty scores rounded to {bits} mantissa bits (there \
                     were too many distinct scores for exact counts in bounded memory); scores \
                     that round together count as ties.\n"
                );
            }
            m_section(&mut s, r, &report.model.layout);
        }
        None => {
            let _ = writeln!(
                s,
                "No ground truth (`/owas/labels`) in the input: no metrics.\n"
            );
        }
    }
    let _ = writeln!(s, "## Sequences\n");
    let _ = writeln!(
        s,
        "| sequence | bag | split | frames | labelled | flagged | segments | ACC_open | rejected skeletons | undecodable |"
    );
    let _ = writeln!(s, "|{}", " --- |".repeat(10));
    for q in &report.sequences {
        let name = if q.cut_short {
            format!("{} (cut short)", q.name)
        } else {
            q.name.clone()
        };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            name,
            q.bag_status.status.as_str(),
            q.split.as_deref().unwrap_or("-"),
            q.frames,
            q.labelled_frames,
            q.flagged_frames,
            q.segments,
            fmt_opt(q.acc_open),
            q.rejects.skeletons_rejected(),
            q.undecodable_messages
        );
    }
    s.push('\n');
    let damaged: Vec<&SequenceSummary> = report
        .sequences
        .iter()
        .filter(|q| q.bag_status.status != BagStatus::Ok)
        .collect();
    if !damaged.is_empty() {
        let _ = writeln!(s, "## Damaged bags\n");
        for q in damaged {
            let _ = writeln!(s, "- `{}`: {}", q.bag, q.bag_status.describe());
            for d in q.bag_status.damage.iter().skip(1) {
                let _ = writeln!(s, "  - also at {d}");
            }
        }
        s.push('\n');
    }
    let _ = writeln!(s, "## Input problems\n");
    let probs = problems(&t.rejects);
    if probs.is_empty() && t.undecodable_messages == 0 {
        let _ = writeln!(s, "None.\n");
    } else {
        for (k, n) in probs {
            let _ = writeln!(s, "- {k}: {n}");
        }
        if t.undecodable_messages > 0 {
            let _ = writeln!(s, "- undecodable_messages: {}", t.undecodable_messages);
        }
        s.push('\n');
    }
    if !plots.is_empty() {
        let _ = writeln!(s, "## Plots\n");
        for p in plots {
            let _ = writeln!(s, "![{p}]({p})");
        }
    }
    s
}

/// "How many novel classes": the estimates of M beside the true one, and the online account.
fn m_section(s: &mut String, r: &Report, layout: &str) {
    if r.m_oracle.is_none() && r.m_e2e.is_none() && r.m_online.is_none() {
        return;
    }
    let layout = Layout::by_name(layout).ok();
    let fps = layout.as_ref().map_or(15.0, |l| l.fps);
    let name_of = |c: usize| {
        layout
            .as_ref()
            .and_then(|l| l.class_names.get(c).cloned())
            .unwrap_or_else(|| c.to_string())
    };
    let _ = writeln!(
        s,
        "## How many novel classes
"
    );
    let _ = writeln!(
        s,
        "| estimate | true M | M̂ | confidence | ACC_OOD at true M | ACC_OOD at M̂ |\n| --- | --- | --- | --- | --- | --- |"
    );
    for (name, m, at_true) in [
        ("oracle (novel truth)", &r.m_oracle, r.acc_ood),
        ("end-to-end (flagged)", &r.m_e2e, r.acc_ood_e2e),
    ] {
        if let Some(m) = m {
            let _ = writeln!(
                s,
                "| {name} | {} | {} | {:.0} % | {} | {} |",
                m.m_true,
                m.m_hat,
                100.0 * m.confidence,
                fmt_opt(at_true),
                fmt_opt(m.acc_ood_at_m_hat)
            );
        }
    }
    s.push('\n');
    let _ = writeln!(
        s,
        "M̂: Ward clustering of whitened segment means, cut where the frames the model kept \
         known come out as the classes it published; confidence = share of cut heights within \
         a factor 2 that give the same M̂.\n"
    );
    if let Some(o) = &r.m_online {
        let _ = writeln!(
            s,
            "Online pseudo-classes: {} published for {} novel classes; {} found their own, {} \
             spurious ({} on known actions). Online ACC_OOD {}.\n",
            o.published,
            o.m_true,
            o.found,
            o.spurious,
            o.on_known,
            fmt_opt(r.acc_ood_online)
        );
        let _ = writeln!(
            s,
            "| novel class | time to its own pseudo-class |\n| --- | --- |"
        );
        for (c, t) in &o.frames_to_open {
            let t = t.map_or("never".to_string(), |f| {
                format!("{:.1} s ({f} frames)", f as f64 / fps.max(1e-9))
            });
            let _ = writeln!(s, "| {} | {t} |", name_of(*c));
        }
        s.push('\n');
    }
}

/// The short stdout summary: frames, segments, rejects and the headline metrics.
pub fn summary(report: &EvalReport) -> String {
    let mut s = String::new();
    let t = &report.totals;
    let _ = writeln!(
        s,
        "replayed {} bag(s) ({}): {} frames ({} labelled, {} flagged novel), {} segments, {} action messages",
        t.bags,
        t.bag_counts(),
        t.frames,
        t.labelled_frames,
        t.flagged_frames,
        t.segments,
        t.action_messages
    );
    let r = &t.rejects;
    let probs = problems(r);
    if probs.is_empty() && t.undecodable_messages == 0 {
        let _ = writeln!(
            s,
            "input: {} skeletons, {} objects messages, nothing rejected",
            r.skeletons_in, r.objects_in
        );
    } else {
        let _ = writeln!(
            s,
            "input: {} skeletons ({} rejected), {} objects messages ({} rejected), {} undecodable messages",
            r.skeletons_in,
            r.skeletons_rejected(),
            r.objects_in,
            r.objects_rejected(),
            t.undecodable_messages
        );
        let list: Vec<String> = probs.iter().map(|(k, n)| format!("{k} {n}")).collect();
        let _ = writeln!(s, "  {}", list.join(", "));
    }
    if let Some(m) = &report.metrics {
        let _ = writeln!(s, "{TABLE_HEADER}");
        let _ = writeln!(s, "{}", m.table_row());
        let _ = writeln!(
            s,
            "edit {:.2}, ID recall {}, novel recall {}, ACC_OOD e2e {}, online {}",
            m.edit,
            fmt_opt(m.id_recall),
            fmt_opt(m.novel_recall),
            fmt_opt(m.acc_ood_e2e),
            fmt_opt(m.acc_ood_online)
        );
    }
    s
}

/// The verdict on damaged bags that a command says last: `None` when every bag was read in
/// full, or when `allow_damaged` and every damaged bag was salvaged (none unreadable);
/// otherwise the message to fail with.
pub fn damage_verdict(report: &EvalReport, allow_damaged: bool) -> Option<String> {
    let t = &report.totals;
    let damaged = t.bags_salvaged + t.bags_unreadable;
    if damaged == 0 || (allow_damaged && t.bags_unreadable == 0) {
        return None;
    }
    let names: Vec<&str> = report
        .sequences
        .iter()
        .filter(|q| q.bag_status.status != BagStatus::Ok)
        .map(|q| q.bag.as_str())
        .collect();
    let hint = if t.bags_unreadable == 0 {
        "; --allow-damaged accepts a salvage"
    } else {
        ""
    };
    Some(format!(
        "{damaged} of {} bags damaged ({}): {}; outputs of every bag were written{hint}",
        t.bags,
        t.bag_counts(),
        names.join(", ")
    ))
}

#[derive(Serialize)]
struct CsvRow<'a> {
    sequence: &'a str,
    frame: u64,
    stamp_ns: i64,
    truth: i64,
    truth_name: &'a str,
    prediction: i32,
    prediction_name: String,
    closed_set: usize,
    novel: u8,
    score: f32,
    known_confidence: f32,
    pseudo_class: i32,
}

/// Column names of `frames.csv`, in order.
pub const FRAMES_CSV_COLUMNS: [&str; 12] = [
    "sequence",
    "frame",
    "stamp_ns",
    "truth",
    "truth_name",
    "prediction",
    "prediction_name",
    "closed_set",
    "novel",
    "score",
    "known_confidence",
    "pseudo_class",
];

/// `frames.csv`, written one sequence at a time (the file appears when finished): one row per
/// decided frame: sequence, frame (0-based within the sequence), stamp in ns, truth (layout
/// class id, −1 = none) and its name, the published prediction (label id: model class, or
/// `C_known + pseudo_class` when novel) and its name, the closed-set arg-max model class, the
/// novel flag (0/1), the novelty score, the known-class confidence and the pseudo-class (−1
/// when known). Floats are written in their shortest exact form.
pub struct FramesCsv<'a> {
    rt: &'a Runtime,
    path: PathBuf,
    writer: csv::Writer<std::io::BufWriter<std::fs::File>>,
    file: crate::fsutil::AtomicFile,
}

impl<'a> FramesCsv<'a> {
    /// Starts the export at `path` (a temporary file beside it until finished).
    pub fn create(path: &Path, rt: &'a Runtime) -> Result<Self> {
        let file = crate::fsutil::AtomicFile::create(path)?;
        let handle = file.try_clone_file()?;
        Ok(FramesCsv {
            rt,
            path: path.to_path_buf(),
            writer: csv::Writer::from_writer(std::io::BufWriter::new(handle)),
            file,
        })
    }

    /// Appends one row per decided frame of `r`.
    pub fn write(&mut self, r: &SequenceResult) -> Result<()> {
        let (rt, path) = (self.rt, &self.path);
        let e = |x: csv::Error| Error::Other(format!("writing {}: {x}", path.display()));
        for f in &r.frames {
            let truth_name = if f.truth >= 0 {
                rt.layout
                    .class_names
                    .get(f.truth as usize)
                    .map_or("", String::as_str)
            } else {
                ""
            };
            let prediction_name = if f.novel {
                format!("novel-{}", f.pseudo_class)
            } else {
                rt.class_names
                    .get(f.label_id.max(0) as usize)
                    .cloned()
                    .unwrap_or_default()
            };
            self.writer
                .serialize(CsvRow {
                    sequence: &r.name,
                    frame: f.frame,
                    stamp_ns: f.stamp_ns,
                    truth: f.truth,
                    truth_name,
                    prediction: f.label_id,
                    prediction_name,
                    closed_set: f.closed_set,
                    novel: u8::from(f.novel),
                    score: f.score,
                    known_confidence: f.known_confidence,
                    pseudo_class: f.pseudo_class,
                })
                .map_err(e)?;
        }
        Ok(())
    }

    /// Flushes the rows and puts the file at its path.
    pub fn finish(self) -> Result<()> {
        let FramesCsv {
            path,
            mut writer,
            file,
            ..
        } = self;
        writer.flush().map_err(|x| Error::io(&path, x))?;
        drop(writer);
        file.commit().map(drop)
    }
}

/// The feature vector of every labelled frame (what the ACC_OOD variants cluster) as
/// safetensors, for analysis in numpy or PyTorch, gathered one sequence at a time (it holds the
/// features and their columns, not the sequences' frames): `feat` `[n, feat_dim]` f32, and per
/// row `sequence` (index into the `sequences` metadata list), `frame`, `truth` (layout class
/// id), `novel` (0/1), `novelty` (score) and `pseudo_class` (−1 when known), all i64 except
/// `novelty` (f32). The metadata also names the layout's classes (`classes`) and which of them
/// the model knows (`known`) and treats as novel (`novel_classes`).
pub struct FeaturesExport<'a> {
    rt: &'a Runtime,
    names: Vec<String>,
    feat: Vec<f32>,
    seq: Vec<i64>,
    frame: Vec<i64>,
    truth: Vec<i64>,
    novel: Vec<i64>,
    novelty: Vec<f32>,
    pseudo: Vec<i64>,
}

impl<'a> FeaturesExport<'a> {
    /// An export of no sequence yet.
    pub fn new(rt: &'a Runtime) -> Self {
        FeaturesExport {
            rt,
            names: Vec::new(),
            feat: Vec::new(),
            seq: Vec::new(),
            frame: Vec::new(),
            truth: Vec::new(),
            novel: Vec::new(),
            novelty: Vec::new(),
            pseudo: Vec::new(),
        }
    }

    /// Adds the labelled frames of the next sequence; errors when their features were not
    /// kept.
    pub fn add(&mut self, r: &SequenceResult) -> Result<()> {
        let dim = self.rt.meta.model.feat_dim();
        let i = self.names.len();
        let labelled: Vec<&crate::replay::FrameRow> =
            r.frames.iter().filter(|f| f.truth >= 0).collect();
        if r.features.len() != labelled.len() * dim {
            return Err(Error::Other(format!(
                "sequence `{}`: {} feature values for {} labelled frames of {dim} channels (replay \
                 without kept features?)",
                r.name,
                r.features.len(),
                labelled.len()
            )));
        }
        self.names.push(r.name.clone());
        self.feat.extend_from_slice(&r.features);
        for f in labelled {
            self.seq.push(i as i64);
            self.frame.push(f.frame as i64);
            self.truth.push(f.truth);
            self.novel.push(i64::from(f.novel));
            self.novelty.push(f.score);
            self.pseudo.push(i64::from(f.pseudo_class));
        }
        Ok(())
    }

    /// Writes the safetensors file.
    pub fn write(self, path: &Path) -> Result<()> {
        use candle_core::{Device, Tensor};
        let rt = self.rt;
        let dim = rt.meta.model.feat_dim();
        let n = self.seq.len();
        let dev = &Device::Cpu;
        let t = |v: Vec<i64>| Tensor::from_vec(v, n, dev);
        let tensors = [
            ("feat", Tensor::from_vec(self.feat, (n, dim), dev)?),
            ("sequence", t(self.seq)?),
            ("frame", t(self.frame)?),
            ("truth", t(self.truth)?),
            ("novel", t(self.novel)?),
            ("novelty", Tensor::from_vec(self.novelty, n, dev)?),
            ("pseudo_class", t(self.pseudo)?),
        ];
        fn json<T: Serialize + ?Sized>(v: &T) -> String {
            serde_json::to_string(v).unwrap_or_default()
        }
        let novel: Vec<&str> = rt
            .classes
            .novel
            .iter()
            .map(|&c| rt.layout.class_names[c].as_str())
            .collect();
        let md = std::collections::HashMap::from([
            ("format".to_string(), "owas-features/1".to_string()),
            ("sequences".to_string(), json(&self.names)),
            ("classes".to_string(), json(&rt.layout.class_names)),
            ("known".to_string(), json(&rt.class_names)),
            ("novel_classes".to_string(), json(&novel)),
        ]);
        let bytes = safetensors::serialize(tensors.iter().map(|(k, v)| (*k, v)), Some(md))
            .map_err(|e| Error::Other(format!("serialising {}: {e}", path.display())))?;
        crate::fsutil::write_atomic(path, &bytes)
    }
}

/// A file-name-safe version of a sequence name.
fn file_stem(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() {
        "sequence".into()
    } else {
        s
    }
}

/// Labelled frames with features, stratified by truth class: at most `max_points` in all,
/// evenly spaced within each class. Returns `(truth, feature)` pairs.
fn tsne_sample<'a>(
    results: &[&'a SequenceResult],
    feat_dim: usize,
    max_points: usize,
) -> Vec<(usize, &'a [f32])> {
    let mut by_class: std::collections::BTreeMap<usize, Vec<&'a [f32]>> = Default::default();
    for r in results {
        let mut feats = r.features.chunks(feat_dim.max(1));
        for f in r.frames.iter().filter(|f| f.truth >= 0) {
            if r.features.is_empty() {
                break;
            }
            if let Some(v) = feats.next() {
                by_class.entry(f.truth as usize).or_default().push(v);
            }
        }
    }
    let groups = by_class.len().max(1);
    let mut quota = max_points / groups;
    // Hand what small classes leave unused to the larger ones.
    let small: usize = by_class
        .values()
        .filter(|v| v.len() < quota)
        .map(|v| quota - v.len())
        .sum();
    let large = by_class
        .values()
        .filter(|v| v.len() >= quota)
        .count()
        .max(1);
    quota += small / large;
    let mut out = Vec::new();
    for (c, v) in by_class {
        let take = v.len().min(quota);
        for i in 0..take {
            out.push((c, v[i * v.len() / take]));
        }
    }
    out
}

/// 2-D Barnes–Hut t-SNE (`bhtsne`) of the points, seeded so the picture is reproducible up to
/// floating-point summation order. `None` when there are too few points.
fn tsne(points: &[&[f32]]) -> Option<Vec<(f64, f64)>> {
    let n = points.len();
    if n < 40 {
        return None;
    }
    let perplexity = 30f32.min(((n - 1) / 3) as f32 - 1.0);
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let normal = Normal::new(0.0f32, 1e-4).ok()?;
    let init: Vec<f32> = (0..2 * n).map(|_| normal.sample(&mut rng)).collect();
    let run = || {
        let mut t = bhtsne::tSNE::<f32, &[f32], 2>::new(points);
        t.perplexity(perplexity)
            .epochs(500)
            .initial_embedding(init)
            .barnes_hut(0.5, |a, b| {
                a.iter()
                    .zip(b.iter())
                    .map(|(x, y)| (x - y) * (x - y))
                    .sum::<f32>()
                    .sqrt()
            });
        t.embedding()
    };
    // bhtsne asserts on parameters it dislikes; a plot is not worth aborting the report.
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)) {
        Ok(y) => Some(y.chunks(2).map(|p| (p[0] as f64, p[1] as f64)).collect()),
        Err(_) => {
            tracing::warn!("t-SNE failed; no feature plot");
            None
        }
    }
}

/// The figures of a report with ground truth: `plots/confusion.png`, `plots/novelty.png`
/// (score `groups`: ID, then each novel class), `plots/tsne.png` (when the `kept` sequences
/// have enough frames with features) and `plots/timeline/<sequence>.png` (truth and
/// prediction lanes, `m` pseudo-class columns), paths relative to the report's folder.
fn figures(
    rt: &Runtime,
    conf: &Confusion,
    groups: Vec<(String, Vec<f32>)>,
    kept: &[&SequenceResult],
    timelines: Vec<(String, Lane, Lane)>,
    m: usize,
    max_tsne_points: usize,
) -> Vec<Figure> {
    let layout = &rt.layout;
    let mut out = Vec::new();
    let mut figure = |path: String, plot: Plot| {
        out.push(Figure {
            path: Path::new("plots").join(path),
            plot,
        })
    };

    figure(
        "confusion.png".into(),
        Plot::Confusion {
            title: "Confusion (frames)".into(),
            rows: conf.rows.clone(),
            cols: conf.cols.clone(),
            counts: conf.counts.clone(),
        },
    );

    // Novelty score distributions: ID frames against each novel class.
    figure(
        "novelty.png".into(),
        Plot::Histograms {
            title: format!("Novelty score ({:?})", rt.detector.kind),
            x_label: "novelty score".into(),
            groups,
            marker: Some(("threshold".to_string(), rt.detector.threshold as f64)),
            bins: 40,
        },
    );

    // t-SNE of the decoder features, coloured by truth class.
    let feat_dim = rt.meta.model.feat_dim();
    let sample = tsne_sample(kept, feat_dim, max_tsne_points);
    let pts: Vec<&[f32]> = sample.iter().map(|s| s.1).collect();
    if let Some(y) = tsne(&pts) {
        // The sample comes grouped by class, so each class is one run.
        let mut groups: Vec<ScatterGroup> = Vec::new();
        let mut last = None;
        for (&(c, _), p) in sample.iter().zip(y) {
            if last != Some(c) {
                last = Some(c);
                let novel = rt.classes.novel.contains(&c);
                groups.push(ScatterGroup {
                    name: if novel {
                        format!("novel ({})", layout.class_names[c])
                    } else {
                        layout.class_names[c].clone()
                    },
                    colour: Swatch::Class(c),
                    highlight: novel,
                    points: Vec::new(),
                });
            }
            if let Some(g) = groups.last_mut() {
                g.points.push(p);
            }
        }
        figure(
            "tsne.png".into(),
            Plot::Scatter {
                title: format!("t-SNE of frame features ({} frames)", pts.len()),
                groups,
            },
        );
    }

    // Timelines: truth above prediction; predictions in the truth's colours (novel frames by
    // pseudo-class in shades of grey).
    let nc = layout.num_classes();
    let mut names = layout.class_names.clone();
    let mut colours: Vec<Swatch> = (0..nc).map(Swatch::Class).collect();
    let m = m.max(1);
    for j in 0..m {
        names.push(format!("novel-{j}"));
        colours.push(Swatch::Grey((40 + (j * 160) / m) as u8));
    }
    // Novel frames of no pseudo-class (`m: auto`).
    names.push("novel".into());
    colours.push(Swatch::Grey(220));
    let mut used_stems = std::collections::BTreeSet::new();
    for (name, truth, pred) in timelines {
        let mut stem = file_stem(&name);
        while !used_stems.insert(stem.clone()) {
            stem.push('_');
        }
        figure(
            format!("timeline/{stem}.png"),
            Plot::Timeline {
                title: name,
                lanes: vec![truth, pred],
                names: names.clone(),
                colours: colours.clone(),
            },
        );
    }
    out
}

/// Writes `report.json` and `report.md` into `dir`; returns the report and, with ground
/// truth, its figures, which `report.md` lists: the caller draws them at their paths under
/// `dir` (the `owas` binary does).
pub fn write_all(
    dir: &Path,
    rt: &Runtime,
    results: &[SequenceResult],
    max_tsne_points: usize,
    others: &[ProtocolMetrics],
) -> Result<(EvalReport, Vec<Figure>)> {
    let mut b = ReportBuilder::new(rt, None, true);
    for r in results {
        b.add(r.clone())?;
    }
    write_built(dir, b, max_tsne_points, others)
}

/// Finishes `builder` and writes its `report.json` and `report.md` into `dir` (figures as in
/// [`write_all`], none unless the builder collected them).
pub fn write_built(
    dir: &Path,
    builder: ReportBuilder<'_>,
    max_tsne_points: usize,
    others: &[ProtocolMetrics],
) -> Result<(EvalReport, Vec<Figure>)> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let (report, figures) = builder.finish(max_tsne_points)?;
    let report = report.with_protocols(others);
    write_json(&dir.join("report.json"), &report)?;
    let plots: Vec<String> = figures
        .iter()
        .map(|f| f.path.display().to_string())
        .collect();
    let md: PathBuf = dir.join("report.md");
    crate::fsutil::write_atomic(&md, markdown(&report, &plots))?;
    Ok((report, figures))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seq(task: Option<&str>, known: usize, flagged: usize, novel: usize) -> SequenceSummary {
        SequenceSummary {
            name: format!("{task:?}"),
            bag: String::new(),
            output_bag: None,
            split: None,
            frames: known + novel,
            labelled_frames: known + novel,
            flagged_frames: flagged,
            segments: 0,
            action_messages: 0,
            acc_open: None,
            rejects: RejectCounts::default(),
            undecodable_messages: 0,
            other_messages: 0,
            out_of_order_messages: 0,
            bag_status: BagHealth::default(),
            cut_short: false,
            task: task.map(str::to_string),
            known_frames: known,
            known_flagged: flagged,
            novel_frames: novel,
        }
    }

    #[test]
    fn id_recall_groups_every_sequence_of_a_task_with_a_novel_action() {
        let seqs = [
            seq(Some("cooking"), 100, 5, 0),
            seq(Some("cooking"), 100, 3, 0),
            // The hand that does the novel action, and the other hand of the same task,
            // which holds none itself but shares the scene.
            seq(Some("screwing"), 50, 20, 30),
            seq(Some("screwing"), 100, 40, 0),
            seq(None, 80, 0, 0),
            // Unlabelled: in no group.
            seq(Some("wiping"), 0, 0, 0),
        ];
        let by = IdRecallByTask::of(&seqs).expect("tasks are named");
        assert_eq!(by.known_only.tasks, ["cooking"]);
        assert_eq!(by.known_only.known_frames, 200);
        assert!((by.known_only.id_recall.unwrap() - 96.0).abs() < 1e-9);
        assert_eq!(by.with_novel.tasks, ["screwing"]);
        assert_eq!(by.with_novel.known_frames, 150);
        assert!((by.with_novel.id_recall.unwrap() - 60.0).abs() < 1e-9);
        assert_eq!(by.without_task, 1);
        assert_eq!(IdRecallByTask::of(&[seq(None, 10, 1, 0)]), None);
    }
}
