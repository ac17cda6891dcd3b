//! Open-world decisions: novelty scores, the novelty threshold, clustering of novel frames
//! into pseudo-classes, and the Hungarian matching of clusters to true classes (EPGCN-SPEC §1,
//! §6, §7).
//!
//! * [`score_frame`] turns one frame's known-class logits into a predicted class, the known-class
//!   confidence (max softmax probability) and a novelty score (higher = more novel).
//! * [`NoveltyDetector`] flags a frame novel iff its novelty exceeds a threshold that
//!   [`NoveltyDetector::calibrate`] picks on validation in-distribution frames for a target
//!   in-distribution recall (0.95 by default, [`DEFAULT_TARGET_ID_RECALL`]).
//! * [`kmeans`] is batch K-means with k-means++ seeding and restarts (for evaluation);
//!   [`StreamingClusterer`] is the bounded-memory online variant used by the node, whose
//!   pseudo-class ids stay stable over time.
//! * [`hungarian_accuracy`] maps clusters one-to-one onto truth classes (Kuhn–Munkres from the
//!   `pathfinding` crate) and reports the accuracy of that mapping.

use pathfinding::prelude::{kuhn_munkres, kuhn_munkres_min, Matrix};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::novelty::FeatureStats;

mod estimate;
mod open_set;

pub use estimate::{estimate_m, segment_means, EstimateConfig, MEstimate, WardTree};
pub use open_set::{OpenConfig, OpenSetClusterer, OpenStats};

/// The ID recall the threshold is calibrated for when nothing else is configured.
pub const DEFAULT_TARGET_ID_RECALL: f64 = 0.95;

/// Which function of the logits serves as novelty score.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ScoreKind {
    /// `1 − max softmax probability` (Hendrycks & Gimpel; the paper's choice).
    #[default]
    MaxSoftmax,
    /// `− max logit`.
    MaxLogit,
    /// `− logsumexp(logits)` (the negative free energy, Liu et al. 2020).
    Energy,
    /// Squared Mahalanobis distance of the frame's feature to the nearest class mean under the
    /// shared covariance (Lee et al. 2018); needs the model's feature statistics.
    Mahalanobis,
    /// Distance of the frame's L2-normalised feature to its k-th nearest stored training
    /// feature (Sun et al. 2022); needs the model's feature statistics.
    Knn,
}

impl ScoreKind {
    /// Every score, logit-based ones first.
    pub const ALL: [ScoreKind; 5] = [
        ScoreKind::MaxSoftmax,
        ScoreKind::MaxLogit,
        ScoreKind::Energy,
        ScoreKind::Mahalanobis,
        ScoreKind::Knn,
    ];

    /// Whether the score reads the frame's features (and so the model's feature statistics)
    /// rather than its logits.
    pub fn needs_features(self) -> bool {
        matches!(self, ScoreKind::Mahalanobis | ScoreKind::Knn)
    }

    /// The name used in configs and model files.
    pub fn name(self) -> &'static str {
        match self {
            ScoreKind::MaxSoftmax => "max_softmax",
            ScoreKind::MaxLogit => "max_logit",
            ScoreKind::Energy => "energy",
            ScoreKind::Mahalanobis => "mahalanobis",
            ScoreKind::Knn => "knn",
        }
    }
}

/// The open-world reading of one frame's logits.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameScore {
    /// Arg-max over the known classes (model class index, 0-based).
    pub class: usize,
    /// Max softmax probability over the known classes.
    pub known_confidence: f32,
    /// Novelty score for the chosen [`ScoreKind`]; higher means more likely novel.
    pub novelty: f32,
}

/// Scores one frame's logits over the known classes.
///
/// Feature-based kinds ([`ScoreKind::needs_features`]) cannot be computed from logits: they
/// give a NaN novelty here, which calibration refuses; [`crate::novelty::Novelty::score`]
/// computes every kind.
///
/// NaN logits never win the arg-max. An empty logit slice (no known classes) yields class 0,
/// confidence 0 and the largest novelty the kind can give (1 for `MaxSoftmax`, +∞ otherwise),
/// so that such a frame is always novel.
pub fn score_frame(logits: &[f32], kind: ScoreKind) -> FrameScore {
    let mut class = 0usize;
    let mut max = f32::NEG_INFINITY;
    for (i, &z) in logits.iter().enumerate() {
        if z > max {
            max = z;
            class = i;
        }
    }
    if logits.is_empty() || !max.is_finite() {
        let novelty = match kind {
            ScoreKind::MaxSoftmax => 1.0,
            _ => f32::INFINITY,
        };
        return FrameScore {
            class,
            known_confidence: 0.0,
            novelty,
        };
    }
    // Shifted by the max and summed in f64 so that large logits neither overflow nor lose the
    // small terms that decide the confidence of a near-tie.
    let m = max as f64;
    let sum: f64 = logits
        .iter()
        .filter(|z| !z.is_nan())
        .map(|&z| (z as f64 - m).exp())
        .sum();
    let p_max = 1.0 / sum;
    let novelty = match kind {
        ScoreKind::MaxSoftmax => 1.0 - p_max,
        ScoreKind::MaxLogit => -m,
        ScoreKind::Energy => -(m + sum.ln()),
        ScoreKind::Mahalanobis | ScoreKind::Knn => f64::NAN,
    };
    FrameScore {
        class,
        known_confidence: p_max as f32,
        novelty: novelty as f32,
    }
}

