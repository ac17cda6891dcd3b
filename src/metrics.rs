//! Evaluation metrics of the paper's protocol (EPGCN-SPEC §6): ACC_close, ACC_open,
//! segmental F1@{10, 25, 50} and edit score (MS-TCN), AUROC, ACC_OOD (oracle and end-to-end),
//! and the h-score.
//!
//! Conventions, chosen to match `shared/reference/metrics.py` with its default options:
//! * every metric except the h-score is a percentage;
//! * frames whose ground truth is [`IGNORE`] (−1, unlabelled or padding) are dropped from both
//!   sequences before any metric;
//! * segments follow MS-TCN's `eval.py`, including its quirk that the last segment ends at
//!   `len − 1` instead of `len` ([`SegmentOptions::mstcn_quirk`], on by default), with no
//!   background class skipped by default ([`SegmentOptions::bg_class`] empty);
//! * F1 sums TP/FP/FN over all sequences before computing F1; the edit score is averaged over
//!   sequences.
//!
//! [`Evaluator`] is the entry point of the replay and `owas eval`: it takes per-sequence,
//! per-frame [`FrameRecord`]s one sequence at a time, with the [`ClassSets`], and returns a
//! serialisable [`Report`]; [`evaluate`] runs it over sequences in memory.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::layout::Layout;
use std::sync::Arc;

use crate::novelty::FeatureStats;
use crate::openworld::{
    estimate_m, hungarian_accuracy, hungarian_table, kmeans, segment_means, EstimateConfig,
    MEstimate,
};

/// Ground-truth label of frames that no metric sees.
pub const IGNORE: i64 = -1;
/// Open-set label of every frame that is (or is predicted) novel.
pub const UNKNOWN: i64 = -2;
/// IoU thresholds of the F1@k scores.
pub const F1_OVERLAPS: [f64; 3] = [0.10, 0.25, 0.50];

/// How label sequences are cut into segments.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SegmentOptions {
    /// Labels whose segments are skipped (MS-TCN's `bg_class`); empty by default.
    pub bg_class: Vec<i64>,
    /// End the last segment at `len − 1` as MS-TCN's code does (default `true`).
    pub mstcn_quirk: bool,
}

impl Default for SegmentOptions {
    fn default() -> Self {
        SegmentOptions {
            bg_class: Vec::new(),
            mstcn_quirk: true,
        }
    }
}

/// A maximal run of one label, `[start, end)` (but see [`SegmentOptions::mstcn_quirk`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Segment {
    /// The run's label.
    pub label: i64,
    /// First frame.
    pub start: usize,
    /// One past the last frame (the last segment: `len − 1` under the MS-TCN quirk).
    pub end: usize,
}

fn strip(pred: &[i64], gt: &[i64]) -> (Vec<i64>, Vec<i64>) {
    pred.iter()
        .zip(gt)
        .filter(|(_, &g)| g != IGNORE)
        .map(|(&p, &g)| (p, g))
        .unzip()
}

fn check_pairs<P: AsRef<[i64]>, G: AsRef<[i64]>>(preds: &[P], gts: &[G]) -> Result<()> {
    if preds.len() != gts.len() {
        return Err(Error::Input(format!(
            "{} predicted sequences for {} ground-truth sequences",
            preds.len(),
            gts.len()
        )));
    }
    for (i, (p, g)) in preds.iter().zip(gts).enumerate() {
        if p.as_ref().len() != g.as_ref().len() {
            return Err(Error::Input(format!(
                "sequence {i}: {} predictions for {} ground-truth frames",
                p.as_ref().len(),
                g.as_ref().len()
            )));
        }
    }
    Ok(())
}

/// Percentage of valid frames (truth ≠ −1) predicted right, over all sequences.
pub fn frame_accuracy<P: AsRef<[i64]>, G: AsRef<[i64]>>(preds: &[P], gts: &[G]) -> Result<f64> {
    check_pairs(preds, gts)?;
    let (mut right, mut total) = (0usize, 0usize);
    for (p, g) in preds.iter().zip(gts) {
        let (p, g) = strip(p.as_ref(), g.as_ref());
        right += p.iter().zip(&g).filter(|(a, b)| a == b).count();
        total += g.len();
    }
    Ok(100.0 * right as f64 / total.max(1) as f64)
}

/// Segments of a label sequence, as MS-TCN's `get_labels_start_end_time`.
pub fn segments(labels: &[i64], opts: &SegmentOptions) -> Vec<Segment> {
    let bg = |l: i64| opts.bg_class.contains(&l);
    let mut out = Vec::new();
    let Some(&first) = labels.first() else {
        return out;
    };
    let mut last = first;
    let mut start = 0usize;
    for (i, &lab) in labels.iter().enumerate() {
        if lab != last {
            if !bg(last) {
                out.push(Segment {
                    label: last,
                    start,
                    end: i,
                });
            }
            last = lab;
            start = i;
        }
    }
    if !bg(last) {
        let end = if opts.mstcn_quirk {
            labels.len() - 1
        } else {
            labels.len()
        };
        out.push(Segment {
            label: last,
            start,
            end,
        });
    }
    out
}