/// Novel-or-known decision: a frame is novel iff its novelty score exceeds `threshold`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NoveltyDetector {
    /// Score the threshold applies to.
    pub kind: ScoreKind,
    /// Novel iff `novelty > threshold`.
    pub threshold: f32,
}

impl NoveltyDetector {
    /// Whether the frame counts as novel.
    pub fn is_novel(&self, s: &FrameScore) -> bool {
        s.novelty > self.threshold
    }

    /// Picks the smallest threshold that keeps at least `target_id_recall` of the given
    /// in-distribution (validation, known-class) frames known.
    ///
    /// With the scores sorted ascending, the threshold is the `ceil(target · n)`-th one, so
    /// `#{novelty ≤ threshold} ≥ target · n`; ties can only raise the recall.
    pub fn calibrate(kind: ScoreKind, id_novelty: &[f32], target_id_recall: f64) -> Result<Self> {
        if !(target_id_recall > 0.0 && target_id_recall <= 1.0) {
            return Err(Error::Config(format!(
                "target ID recall must lie in (0, 1], got {target_id_recall}"
            )));
        }
        if id_novelty.is_empty() {
            return Err(Error::Input(
                "cannot calibrate a novelty threshold on zero frames".into(),
            ));
        }
        if let Some(bad) = id_novelty.iter().find(|v| v.is_nan()) {
            return Err(Error::Input(format!(
                "novelty score {bad} in calibration data"
            )));
        }
        let mut sorted = id_novelty.to_vec();
        sorted.sort_by(f32::total_cmp);
        let n = sorted.len();
        // The small epsilon keeps e.g. 0.95 · 100 from rounding up to 96 in floating point.
        let k = ((target_id_recall * n as f64) - 1e-9)
            .ceil()
            .clamp(1.0, n as f64) as usize;
        let threshold = sorted[k - 1];
        let kept = sorted.iter().filter(|&&v| v <= threshold).count();
        // Frames tied at the threshold are all kept, so a score that is constant over many
        // frames (a model that has not trained, or a collapsed head) overshoots the target:
        // the threshold then separates nothing, which the user should hear about.
        if kept - k > (n / 100).max(1) {
            tracing::warn!(
                ?kind,
                threshold,
                kept_beyond_target = kept - k,
                frames = n,
                id_recall = kept as f64 / n as f64,
                target = target_id_recall,
                "novelty score is the same on many calibration frames: its threshold keeps more \
                 frames known than the target and will flag few novel ones (has the model trained?)"
            );
        }
        tracing::info!(
            ?kind,
            threshold,
            frames = n,
            id_recall = kept as f64 / n as f64,
            "calibrated novelty threshold"
        );
        Ok(NoveltyDetector { kind, threshold })
    }
}

// ---------------------------------------------------------------------------------------------
// Batch K-means

/// Result of [`kmeans`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KMeans {
    /// Cluster of every input point, `0..k`.
    pub labels: Vec<usize>,
    /// Centroids, `[k, dim]` row-major.
    pub centroids: Vec<f32>,
    /// Sum of squared distances of the points to their centroids.
    pub inertia: f64,
}

/// Lloyd iterations per restart at most (scikit-learn's default).
const KMEANS_MAX_ITER: usize = 300;
/// Relative tolerance on the centroid shift (scikit-learn's default, relative to the mean
/// per-dimension variance of the data).
const KMEANS_TOL: f64 = 1e-4;

/// Squared Euclidean distance.
pub(crate) fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// Index and squared distance of the nearest centroid (`centroids` is `[k, dim]`).
fn nearest(x: &[f32], centroids: &[f32], dim: usize) -> (usize, f32) {
    let mut best = (0usize, f32::INFINITY);
    for (j, c) in centroids.chunks_exact(dim).enumerate() {
        let d = sq_dist(x, c);
        if d < best.1 {
            best = (j, d);
        }
    }
    best
}

fn check_points(data: &[f32], dim: usize) -> Result<usize> {
    if dim == 0 {
        return Err(Error::Input("feature dimension must be positive".into()));
    }
    if !data.len().is_multiple_of(dim) {
        return Err(Error::Input(format!(
            "{} values are not a whole number of {dim}-dimensional points",
            data.len()
        )));
    }
    if data.iter().any(|v| !v.is_finite()) {
        return Err(Error::Input("non-finite feature value".into()));
    }
    Ok(data.len() / dim)
}