/// True positives, false positives and false negatives of one sequence at IoU threshold
/// `overlap` (MS-TCN's `f_score`).
///
/// Each predicted segment is compared with its best-IoU ground-truth segment (IoU counts only
/// for equal labels, first maximum wins); it is a TP if that IoU reaches `overlap` and the
/// segment is not yet hit. The IoU of two zero-length segments at the same frame (possible only
/// under the MS-TCN quirk) is NaN, which, as with numpy's `argmax`, wins the search and then
/// fails the test: an FP.
pub fn f_score_counts(
    pred: &[i64],
    gt: &[i64],
    overlap: f64,
    opts: &SegmentOptions,
) -> (usize, usize, usize) {
    let ps = segments(pred, opts);
    let ys = segments(gt, opts);
    let mut hits = vec![false; ys.len()];
    let (mut tp, mut fp) = (0usize, 0usize);
    for p in &ps {
        if ys.is_empty() {
            fp += 1;
            continue;
        }
        let mut best_j = 0usize;
        let mut best = f64::NEG_INFINITY;
        for (j, y) in ys.iter().enumerate() {
            let inter = p.end.min(y.end) as f64 - p.start.max(y.start) as f64;
            let union = p.end.max(y.end) as f64 - p.start.min(y.start) as f64;
            let same = if p.label == y.label { 1.0 } else { 0.0 };
            let iou = (inter / union) * same;
            if iou.is_nan() {
                best_j = j;
                best = f64::NAN;
                break;
            }
            if iou > best {
                best = iou;
                best_j = j;
            }
        }
        if best >= overlap && !hits[best_j] {
            tp += 1;
            hits[best_j] = true;
        } else {
            fp += 1;
        }
    }
    let fn_ = hits.iter().filter(|h| !**h).count();
    (tp, fp, fn_)
}

/// Segmental F1 (percent) for each IoU threshold, TP/FP/FN summed over all sequences first.
pub fn f1_at_k<P: AsRef<[i64]>, G: AsRef<[i64]>>(
    preds: &[P],
    gts: &[G],
    overlaps: &[f64],
    opts: &SegmentOptions,
) -> Result<Vec<f64>> {
    check_pairs(preds, gts)?;
    let mut counts = vec![(0usize, 0usize, 0usize); overlaps.len()];
    for (p, g) in preds.iter().zip(gts) {
        let (p, g) = strip(p.as_ref(), g.as_ref());
        add_f_counts(&mut counts, &p, &g, overlaps, opts);
    }
    Ok(counts.iter().map(|&c| f1_of_counts(c)).collect())
}

/// Adds one (stripped) sequence's TP/FP/FN at each IoU threshold to `counts`.
fn add_f_counts(
    counts: &mut [(usize, usize, usize)],
    pred: &[i64],
    gt: &[i64],
    overlaps: &[f64],
    opts: &SegmentOptions,
) {
    for (c, &k) in counts.iter_mut().zip(overlaps) {
        let (tp, fp, fn_) = f_score_counts(pred, gt, k, opts);
        c.0 += tp;
        c.1 += fp;
        c.2 += fn_;
    }
}

/// F1 (percent) of summed TP/FP/FN; 0 when undefined.
fn f1_of_counts((tp, fp, fn_): (usize, usize, usize)) -> f64 {
    let prec = if tp + fp > 0 {
        tp as f64 / (tp + fp) as f64
    } else {
        0.0
    };
    let rec = if tp + fn_ > 0 {
        tp as f64 / (tp + fn_) as f64
    } else {
        0.0
    };
    if prec + rec > 0.0 {
        100.0 * 2.0 * prec * rec / (prec + rec)
    } else {
        0.0
    }
}

/// Levenshtein distance between two label sequences (unit costs).
pub fn levenshtein(a: &[i64], b: &[i64]) -> usize {
    // Two rows of the dynamic programme suffice.
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    let mut cur = vec![0usize; b.len() + 1];
    for (i, x) in a.iter().enumerate() {
        cur[0] = i + 1;
        for (j, y) in b.iter().enumerate() {
            let cost = usize::from(x != y);
            cur[j + 1] = (prev[j + 1] + 1).min(cur[j] + 1).min(prev[j] + cost);
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[b.len()]
}

/// Segmental edit score (percent), `(1 − Levenshtein / max(#segments)) · 100`, averaged over
/// sequences; a pair of sequences without segments scores 100.
pub fn edit_score<P: AsRef<[i64]>, G: AsRef<[i64]>>(
    preds: &[P],
    gts: &[G],
    opts: &SegmentOptions,
) -> Result<f64> {
    check_pairs(preds, gts)?;
    if preds.is_empty() {
        return Ok(0.0);
    }
    let mut sum = 0.0;
    for (p, g) in preds.iter().zip(gts) {
        let (p, g) = strip(p.as_ref(), g.as_ref());
        sum += edit_of(&p, &g, opts);
    }
    Ok(sum / preds.len() as f64)
}

/// Edit score (percent) of one stripped sequence pair; 100 without segments.
fn edit_of(pred: &[i64], gt: &[i64], opts: &SegmentOptions) -> f64 {
    let pl: Vec<i64> = segments(pred, opts).iter().map(|s| s.label).collect();
    let gl: Vec<i64> = segments(gt, opts).iter().map(|s| s.label).collect();
    let l = pl.len().max(gl.len());
    if l == 0 {
        100.0
    } else {
        100.0 * (1.0 - levenshtein(&pl, &gl) as f64 / l as f64)
    }
}

/// AUROC (percent) of detecting the positive frames (`is_positive`) by `score` (higher = more
/// positive), ties counted one half, which is exactly the trapezoid area of scikit-learn's
/// `roc_auc_score`. Errors when a class is missing or a score is NaN.
pub fn auroc(is_positive: &[bool], score: &[f32]) -> Result<f64> {
    if is_positive.len() != score.len() {
        return Err(Error::Input(format!(
            "{} labels for {} scores",
            is_positive.len(),
            score.len()
        )));
    }
    let mut counts = ScoreCounts::exact();
    for (&p, &s) in is_positive.iter().zip(score) {
        counts.add(p, s);
    }
    counts.auroc()
}

/// Frames per novelty-score value, positive (novel) and negative (known) apart: what the
/// AUROC needs, in memory that does not grow with the number of frames.
///
/// Counts are exact while the distinct values fit the cap; past it every value is rounded to
/// one significant bit less (neighbouring values merge, one bit at a time) until they fit
/// again. A value rounded with others is a tie, counted one half, so the AUROC stays within
/// the share of (positive, negative) pairs that share a rounded value.
#[derive(Clone, Debug)]
pub struct ScoreCounts {
    /// Order-preserving key of the rounded value → `[negatives, positives]`.
    counts: std::collections::BTreeMap<u32, [u64; 2]>,
    /// Low bits of the key dropped by rounding.
    shift: u32,
    max_keys: usize,
    /// NaN scores seen (the AUROC is an error then).
    nan: u64,
}

impl Default for ScoreCounts {
    fn default() -> Self {
        Self::with_max_keys(Self::MAX_KEYS)
    }
}

impl ScoreCounts {
    /// Distinct values counted before rounding starts (about 2 MB of counts at most).
    pub const MAX_KEYS: usize = 1 << 16;

    /// Counts that never round, for inputs already in memory.
    pub fn exact() -> Self {
        Self::with_max_keys(usize::MAX)
    }

    /// Counts that round once more than `max_keys` values are distinct (at least 2).
    pub fn with_max_keys(max_keys: usize) -> Self {
        ScoreCounts {
            counts: Default::default(),
            shift: 0,
            max_keys: max_keys.max(2),
            nan: 0,
        }
    }

    /// The value's place in f32 order as an unsigned key (−0 and +0 are one value).
    fn key(&self, s: f32) -> u32 {
        let b = if s == 0.0 { 0 } else { s.to_bits() };
        let ordered = if b >> 31 == 1 { !b } else { b | 0x8000_0000 };
        ordered >> self.shift
    }

    /// Counts one frame (a NaN score makes the AUROC an error).
    pub fn add(&mut self, positive: bool, score: f32) {
        if score.is_nan() {
            self.nan += 1;
            return;
        }
        let key = self.key(score);
        self.counts.entry(key).or_default()[usize::from(positive)] += 1;
        while self.counts.len() > self.max_keys && self.shift < 32 {
            self.shift += 1;
            let old = std::mem::take(&mut self.counts);
            for (k, c) in old {
                let e = self.counts.entry(k >> 1).or_default();
                e[0] += c[0];
                e[1] += c[1];
            }
        }
    }

    /// (negatives, positives) counted.
    pub fn totals(&self) -> (u64, u64) {
        self.counts
            .values()
            .fold((0, 0), |(n, p), c| (n + c[0], p + c[1]))
    }

    /// Mantissa bits the values were rounded to (relative precision 2^−bits), `None` while
    /// exact.
    pub fn rounded_to_bits(&self) -> Option<u32> {
        (self.shift > 0).then(|| 23u32.saturating_sub(self.shift))
    }

    /// AUROC (percent), ties counted one half (Mann–Whitney U from mid-ranks); errors when a
    /// class is missing or a score was NaN.
    pub fn auroc(&self) -> Result<f64> {
        if self.nan > 0 {
            return Err(Error::Input(format!(
                "NaN score in AUROC input ({} frames)",
                self.nan
            )));
        }
        let (neg, pos) = self.totals();
        if pos == 0 || neg == 0 {
            return Err(Error::Input(format!(
                "AUROC needs positive and negative frames ({pos} positive, {neg} negative)"
            )));
        }
        let mut below = 0f64;
        let mut rank_sum_pos = 0f64;
        for c in self.counts.values() {
            let n = (c[0] + c[1]) as f64;
            rank_sum_pos += (below + (n + 1.0) / 2.0) * c[1] as f64;
            below += n;
        }
        let (pos, neg) = (pos as f64, neg as f64);
        let u = rank_sum_pos - pos * (pos + 1.0) / 2.0;
        Ok(100.0 * u / (pos * neg))
    }
}

/// Harmonic mean `2 / (1/a + 1/b)` (same units in and out); 0 when either is not positive.
pub fn h_score(auroc: f64, acc_ood: f64) -> f64 {
    if auroc <= 0.0 || acc_ood <= 0.0 {
        return 0.0;
    }
    2.0 / (1.0 / auroc + 1.0 / acc_ood)
}

/// Clusters `[n, dim]` features with K-means into `k` clusters and returns the Hungarian
/// accuracy (percent) against `truth`, with the cluster → truth mapping.
pub fn kmeans_accuracy(
    features: &[f32],
    dim: usize,
    truth: &[usize],
    k: usize,
    seed: u64,
    n_init: usize,
) -> Result<(f64, Vec<(usize, usize)>)> {
    let km = kmeans(features, dim, k, seed, n_init)?;
    if km.labels.len() != truth.len() {
        return Err(Error::Input(format!(
            "{} feature vectors for {} truth labels",
            km.labels.len(),
            truth.len()
        )));
    }
    let (acc, map) = hungarian_accuracy(&km.labels, truth);
    Ok((100.0 * acc, map))
}

// ---------------------------------------------------------------------------------------------
// The paper's protocol

/// What the model and the detector said about one frame, with its ground truth.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    /// Ground truth as a layout class id; −1 = unlabelled (ignored by every metric).
    pub truth: i64,
    /// Closed-set prediction: the model's class index (0..C_known − 1, see [`ClassSets::known`]).
    pub pred: usize,
    /// The known class the frame was published with, when it differs from the arg-max
    /// (decision smoothing); the open-set metrics score this one. `None` = `pred`.
    #[serde(default)]
    pub label: Option<usize>,
    /// Novelty score, higher = more novel.
    pub novelty: f32,
    /// Whether the detector flagged the frame novel.
    pub novel: bool,
    /// The frame's feature vector (`feat` of the model). Only frames whose truth is novel or
    /// that are flagged novel need one (the ACC_OOD variants cluster those); leave it empty
    /// elsewhere to save memory, or everywhere when ACC_OOD is not wanted.
    #[serde(default)]
    pub feat: Vec<f32>,
    /// Pseudo-class the online clusterer gave a flagged frame (0..M), if any.
    #[serde(default)]
    pub pseudo: Option<usize>,
}

/// The records of one test sequence, in frame order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SequenceRecords {
    /// Sequence (take) name, for the report.
    pub name: String,
    /// One record per frame.
    pub frames: Vec<FrameRecord>,
}