/// k-means++ seeding (Arthur & Vassilvitskii 2007): each next centre is drawn with probability
/// proportional to the squared distance to the nearest centre chosen so far.
fn kmeans_pp(data: &[f32], dim: usize, k: usize, rng: &mut StdRng) -> Vec<f32> {
    let n = data.len() / dim;
    let mut centroids = Vec::with_capacity(k * dim);
    let first = rng.random_range(0..n);
    centroids.extend_from_slice(&data[first * dim..(first + 1) * dim]);
    let mut d2: Vec<f64> = data
        .chunks_exact(dim)
        .map(|x| sq_dist(x, &centroids[..dim]) as f64)
        .collect();
    for _ in 1..k {
        let total: f64 = d2.iter().sum();
        let pick = if total > 0.0 {
            let mut r = rng.random::<f64>() * total;
            let mut pick = n - 1;
            for (i, &w) in d2.iter().enumerate() {
                if r < w {
                    pick = i;
                    break;
                }
                r -= w;
            }
            pick
        } else {
            // Every point coincides with a centre already: any choice is as good.
            rng.random_range(0..n)
        };
        let c = &data[pick * dim..(pick + 1) * dim];
        centroids.extend_from_slice(c);
        for (i, x) in data.chunks_exact(dim).enumerate() {
            d2[i] = d2[i].min(sq_dist(x, c) as f64);
        }
    }
    centroids
}

/// Lloyd iterations from the given centroids; empty clusters are re-seeded with the point
/// farthest from its centroid, as scikit-learn does.
fn lloyd(data: &[f32], dim: usize, mut centroids: Vec<f32>, tol: f64) -> KMeans {
    let n = data.len() / dim;
    let k = centroids.len() / dim;
    let mut labels = vec![0usize; n];
    let mut dists = vec![0f32; n];
    let mut sums = vec![0f64; k * dim];
    let mut counts = vec![0usize; k];
    for iter in 0..KMEANS_MAX_ITER {
        let mut changed = false;
        for (i, x) in data.chunks_exact(dim).enumerate() {
            let (j, d) = nearest(x, &centroids, dim);
            changed |= labels[i] != j || iter == 0;
            labels[i] = j;
            dists[i] = d;
        }
        if !changed {
            break;
        }
        sums.iter_mut().for_each(|s| *s = 0.0);
        counts.iter_mut().for_each(|c| *c = 0);
        for (i, x) in data.chunks_exact(dim).enumerate() {
            let j = labels[i];
            counts[j] += 1;
            for (s, &v) in sums[j * dim..(j + 1) * dim].iter_mut().zip(x) {
                *s += v as f64;
            }
        }
        for j in 0..k {
            if counts[j] == 0 {
                // Take the worst-served point; zero its distance so that a second empty
                // cluster takes a different one.
                let far = (0..n)
                    .max_by(|&a, &b| dists[a].total_cmp(&dists[b]))
                    .unwrap_or(0);
                dists[far] = 0.0;
                counts[j] = 1;
                for (s, &v) in sums[j * dim..(j + 1) * dim]
                    .iter_mut()
                    .zip(&data[far * dim..])
                {
                    *s = v as f64;
                }
            }
        }
        let mut shift = 0f64;
        for j in 0..k {
            for d in 0..dim {
                let new = (sums[j * dim + d] / counts[j] as f64) as f32;
                let old = centroids[j * dim + d];
                shift += ((new - old) as f64).powi(2);
                centroids[j * dim + d] = new;
            }
        }
        if shift <= tol {
            // Labels for the final centroids are recomputed below.
            break;
        }
    }
    let mut inertia = 0f64;
    for (i, x) in data.chunks_exact(dim).enumerate() {
        let (j, d) = nearest(x, &centroids, dim);
        labels[i] = j;
        inertia += d as f64;
    }
    KMeans {
        labels,
        centroids,
        inertia,
    }
}

/// Absolute centroid-shift tolerance: [`KMEANS_TOL`] times the mean per-dimension variance.
fn abs_tol(data: &[f32], dim: usize) -> f64 {
    let n = (data.len() / dim) as f64;
    let mut var = 0f64;
    for d in 0..dim {
        let mean: f64 = data
            .iter()
            .skip(d)
            .step_by(dim)
            .map(|&v| v as f64)
            .sum::<f64>()
            / n;
        var += data
            .iter()
            .skip(d)
            .step_by(dim)
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / n;
    }
    KMEANS_TOL * var / dim as f64
}

/// K-means on `n` points of dimension `dim` (`data` is `[n, dim]` row-major) into `k` clusters:
/// `n_init` restarts, each seeded by k-means++ from a generator seeded with `seed`, the one with
/// the lowest inertia wins. Deterministic for a given seed.
pub fn kmeans(data: &[f32], dim: usize, k: usize, seed: u64, n_init: usize) -> Result<KMeans> {
    let n = check_points(data, dim)?;
    if k == 0 {
        return Err(Error::Input("K-means needs at least one cluster".into()));
    }
    if n < k {
        return Err(Error::Input(format!(
            "K-means with {k} clusters on only {n} points"
        )));
    }
    let tol = abs_tol(data, dim);
    let mut rng = StdRng::seed_from_u64(seed);
    let mut best: Option<KMeans> = None;
    for _ in 0..n_init.max(1) {
        let init = kmeans_pp(data, dim, k, &mut rng);
        let run = lloyd(data, dim, init, tol);
        if best.as_ref().is_none_or(|b| run.inertia < b.inertia) {
            best = Some(run);
        }
    }
    best.ok_or_else(|| Error::Other("K-means produced no run".into()))
}

// ---------------------------------------------------------------------------------------------
// Hungarian matching