/// Which layout classes the model knows and which are novel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClassSets {
    /// Known layout class ids in model order: model class `i` is layout class `known[i]`.
    pub known: Vec<usize>,
    /// Novel layout class ids.
    pub novel: Vec<usize>,
}

impl ClassSets {
    /// The layout's default split into known and novel classes.
    pub fn from_layout(layout: &Layout) -> Self {
        ClassSets {
            known: layout.known_classes(),
            novel: layout.novel_classes.clone(),
        }
    }

    fn is_novel(&self, truth: i64) -> bool {
        truth >= 0 && self.novel.contains(&(truth as usize))
    }
}

/// Knobs of [`evaluate`].
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct EvalConfig {
    /// Number of K-means clusters; `None` = the number of novel classes present in the truth
    /// (the reference's default, equal to the paper's M when every novel class occurs).
    pub m: Option<usize>,
    /// K-means seed.
    pub seed: u64,
    /// K-means restarts (k-means++ seeds; the lowest inertia wins).
    pub n_init: usize,
    /// Segmentation options of F1 and edit.
    pub segments: SegmentOptions,
    /// Estimate M from the features too (`None` = do not).
    pub estimate: Option<EstimateConfig>,
    /// The model's feature statistics: the estimate of M runs in their whitened space (and
    /// only with them).
    #[serde(skip)]
    pub stats: Option<Arc<FeatureStats>>,
}

/// Equal settings; the statistics handle is the model's, not a setting, and is not compared
/// (it is not serialised either).
impl PartialEq for EvalConfig {
    fn eq(&self, o: &Self) -> bool {
        (
            self.m,
            self.seed,
            self.n_init,
            &self.segments,
            &self.estimate,
        ) == (o.m, o.seed, o.n_init, &o.segments, &o.estimate)
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            m: None,
            seed: 0,
            // Ten restarts left K-means in local optima of higher inertia on the H2O
            // benchmark's eight novel classes, 4 to 11 points of ACC_OOD away from solutions of
            // lower inertia (the first ten of fifty starts are the same, so fifty never do
            // worse), and an independent K-means did not reproduce them; with fifty it lands
            // within 0.3 (README, "Scored independently"). An H2O test split's whole evaluation
            // still takes about 7 s on 2 cores.
            n_init: 50,
            segments: SegmentOptions::default(),
            estimate: Some(EstimateConfig::default()),
            stats: None,
        }
    }
}

/// Every metric of the protocol; percentages, `None` where a metric is undefined on the input
/// (e.g. AUROC without novel frames).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Sequences evaluated.
    pub sequences: usize,
    /// Sequences whose features the ACC_OOD variants and the estimate of M cover: all of them,
    /// or the sample the feature budget kept (their novel frames are the denominators then).
    #[serde(default)]
    pub feature_sequences: usize,
    /// Labelled frames (truth ≠ −1).
    pub frames: usize,
    /// Labelled frames of a known class.
    pub known_frames: usize,
    /// Labelled frames of a novel class.
    pub novel_frames: usize,
    /// Labelled frames whose truth is in neither class set (counted in ACC_open as wrong unless
    /// predicted exactly, never in ACC_close or the OOD metrics).
    pub other_frames: usize,
    /// Labelled frames the detector flagged novel.
    pub flagged_frames: usize,
    /// Closed-set accuracy: frames of known classes, arg-max over the known classes.
    pub acc_close: Option<f64>,
    /// Open-set accuracy: novel truth and novel flags both read as "unknown".
    pub acc_open: Option<f64>,
    /// Segmental F1@10 on open-set labels.
    pub f1_10: f64,
    /// Segmental F1@25 on open-set labels.
    pub f1_25: f64,
    /// Segmental F1@50 on open-set labels.
    pub f1_50: f64,
    /// Segmental edit score on open-set labels.
    pub edit: f64,
    /// Known frames kept known by the detector (percent).
    pub id_recall: Option<f64>,
    /// Novel frames flagged by the detector (percent).
    pub novel_recall: Option<f64>,
    /// AUROC of novel-vs-known by the novelty score.
    pub auroc: Option<f64>,
    /// `None` when the AUROC is exact; else the mantissa bits its scores were rounded to, to
    /// bound memory over many distinct scores (see [`ScoreCounts`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub auroc_rounded_to_bits: Option<u32>,
    /// Number of clusters used for ACC_OOD.
    pub clusters: usize,
    /// The feature space the ACC_OOD variants' K-means ran in.
    #[serde(default)]
    pub kmeans_space: KmeansSpace,
    /// Oracle ACC_OOD: K-means on the frames whose truth is novel.
    pub acc_ood: Option<f64>,
    /// The oracle ACC_OOD with K-means on the raw features, when `acc_ood` ran in the
    /// whitened space (the paper clusters the features as they are).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub acc_ood_raw: Option<f64>,
    /// Oracle cluster → novel layout class mapping.
    pub acc_ood_mapping: Vec<(usize, usize)>,
    /// End-to-end ACC_OOD: K-means on the flagged frames; missed novel frames are errors.
    pub acc_ood_e2e: Option<f64>,
    /// ACC_OOD of the online pseudo-classes (records' `pseudo`) of flagged novel frames; missed
    /// novel frames are errors.
    pub acc_ood_online: Option<f64>,
    /// h-score of AUROC and oracle ACC_OOD (the paper's).
    pub h_score: Option<f64>,
    /// h-score of AUROC and end-to-end ACC_OOD.
    pub h_score_e2e: Option<f64>,
    /// M estimated from the novel frames' features (oracle: frames whose truth is novel),
    /// with ACC_OOD at that M; `None` when not estimated.
    #[serde(default)]
    pub m_oracle: Option<MReport>,
    /// M estimated from the flagged frames' features, with end-to-end ACC_OOD at that M.
    #[serde(default)]
    pub m_e2e: Option<MReport>,
    /// What the online pseudo-classes made of M (when the records carry pseudo-classes).
    #[serde(default)]
    pub m_online: Option<OnlineM>,
}