/// Best one-to-one mapping of cluster ids onto truth ids (maximising the number of frames whose
/// mapped cluster equals the truth), and the fraction (0..1) of frames it gets right.
///
/// Clusters or classes left without a partner (unequal counts) make their frames wrong. The
/// mapping lists `(cluster, truth)` pairs sorted by cluster id. Only the first
/// `min(clusters.len(), truth.len())` frames are used; an empty input gives `(0, [])`.
pub fn hungarian_accuracy(clusters: &[usize], truth: &[usize]) -> (f64, Vec<(usize, usize)>) {
    if clusters.len() != truth.len() {
        tracing::warn!(
            clusters = clusters.len(),
            truth = truth.len(),
            "hungarian_accuracy: length mismatch, using the common prefix"
        );
    }
    let mut table: BTreeMap<(usize, usize), u64> = BTreeMap::new();
    for (&c, &g) in clusters.iter().zip(truth) {
        *table.entry((c, g)).or_default() += 1;
    }
    hungarian_table(&table)
}

/// [`hungarian_accuracy`] from the contingency counts: frames per `(cluster, truth)` pair.
/// Streaming evaluations keep only these counts, whatever the number of frames.
pub fn hungarian_table(table: &BTreeMap<(usize, usize), u64>) -> (f64, Vec<(usize, usize)>) {
    let n: u64 = table.values().sum();
    if n == 0 {
        return (0.0, Vec::new());
    }
    let mut cu: Vec<usize> = table.keys().map(|k| k.0).collect();
    cu.sort_unstable();
    cu.dedup();
    let mut gu: Vec<usize> = table.keys().map(|k| k.1).collect();
    gu.sort_unstable();
    gu.dedup();
    let mut dense = vec![0i64; cu.len() * gu.len()];
    for (&(c, g), &count) in table {
        // Both ids come from the sorted unique lists, so the searches cannot fail.
        if let (Ok(i), Ok(j)) = (cu.binary_search(&c), gu.binary_search(&g)) {
            dense[i * gu.len() + j] += count as i64;
        }
    }
    // kuhn_munkres needs rows ≤ columns: put the shorter side on the rows.
    let transpose = cu.len() > gu.len();
    let (rows, cols) = if transpose {
        (gu.len(), cu.len())
    } else {
        (cu.len(), gu.len())
    };
    let weights = Matrix::from_fn(rows, cols, |(r, c)| {
        if transpose {
            dense[c * gu.len() + r]
        } else {
            dense[r * gu.len() + c]
        }
    });
    let (total, assign) = kuhn_munkres(&weights);
    let mut mapping: Vec<(usize, usize)> = assign
        .iter()
        .enumerate()
        .map(|(r, &c)| {
            if transpose {
                (cu[c], gu[r])
            } else {
                (cu[r], gu[c])
            }
        })
        .collect();
    mapping.sort_unstable();
    (total as f64 / n as f64, mapping)
}

// ---------------------------------------------------------------------------------------------
// Streaming clustering

/// How many pseudo-classes: found online (`auto`) or given.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ClusterM {
    /// Found as the stream goes ([`OpenSetClusterer`]); needs a model with feature statistics.
    #[default]
    Auto,
    /// Exactly this many ([`StreamingClusterer`]); 0 = the number of novel classes the model
    /// was trained without.
    Fixed(usize),
}

impl ClusterM {
    /// The given count, `None` for `auto`.
    pub fn fixed(self) -> Option<usize> {
        match self {
            ClusterM::Auto => None,
            ClusterM::Fixed(m) => Some(m),
        }
    }
}

impl std::fmt::Display for ClusterM {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ClusterM::Auto => f.write_str("auto"),
            ClusterM::Fixed(m) => write!(f, "{m}"),
        }
    }
}

impl Serialize for ClusterM {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            ClusterM::Auto => s.serialize_str("auto"),
            ClusterM::Fixed(m) => s.serialize_u64(*m as u64),
        }
    }
}

impl<'de> Deserialize<'de> for ClusterM {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = ClusterM;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("`auto` or a number of pseudo-classes")
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> std::result::Result<ClusterM, E> {
                Ok(ClusterM::Fixed(v as usize))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> std::result::Result<ClusterM, E> {
                usize::try_from(v)
                    .map(ClusterM::Fixed)
                    .map_err(|_| E::custom(format!("cluster.m must be >= 0, got {v}")))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> std::result::Result<ClusterM, E> {
                match v.trim() {
                    "auto" => Ok(ClusterM::Auto),
                    other => other.parse().map(ClusterM::Fixed).map_err(|_| {
                        E::custom(format!(
                            "cluster.m: expected `auto` or a number, got `{other}`"
                        ))
                    }),
                }
            }
        }
        d.deserialize_any(V)
    }
}