/// Where the ACC_OOD variants cluster the novel frames' features.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KmeansSpace {
    /// The features as the model gives them (no feature statistics to whiten with, and
    /// reports from before the choice).
    #[default]
    Raw,
    /// Whitened by the model's feature statistics (the known classes' shared covariance):
    /// the space the online clusterer and the estimate of M measure distances in.
    Whitened,
}

/// The online clusterer's M over the evaluated stream (sequences in order, as replayed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OnlineM {
    /// Novel classes present in the truth.
    pub m_true: usize,
    /// Distinct pseudo-class ids published.
    pub published: usize,
    /// Novel classes that got a pseudo-class of their own: an id most of whose frames are
    /// that class.
    pub found: usize,
    /// Ids that stand for no new novel class: a second id for a class, or an id whose frames
    /// are mostly known actions (`published − found`).
    pub spurious: usize,
    /// Ids whose frames are mostly known actions (part of `spurious`).
    pub on_known: usize,
    /// Per novel class: labelled frames of the stream from its first frame to the first frame
    /// of it published with its own id; `None` when that never happened.
    pub frames_to_open: Vec<(usize, Option<usize>)>,
}

/// An estimate of M beside the true one.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MReport {
    /// The true M (novel classes present in the truth).
    pub m_true: usize,
    /// M̂.
    pub m_hat: usize,
    /// Share of the thresholds within a factor 2 of the calibrated one that give M̂ (0..1).
    pub confidence: f64,
    /// ACC_OOD (oracle or end-to-end, as the field says) with M̂ clusters.
    pub acc_ood_at_m_hat: Option<f64>,
    /// Segment means behind M̂, and known ones behind its threshold (see
    /// [`crate::openworld::estimate_m`]).
    pub segments: usize,
    pub known_segments: usize,
}

impl MReport {
    fn new(e: MEstimate, m_true: usize, acc: Option<f64>) -> Self {
        MReport {
            m_true,
            m_hat: e.m,
            confidence: e.confidence,
            acc_ood_at_m_hat: acc,
            segments: e.segments,
            known_segments: e.known_segments,
        }
    }
}

/// Whitened segment means of the records of `seqs` that `keep` selects, runs split where
/// `run_key` changes (or a sequence ends, or an unselected frame intervenes).
fn segments_of(
    seqs: &[&SequenceRecords],
    stats: &FeatureStats,
    chunk: usize,
    keep: impl Fn(&FrameRecord) -> bool,
    run_key: impl Fn(&FrameRecord) -> i64,
) -> Vec<f32> {
    let dim = stats.dim();
    let mut data = Vec::new();
    let mut runs = Vec::new();
    let mut run = 0u64;
    for s in seqs {
        let mut last: Option<i64> = None;
        run += 1;
        for f in &s.frames {
            if f.truth == IGNORE || !keep(f) || f.feat.len() != dim {
                last = None;
                continue;
            }
            let key = run_key(f);
            if last != Some(key) {
                run += 1;
                last = Some(key);
            }
            data.extend(stats.whiten(&f.feat));
            runs.push(run);
        }
    }
    segment_means(&data, dim, &runs, chunk)
}

/// The labelled frames of `seqs`, in order.
fn labelled_frames<'a>(seqs: &'a [&'a SequenceRecords]) -> impl Iterator<Item = &'a FrameRecord> {
    seqs.iter()
        .flat_map(|s| s.frames.iter())
        .filter(|f| f.truth != IGNORE)
}

/// Header matching [`Report::table_row`] (the paper's Table I columns).
pub const TABLE_HEADER: &str =
    "ACC_close | ACC_open | F1@10 | F1@25 | F1@50 | AUROC | ACC_OOD | h_score";

impl Report {
    /// The paper's Table I row, two decimals, `-` for undefined values.
    pub fn table_row(&self) -> String {
        let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
        [
            f(self.acc_close),
            f(self.acc_open),
            f(Some(self.f1_10)),
            f(Some(self.f1_25)),
            f(Some(self.f1_50)),
            f(self.auroc),
            f(self.acc_ood),
            f(self.h_score),
        ]
        .join(" | ")
    }
}

/// Features of the selected frames as one `[n, dim]` block; `None` if any lacks a feature.
fn gather_features<'a>(
    frames: impl Iterator<Item = &'a FrameRecord>,
) -> Result<Option<(Vec<f32>, usize)>> {
    let mut data = Vec::new();
    let mut dim = None;
    for f in frames {
        if f.feat.is_empty() {
            return Ok(None);
        }
        match dim {
            None => dim = Some(f.feat.len()),
            Some(d) if d != f.feat.len() => {
                return Err(Error::Input(format!(
                    "feature vectors of {d} and {} values in one evaluation",
                    f.feat.len()
                )))
            }
            _ => {}
        }
        data.extend_from_slice(&f.feat);
    }
    Ok(dim.map(|d| (data, d)))
}