/// Settings of the pseudo-class clustering.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClusterConfig {
    /// Number of pseudo-classes M: `auto` (found online) or a count (the paper's protocol).
    pub m: ClusterM,
    /// Seed of every random choice (k-means++ seeding, reservoir replacement).
    pub seed: u64,
    /// Features kept for re-fitting as a uniform reservoir sample over the whole stream.
    pub memory: usize,
    /// Features kept for re-fitting from the most recent ones (a ring), so that a class that
    /// appears late in a long stream is represented. Memory is `(memory + recent) × dim` floats
    /// whatever the stream's length.
    pub recent: usize,
    /// Features seen before the first fit; until then every frame gets pseudo-class 0.
    pub warmup: usize,
    /// Re-fit the centroids on the reservoir after this many assignments.
    pub refit_every: usize,
    /// K-means restarts per re-fit (besides the warm start from the current centroids).
    pub n_init: usize,
    /// Cap on a centroid's sample count in the online update, so that the learning rate never
    /// drops below `1 / max_weight` and centroids keep following slow drift.
    pub max_weight: usize,
    /// A novel frame is clustered by the mean feature of the last `pool` frames of its run of
    /// novel frames, itself included (1 = each frame alone): one frame's feature wanders with
    /// the phase of the motion, the mean over a second of one action does not. Causal, so it
    /// adds no latency; a frame decided known ends the run.
    pub pool: usize,
    /// The automatic-M clusterer's settings (`m: auto`).
    pub open: OpenConfig,
}

impl ClusterConfig {
    /// Checks the ranges (the automatic-M settings included).
    pub fn validate(&self) -> std::result::Result<(), String> {
        self.open.validate()?;
        if self.pool == 0 {
            return Err("cluster.pool must be >= 1 (1 = each novel frame clustered alone)".into());
        }
        Ok(())
    }
}

impl Default for ClusterConfig {
    fn default() -> Self {
        ClusterConfig {
            m: ClusterM::Fixed(3),
            seed: 0,
            memory: 768,
            recent: 256,
            warmup: 32,
            refit_every: 256,
            n_init: 3,
            max_weight: 1000,
            pool: 1,
            open: OpenConfig::default(),
        }
    }
}

/// Online K-means for the node: assigns each novel frame's feature to one of `m` pseudo-classes
/// immediately, with ids that keep their meaning over time and memory bounded by
/// [`ClusterConfig::memory`].
///
/// Algorithm (a mini-batch K-means in the manner of Sculley 2010, with periodic re-fits):
/// 1. **Warm-up.** The first `warmup` features all get id 0 and are averaged into one provisional
///    centroid (frames arrive in segments, so the first ones almost always share one class).
/// 2. **Fit.** K-means (k-means++ seeding, `n_init` restarts, plus one run warm-started from the
///    current centroids) on the reservoir gives `m` new centroids. They are matched one-to-one
///    to the old ones by the Hungarian method on squared distances, and each new centroid takes
///    the id of its partner, so an id keeps pointing at the same region of feature space. At the
///    first fit only the provisional centroid exists; the new centroid nearest to it becomes id 0.
/// 3. **Online step.** Between fits a feature goes to its nearest centroid, which moves towards
///    it by `1 / min(count, max_weight)`.
/// 4. **Memory.** A reservoir sample (Vitter's algorithm R) of at most `memory` features and a
///    ring of the last `recent` features are kept for the fits; re-fits happen every
///    `refit_every` assignments.
///
/// A novel class that appears late gets a centroid at the next re-fit (the ring then holds
/// its frames), taking over the id whose old centroid lies closest.
#[derive(Clone, Debug)]
pub struct StreamingClusterer {
    cfg: ClusterConfig,
    dim: usize,
    /// `[len, dim]`: one provisional centroid during warm-up, `m` afterwards.
    centroids: Vec<f32>,
    counts: Vec<usize>,
    reservoir: Vec<f32>,
    /// Ring of the last `recent` features, `ring_next` is the slot written next.
    ring: Vec<f32>,
    ring_next: usize,
    seen: u64,
    since_fit: usize,
    fitted: bool,
    rng: StdRng,
}

impl StreamingClusterer {
    /// A clusterer for `dim`-dimensional features. `m = 0` is raised to 1 and `memory` to at
    /// least `m` (a fit needs `m` points).
    pub fn new(cfg: &ClusterConfig, dim: usize) -> Self {
        let mut cfg = cfg.clone();
        let m = cfg.m.fixed().unwrap_or(1).max(1);
        cfg.m = ClusterM::Fixed(m);
        cfg.memory = cfg.memory.max(m);
        cfg.warmup = cfg.warmup.clamp(m, cfg.memory);
        cfg.refit_every = cfg.refit_every.max(1);
        cfg.max_weight = cfg.max_weight.max(1);
        let rng = StdRng::seed_from_u64(cfg.seed);
        StreamingClusterer {
            dim: dim.max(1),
            centroids: Vec::new(),
            counts: Vec::new(),
            reservoir: Vec::with_capacity(cfg.memory * dim.max(1)),
            ring: Vec::with_capacity(cfg.recent * dim.max(1)),
            ring_next: 0,
            seen: 0,
            since_fit: 0,
            fitted: false,
            rng,
            cfg,
        }
    }

    /// The settings it runs with.
    pub fn config(&self) -> &ClusterConfig {
        &self.cfg
    }

    /// Number of pseudo-classes.
    pub fn m(&self) -> usize {
        self.cfg.m.fixed().unwrap_or(1)
    }

    /// Features assigned so far.
    pub fn seen(&self) -> u64 {
        self.seen
    }

    /// Features held for re-fits (at most `memory + recent`).
    pub fn buffered(&self) -> usize {
        (self.reservoir.len() + self.ring.len()) / self.dim
    }

    /// Current centroids `[m, dim]` (one provisional centroid during warm-up).
    pub fn centroids(&self) -> &[f32] {
        &self.centroids
    }

    /// Pseudo-class (0..m) of one feature vector; updates the model.
    ///
    /// A feature of the wrong length or with non-finite values is truncated/zero-padded and
    /// cleaned (non-finite → 0) rather than rejected, because the node must publish a decision
    /// for every frame; such input is logged.
    pub fn assign(&mut self, feat: &[f32]) -> usize {
        let x = clean_feature(feat, self.dim);
        self.assign_clean(&x)
    }

    /// [`StreamingClusterer::assign`] of a feature already cleaned to `dim` values.
    fn assign_clean(&mut self, x: &[f32]) -> usize {
        self.seen += 1;
        self.remember(x);
        if !self.fitted {
            if self.centroids.is_empty() {
                self.centroids = x.to_vec();
                self.counts = vec![1];
            } else {
                self.online_step(0, x);
            }
            if self.seen >= self.cfg.warmup as u64 {
                self.refit();
                self.fitted = true;
                return nearest(x, &self.centroids, self.dim).0;
            }
            return 0;
        }
        let (j, _) = nearest(x, &self.centroids, self.dim);
        self.online_step(j, x);
        self.since_fit += 1;
        if self.since_fit >= self.cfg.refit_every {
            self.refit();
        }
        j
    }

    fn remember(&mut self, x: &[f32]) {
        if self.cfg.recent > 0 {
            if self.ring.len() / self.dim < self.cfg.recent {
                self.ring.extend_from_slice(x);
            } else {
                let r = self.ring_next;
                self.ring[r * self.dim..(r + 1) * self.dim].copy_from_slice(x);
            }
            self.ring_next = (self.ring_next + 1) % self.cfg.recent;
        }
        let cap = self.cfg.memory;
        let len = self.reservoir.len() / self.dim;
        if len < cap {
            self.reservoir.extend_from_slice(x);
        } else {
            let r = self.rng.random_range(0..self.seen);
            if (r as usize) < cap {
                let r = r as usize;
                self.reservoir[r * self.dim..(r + 1) * self.dim].copy_from_slice(x);
            }
        }
    }

    fn online_step(&mut self, j: usize, x: &[f32]) {
        self.counts[j] = (self.counts[j] + 1).min(self.cfg.max_weight);
        let lr = 1.0 / self.counts[j] as f32;
        for (c, &v) in self.centroids[j * self.dim..(j + 1) * self.dim]
            .iter_mut()
            .zip(x)
        {
            *c += lr * (v - *c);
        }
    }

    fn refit(&mut self) {
        self.since_fit = 0;
        let m = self.m();
        let dim = self.dim;
        // Recent features sit in both buffers until the reservoir fills up; counting them twice
        // only weights the present more, which is what the ring is for.
        let mut data = Vec::with_capacity(self.reservoir.len() + self.ring.len());
        data.extend_from_slice(&self.reservoir);
        data.extend_from_slice(&self.ring);
        let n = data.len() / dim;
        if n < m {
            return;
        }
        let seed = self.rng.random::<u64>();
        let fresh = match kmeans(&data, dim, m, seed, self.cfg.n_init) {
            Ok(r) => r,
            Err(e) => {
                tracing::warn!(error = %e, "streaming re-fit failed; keeping the centroids");
                return;
            }
        };
        let mut best = fresh;
        if self.centroids.len() == m * dim {
            let warm = lloyd(&data, dim, self.centroids.clone(), abs_tol(&data, dim));
            if warm.inertia <= best.inertia {
                best = warm;
            }
        }
        let old_k = self.centroids.len() / dim;
        // Cost matrix old (rows) × new (columns) of squared distances, scaled to integers
        // because the Hungarian solver needs an exactly ordered weight type.
        let d: Vec<f64> = (0..old_k)
            .flat_map(|o| {
                let old = &self.centroids[o * dim..(o + 1) * dim];
                best.centroids
                    .chunks_exact(dim)
                    .map(move |c| sq_dist(old, c) as f64)
            })
            .collect();
        let scale = d.iter().cloned().fold(0.0, f64::max).max(f64::MIN_POSITIVE);
        let weights = Matrix::from_fn(old_k, m, |(o, c)| ((d[o * m + c] / scale) * 1e9) as i64);
        let (_, assign) = kuhn_munkres_min(&weights);
        // new id of fresh cluster c: the old id it was matched to, or one of the free ids.
        let mut id_of = vec![usize::MAX; m];
        for (o, &c) in assign.iter().enumerate() {
            id_of[c] = o;
        }
        let mut free = (old_k..m).collect::<Vec<_>>().into_iter();
        for id in id_of.iter_mut().filter(|id| **id == usize::MAX) {
            *id = free.next().unwrap_or(0);
        }
        let mut centroids = vec![0f32; m * dim];
        let mut counts = vec![1usize; m];
        for (c, &id) in best.centroids.chunks_exact(dim).zip(&id_of) {
            centroids[id * dim..(id + 1) * dim].copy_from_slice(c);
        }
        for &l in &best.labels {
            counts[id_of[l]] += 1;
        }
        for c in counts.iter_mut() {
            *c = (*c).min(self.cfg.max_weight);
        }
        tracing::debug!(
            seen = self.seen,
            inertia = best.inertia,
            "streaming clusterer re-fit"
        );
        self.centroids = centroids;
        self.counts = counts;
    }
}