/// What the online pseudo-classes did, counted as the labelled frames stream by: bounded by
/// the numbers of pseudo-class ids and novel classes, not by the frames.
#[derive(Debug, Default)]
struct OnlineCounts {
    /// Labelled frames seen so far (the stream position of the next one).
    pos: usize,
    /// Whether some flagged frame carried a pseudo-class (the run had a clusterer).
    any_pseudo: bool,
    /// id → truth → flagged frames published with that id.
    by_id: std::collections::BTreeMap<usize, std::collections::BTreeMap<i64, usize>>,
    /// (id, novel class) → flagged frames of that class published with that id.
    table: std::collections::BTreeMap<(usize, usize), u64>,
    /// Novel class → position of its first frame.
    first: std::collections::BTreeMap<usize, usize>,
    /// (novel class, id) → position of the class's first frame published with that id.
    first_with: std::collections::BTreeMap<(usize, usize), usize>,
}

impl OnlineCounts {
    fn add(&mut self, f: &FrameRecord, classes: &ClassSets) {
        let novel_truth = classes.is_novel(f.truth);
        if novel_truth {
            self.first.entry(f.truth as usize).or_insert(self.pos);
        }
        if let (true, Some(p)) = (f.novel, f.pseudo) {
            self.any_pseudo = true;
            *self.by_id.entry(p).or_default().entry(f.truth).or_default() += 1;
            if novel_truth {
                let c = f.truth as usize;
                *self.table.entry((p, c)).or_default() += 1;
                self.first_with.entry((c, p)).or_insert(self.pos);
            }
        }
        self.pos += 1;
    }

    /// The online pseudo-classes' account of M over the stream.
    fn report(&self, classes: &ClassSets, present: &[usize]) -> OnlineM {
        use std::collections::BTreeMap;
        // The class each id stands for: the plurality of its frames.
        let mut own: BTreeMap<usize, usize> = BTreeMap::new();
        let mut on_known = 0usize;
        for (&id, counts) in &self.by_id {
            let (&top, _) = counts
                .iter()
                .max_by_key(|(_, &n)| n)
                .unwrap_or((&IGNORE, &0));
            if classes.is_novel(top) {
                own.entry(top as usize).or_insert(id);
            } else {
                on_known += 1;
            }
        }
        let frames_to_open = present
            .iter()
            .map(|&c| {
                let first = self.first.get(&c);
                let opened = own.get(&c).and_then(|&id| self.first_with.get(&(c, id)));
                (c, first.zip(opened).map(|(a, b)| b.saturating_sub(*a)))
            })
            .collect();
        OnlineM {
            m_true: present.len(),
            published: self.by_id.len(),
            found: own.len(),
            spurious: self.by_id.len() - own.len(),
            on_known,
            frames_to_open,
        }
    }
}

/// Runs the paper's evaluation protocol over per-frame records (EPGCN-SPEC §6).
///
/// * ACC_close over labelled frames of known classes (`known[pred] == truth`);
/// * ACC_open, F1@k and edit on open-set labels: truth = the layout id, or [`UNKNOWN`] for novel
///   classes; prediction = `known[label]` (the published class, `pred` by default), or
///   [`UNKNOWN`] when flagged novel;
/// * AUROC: novel-class frames positive, novelty score, over known and novel frames;
/// * ACC_OOD (oracle): K-means with `m` clusters on the features of the novel-class frames,
///   Hungarian accuracy against their classes;
/// * ACC_OOD (end-to-end): K-means on the features of every flagged frame; the Hungarian mapping
///   and the hits are counted on the flagged novel-class frames, the denominator is all
///   novel-class frames (missed ones are errors; flagged known frames only disturb the clusters);
/// * ACC_OOD (online): as end-to-end, with the records' pseudo-classes as clusters;
/// * h-scores from AUROC and the two ACC_OOD values.
///
/// The OOD metrics are `None` when features are missing or there are no novel frames. This is
/// [`Evaluator`] over `seqs` in order.
pub fn evaluate(seqs: &[SequenceRecords], classes: &ClassSets, cfg: &EvalConfig) -> Result<Report> {
    let mut e = Evaluator::new(classes.clone(), cfg.clone());
    for s in seqs {
        e.push(s)?;
    }
    e.finish(seqs)
}

/// [`evaluate`], one sequence at a time: every metric but those that cluster features is
/// accumulated as the sequences are pushed (counts, segment scores per sequence, the AUROC's
/// [`ScoreCounts`], the online pseudo-classes' counts), in memory that does not grow with the
/// frames. The metrics that cluster features run at [`Evaluator::finish`] on the sequences
/// handed to it that carry features (a feature budget bounds those, see
/// [`crate::replay::FeatureSample`]); without any, they find their features missing.
#[derive(Debug)]
pub struct Evaluator {
    classes: ClassSets,
    cfg: EvalConfig,
    sequences: usize,
    frames: usize,
    known_frames: usize,
    novel_frames: usize,
    flagged: usize,
    close_right: usize,
    id_kept: usize,
    novel_flagged: usize,
    open_right: usize,
    f1: [(usize, usize, usize); 3],
    edit_sum: f64,
    scores: ScoreCounts,
    present: std::collections::BTreeSet<usize>,
    online: OnlineCounts,
}

impl Evaluator {
    /// An evaluation of no sequence yet.
    pub fn new(classes: ClassSets, cfg: EvalConfig) -> Self {
        Evaluator {
            classes,
            cfg,
            sequences: 0,
            frames: 0,
            known_frames: 0,
            novel_frames: 0,
            flagged: 0,
            close_right: 0,
            id_kept: 0,
            novel_flagged: 0,
            open_right: 0,
            f1: [(0, 0, 0); 3],
            edit_sum: 0.0,
            scores: ScoreCounts::default(),
            present: Default::default(),
            online: OnlineCounts::default(),
        }
    }