/// `feat` truncated or zero-padded to `dim` values, non-finite ones replaced by 0: the node
/// must publish a decision for every frame, so bad features are cleaned (and logged), not
/// rejected.
fn clean_feature(feat: &[f32], dim: usize) -> Vec<f32> {
    let mut x: Vec<f32> = feat.iter().take(dim).copied().collect();
    if feat.len() != dim {
        tracing::warn!(got = feat.len(), want = dim, "feature of the wrong length");
    }
    x.resize(dim, 0.0);
    if x.iter().any(|v| !v.is_finite()) {
        tracing::warn!("non-finite feature value replaced by 0");
        x.iter_mut()
            .filter(|v| !v.is_finite())
            .for_each(|v| *v = 0.0);
    }
    x
}

/// The pipeline's pseudo-class clusterer: M given ([`StreamingClusterer`]) or found as the
/// stream goes ([`OpenSetClusterer`], in the space whitened by the model's feature statistics).
#[derive(Clone, Debug)]
pub struct Clusterer {
    cfg: ClusterConfig,
    inner: Inner,
    run: FeatureRun,
}

/// The last `pool` features of the current run of novel frames, with their sum.
#[derive(Clone, Debug, Default)]
struct FeatureRun {
    feats: VecDeque<Vec<f32>>,
    sum: Vec<f64>,
}

impl FeatureRun {
    /// Adds `feat` (already cleaned to the clusterer's dimension) and returns the run's mean.
    fn push(&mut self, feat: Vec<f32>, pool: usize) -> Vec<f32> {
        if pool <= 1 {
            return feat;
        }
        if self.sum.len() != feat.len() {
            self.clear();
            self.sum = vec![0.0; feat.len()];
        }
        if self.feats.len() == pool {
            if let Some(old) = self.feats.pop_front() {
                for (s, &v) in self.sum.iter_mut().zip(&old) {
                    *s -= v as f64;
                }
            }
        }
        for (s, &v) in self.sum.iter_mut().zip(&feat) {
            *s += v as f64;
        }
        self.feats.push_back(feat);
        let n = self.feats.len() as f64;
        self.sum.iter().map(|s| (s / n) as f32).collect()
    }

    /// Called for every frame decided known, so an empty run costs nothing.
    fn clear(&mut self) {
        if self.feats.is_empty() {
            return;
        }
        self.feats.clear();
        self.sum.iter_mut().for_each(|s| *s = 0.0);
    }
}

#[derive(Clone, Debug)]
enum Inner {
    Fixed(StreamingClusterer),
    Auto(OpenSetClusterer, Arc<FeatureStats>),
}

impl Clusterer {
    /// The clusterer `cfg` asks for, on `dim`-dimensional features. `m: auto` needs the
    /// model's feature statistics (their whitening and the known classes' spread).
    pub fn new(cfg: &ClusterConfig, dim: usize, stats: Option<Arc<FeatureStats>>) -> Result<Self> {
        cfg.validate().map_err(Error::Config)?;
        let inner = match (cfg.m, stats) {
            (ClusterM::Fixed(_), _) => Inner::Fixed(StreamingClusterer::new(cfg, dim)),
            (ClusterM::Auto, Some(st)) => {
                if st.dim() != dim {
                    return Err(Error::Config(format!(
                        "feature statistics of dimension {} for {dim}-dimensional features",
                        st.dim()
                    )));
                }
                let open = OpenSetClusterer::new(
                    &cfg.open,
                    dim,
                    st.whitened_means(),
                    st.spread(),
                    cfg.max_weight,
                );
                Inner::Auto(open, st)
            }
            (ClusterM::Auto, None) => {
                return Err(Error::Config(
                    "cluster.m: auto needs a model with feature statistics (`owas calibrate` \
                     adds them); give cluster.m a number instead"
                        .into(),
                ))
            }
        };
        Ok(Clusterer {
            cfg: cfg.clone(),
            inner,
            run: FeatureRun::default(),
        })
    }

    /// The settings it runs with.
    pub fn config(&self) -> &ClusterConfig {
        &self.cfg
    }

    /// Whether M is found online.
    pub fn is_auto(&self) -> bool {
        matches!(self.inner, Inner::Auto(..))
    }

    /// Pseudo-class of one novel frame's feature, `None` while it joins no group (only with
    /// `m: auto`). The clusterer sees the mean of the run's last `cluster.pool` features, this
    /// one included (see [`Clusterer::end_run`]). A feature of the wrong length or with
    /// non-finite values is cleaned as [`StreamingClusterer::assign`] does.
    pub fn assign(&mut self, feat: &[f32]) -> Option<usize> {
        let pool = self.cfg.pool;
        match &mut self.inner {
            Inner::Fixed(c) => {
                let z = self.run.push(clean_feature(feat, c.dim), pool);
                Some(c.assign_clean(&z))
            }
            Inner::Auto(c, st) => {
                let z = self.run.push(clean_feature(feat, st.dim()), pool);
                c.assign(&st.whiten(&z))
            }
        }
    }