    fn known_of(&self, pred: usize) -> Result<i64> {
        self.classes
            .known
            .get(pred)
            .map(|&c| c as i64)
            .ok_or_else(|| {
                Error::Input(format!(
                    "closed-set prediction {pred} but only {} known classes",
                    self.classes.known.len()
                ))
            })
    }

    /// Counts the next sequence of the stream.
    pub fn push(&mut self, seq: &SequenceRecords) -> Result<()> {
        let classes = &self.classes;
        // Open-set labels of the labelled frames (the unlabelled ones are stripped, but a
        // prediction out of range is an error wherever it is).
        let mut truth = Vec::with_capacity(seq.frames.len());
        let mut pred = Vec::with_capacity(seq.frames.len());
        for f in &seq.frames {
            let p = if f.novel {
                UNKNOWN
            } else {
                self.known_of(f.label.unwrap_or(f.pred))?
            };
            if f.truth == IGNORE {
                continue;
            }
            let t = if classes.is_novel(f.truth) {
                UNKNOWN
            } else {
                f.truth
            };
            truth.push(t);
            pred.push(p);
            self.open_right += usize::from(t == p);

            self.frames += 1;
            self.flagged += usize::from(f.novel);
            if classes.is_novel(f.truth) {
                self.novel_frames += 1;
                self.novel_flagged += usize::from(f.novel);
                self.present.insert(f.truth as usize);
                self.scores.add(true, f.novelty);
            } else if f.truth >= 0 && classes.known.contains(&(f.truth as usize)) {
                self.known_frames += 1;
                self.close_right += usize::from(self.known_of(f.pred)? == f.truth);
                self.id_kept += usize::from(!f.novel);
                self.scores.add(false, f.novelty);
            }
            self.online.add(f, classes);
        }
        add_f_counts(
            &mut self.f1,
            &pred,
            &truth,
            &F1_OVERLAPS,
            &self.cfg.segments,
        );
        self.edit_sum += edit_of(&pred, &truth, &self.cfg.segments);
        self.sequences += 1;
        Ok(())
    }

    /// The report over every sequence pushed; the metrics that cluster features run on those
    /// of `feature_seqs` that carry features (pushed ones: their novel frames are the
    /// denominators then).
    pub fn finish(self, feature_seqs: &[SequenceRecords]) -> Result<Report> {
        let (classes, cfg) = (&self.classes, &self.cfg);
        let pct = |a: usize, b: usize| (b > 0).then(|| 100.0 * a as f64 / b as f64);
        let acc_open = pct(self.open_right, self.frames);
        let edit = if self.sequences == 0 {
            0.0
        } else {
            self.edit_sum / self.sequences as f64
        };
        let auroc_v = if self.known_frames > 0 && self.novel_frames > 0 {
            Some(self.scores.auroc()?)
        } else {
            None
        };
        let present: Vec<usize> = self.present.iter().copied().collect();
        let m = cfg.m.unwrap_or(present.len()).max(1);

        // The metrics that cluster features, on the sequences that carry them.
        let fseqs: Vec<&SequenceRecords> = feature_seqs
            .iter()
            .filter(|s| s.frames.iter().any(|f| !f.feat.is_empty()))
            .collect();
        let flabelled = || labelled_frames(&fseqs);
        let (fnovel_frames, fflagged_count) = if fseqs.is_empty() {
            (self.novel_frames, self.flagged)
        } else {
            (
                flabelled().filter(|f| classes.is_novel(f.truth)).count(),
                flabelled().filter(|f| f.novel).count(),
            )
        };
        let novel_truth: Vec<usize> = flabelled()
            .filter(|f| classes.is_novel(f.truth))
            .map(|f| f.truth as usize)
            .collect();

        // The features the ACC_OOD variants cluster, gathered once: the frames whose truth is
        // novel (oracle) and the flagged ones (end-to-end).
        let fflagged: Vec<&FrameRecord> = flabelled().filter(|f| f.novel).collect();
        let (oracle_raw, flagged_raw) = if fnovel_frames > 0 && !fseqs.is_empty() {
            (
                gather_features(flabelled().filter(|f| classes.is_novel(f.truth)))?,
                gather_features(fflagged.iter().copied())?,
            )
        } else {
            (None, None)
        };
        // K-means measures plain Euclidean distance, so a channel with a large spread among
        // known frames would outweigh the others for its scale alone. With the model's
        // statistics it therefore runs in their whitened space, where the online clusterer
        // and the estimate of M measure distances too; the raw-space oracle figure is kept.
        let space_stats = cfg.stats.as_deref().filter(|st| {
            oracle_raw
                .as_ref()
                .or(flagged_raw.as_ref())
                .is_some_and(|(_, d)| *d == st.dim())
        });
        let kmeans_space = if space_stats.is_some() {
            KmeansSpace::Whitened
        } else {
            KmeansSpace::Raw
        };
        let whiten = |x: &Option<(Vec<f32>, usize)>| -> Option<(Vec<f32>, usize)> {
            let (st, (data, d)) = (space_stats?, x.as_ref()?);
            Some((data.chunks(*d).flat_map(|r| st.whiten(r)).collect(), *d))
        };
        // Without statistics the raw features are clustered as they are, not copied.
        let (oracle_w, flagged_w) = (whiten(&oracle_raw), whiten(&flagged_raw));
        let oracle_feats = oracle_w.as_ref().or(oracle_raw.as_ref());
        let flagged_feats = flagged_w.as_ref().or(flagged_raw.as_ref());

        let mut acc_ood = None;
        let mut acc_ood_raw = None;
        let mut acc_ood_mapping = Vec::new();
        if fnovel_frames >= m {
            if let Some((data, dim)) = &oracle_feats {
                let (a, map) = kmeans_accuracy(data, *dim, &novel_truth, m, cfg.seed, cfg.n_init)?;
                acc_ood = Some(a);
                acc_ood_mapping = map;
            }
            if let (KmeansSpace::Whitened, Some((data, dim))) = (kmeans_space, &oracle_raw) {
                acc_ood_raw =
                    Some(kmeans_accuracy(data, *dim, &novel_truth, m, cfg.seed, cfg.n_init)?.0);
            }
        } else if fnovel_frames > 0 {
            tracing::warn!(
                novel_frames = fnovel_frames,
                m,
                "fewer novel frames than clusters: no ACC_OOD"
            );
        }

        // End-to-end: cluster every flagged frame, score the flagged novel ones (percent of
        // the novel frames).
        let e2e_acc = |k: usize| -> Result<Option<f64>> {
            let Some((data, dim)) = &flagged_feats else {
                return Ok(None);
            };
            let km = kmeans(data, *dim, k, cfg.seed, cfg.n_init)?;
            let (cl, tr): (Vec<usize>, Vec<usize>) = fflagged
                .iter()
                .zip(&km.labels)
                .filter(|(f, _)| classes.is_novel(f.truth))
                .map(|(f, &c)| (c, f.truth as usize))
                .unzip();
            let hits = hungarian_accuracy(&cl, &tr).0 * cl.len() as f64;
            Ok(Some(100.0 * hits / fnovel_frames as f64))
        };
        let mut acc_ood_e2e = None;
        if fnovel_frames > 0 {
            if fflagged_count == 0 {
                acc_ood_e2e = Some(0.0);
            } else {
                acc_ood_e2e = e2e_acc(m.min(fflagged_count))?;
            }
        }

        // M estimated, when the features and the statistics are there. The threshold comes
        // from the frames the model kept known, by the class it published (no truth needed).
        // At M̂ = M the ACC_OOD is the one above (K-means with the same seed).
        let (mut m_oracle, mut m_e2e) = (None, None);
        if let (Some(e), Some(st), true) = (&cfg.estimate, &cfg.stats, fnovel_frames > 0) {
            let published = |f: &FrameRecord| f.label.unwrap_or(f.pred) as i64;
            let known = segments_of(&fseqs, st, e.chunk, |f| !f.novel, published);
            let k_known = {
                let mut p: Vec<i64> = flabelled().filter(|f| !f.novel).map(published).collect();
                p.sort_unstable();
                p.dedup();
                p.len()
            };
            let oracle = segments_of(
                &fseqs,
                st,
                e.chunk,
                |f| classes.is_novel(f.truth),
                |f| f.truth,
            );
            let flagged_segs = segments_of(&fseqs, st, e.chunk, |f| f.novel, |_| 0);
            let dim = st.dim();
            match estimate_m(&oracle, &known, k_known, dim, e) {
                Ok(est) => {
                    let acc = match &oracle_feats {
                        _ if est.m == m => acc_ood,
                        Some((data, d)) if fnovel_frames >= est.m => Some(
                            kmeans_accuracy(data, *d, &novel_truth, est.m, cfg.seed, cfg.n_init)?.0,
                        ),
                        _ => None,
                    };
                    m_oracle = Some(MReport::new(est, present.len(), acc));
                }
                Err(err) => tracing::warn!("no oracle estimate of M: {err}"),
            }
            match estimate_m(&flagged_segs, &known, k_known, dim, e) {
                Ok(est) => {
                    let acc = if est.m == m.min(fflagged_count) {
                        acc_ood_e2e
                    } else if fflagged_count >= est.m {
                        e2e_acc(est.m)?
                    } else {
                        None
                    };
                    m_e2e = Some(MReport::new(est, present.len(), acc));
                }
                Err(err) => tracing::warn!("no end-to-end estimate of M: {err}"),
            }
        }

        // Online pseudo-classes, when the run had a clusterer (some flagged frame carries
        // one). With `m: auto` a flagged frame may belong to no pseudo-class yet: it counts as
        // a miss.
        let has_pseudo = self.online.any_pseudo;
        let acc_ood_online = (self.novel_frames > 0 && has_pseudo).then(|| {
            let (frac, _) = hungarian_table(&self.online.table);
            let n: u64 = self.online.table.values().sum();
            100.0 * frac * n as f64 / self.novel_frames as f64
        });
        let m_online = has_pseudo.then(|| self.online.report(classes, &present));

        let h = |a: Option<f64>, b: Option<f64>| a.zip(b).map(|(a, b)| h_score(a, b));
        let f1 = self.f1.map(f1_of_counts);
        Ok(Report {
            sequences: self.sequences,
            feature_sequences: fseqs.len(),
            frames: self.frames,
            known_frames: self.known_frames,
            novel_frames: self.novel_frames,
            other_frames: self.frames - self.known_frames - self.novel_frames,
            flagged_frames: self.flagged,
            acc_close: pct(self.close_right, self.known_frames),
            acc_open,
            f1_10: f1[0],
            f1_25: f1[1],
            f1_50: f1[2],
            edit,
            id_recall: pct(self.id_kept, self.known_frames),
            novel_recall: pct(self.novel_flagged, self.novel_frames),
            auroc: auroc_v,
            auroc_rounded_to_bits: auroc_v.and(self.scores.rounded_to_bits()),
            clusters: m,
            kmeans_space,
            acc_ood,
            acc_ood_raw,
            acc_ood_mapping,
            acc_ood_e2e,
            acc_ood_online,
            h_score: h(auroc_v, acc_ood),
            h_score_e2e: h(auroc_v, acc_ood_e2e),
            m_oracle,
            m_e2e,
            m_online,
        })
    }
}