    /// Ends the current run of novel frames (a frame was decided known, or the stream
    /// ended): the next novel frame's pooled feature starts afresh.
    pub fn end_run(&mut self) {
        self.run.clear();
    }

    /// Pseudo-classes open now (M for a fixed M).
    pub fn open_classes(&self) -> usize {
        match &self.inner {
            Inner::Fixed(c) => c.m(),
            Inner::Auto(c, _) => c.open(),
        }
    }

    /// One more than the largest id it can have published.
    pub fn id_bound(&self) -> usize {
        match &self.inner {
            Inner::Fixed(c) => c.m(),
            Inner::Auto(c, _) => c.stats().opened,
        }
    }

    /// The automatic clusterer's counters (`None` for a fixed M).
    pub fn open_stats(&self) -> Option<&OpenStats> {
        match &self.inner {
            Inner::Fixed(_) => None,
            Inner::Auto(c, _) => Some(c.stats()),
        }
    }

    /// The automatic clusterer's joining radius in whitened units (`None` for a fixed M).
    pub fn radius(&self) -> Option<f64> {
        match &self.inner {
            Inner::Fixed(_) => None,
            Inner::Auto(c, _) => Some(c.radius()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_score_of_uniform_logits() {
        let s = score_frame(&[1.0, 1.0, 1.0, 1.0], ScoreKind::MaxSoftmax);
        assert!((s.known_confidence - 0.25).abs() < 1e-6);
        assert!((s.novelty - 0.75).abs() < 1e-6);
        let e = score_frame(&[0.0, 0.0], ScoreKind::Energy);
        assert!((e.novelty + std::f32::consts::LN_2).abs() < 1e-6);
        assert_eq!(
            score_frame(&[0.5, 3.0, -1.0], ScoreKind::MaxLogit).novelty,
            -3.0
        );
        assert_eq!(score_frame(&[0.5, 3.0, -1.0], ScoreKind::MaxLogit).class, 1);
    }

    #[test]
    fn empty_logits_are_novel() {
        let s = score_frame(&[], ScoreKind::MaxSoftmax);
        assert_eq!(s.novelty, 1.0);
        assert!(NoveltyDetector {
            kind: ScoreKind::MaxSoftmax,
            threshold: 0.5
        }
        .is_novel(&s));
    }

    #[test]
    fn the_run_feature_is_the_mean_of_its_last_pool_frames() {
        let mut run = FeatureRun::default();
        assert_eq!(run.push(vec![1.0, 2.0], 3), vec![1.0, 2.0]);
        assert_eq!(run.push(vec![3.0, 4.0], 3), vec![2.0, 3.0]);
        assert_eq!(run.push(vec![5.0, 6.0], 3), vec![3.0, 4.0]);
        // The oldest frame leaves once the run is longer than the pool.
        assert_eq!(run.push(vec![7.0, 8.0], 3), vec![5.0, 6.0]);
        run.clear();
        assert_eq!(run.push(vec![-1.0, 0.0], 3), vec![-1.0, 0.0]);
        // Pool 1 passes each frame through.
        assert_eq!(run.push(vec![9.0, 9.0], 1), vec![9.0, 9.0]);
    }

    /// Runs of two novel actions whose single frames overlap: pooled over each run, their
    /// pseudo-classes come out purer, and only if a known frame between runs ends the run.
    #[test]
    fn pooling_over_the_run_separates_actions_whose_frames_overlap() {
        use rand_distr::{Distribution, Normal};
        let purity = |pool: usize, end_runs: bool| -> f64 {
            let cfg = ClusterConfig {
                m: ClusterM::Fixed(2),
                pool,
                ..ClusterConfig::default()
            };
            let mut c = Clusterer::new(&cfg, 4, None).unwrap();
            let mut rng = StdRng::seed_from_u64(3);
            let noise = Normal::new(0.0f32, 2.0).unwrap();
            let mut table = [[0usize; 2]; 2];
            for run in 0..40 {
                let class = (run * 7 / 3) % 2;
                let centre = if class == 0 { -1.0 } else { 1.0 };
                for _ in 0..60 {
                    let f: Vec<f32> = (0..4)
                        .map(|d| (if d == 0 { centre } else { 0.0 }) + noise.sample(&mut rng))
                        .collect();
                    let j = c.assign(&f).unwrap();
                    table[class][j] += 1;
                }
                if end_runs {
                    c.end_run();
                }
            }
            let best = (table[0][0] + table[1][1]).max(table[0][1] + table[1][0]);
            best as f64 / (40 * 60) as f64
        };
        let alone = purity(1, true);
        let pooled = purity(30, true);
        let unbroken = purity(30, false);
        assert!(alone < 0.75, "single frames: {alone}");
        assert!(pooled > 0.9, "pooled: {pooled} (single frames {alone})");
        // Without the run ending, the first frames of each run inherit the last one's mean.
        assert!(unbroken < pooled, "unbroken {unbroken}, pooled {pooled}");
    }
}
