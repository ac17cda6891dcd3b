//! Novelty scores on the decoder features, and their calibration.
//!
//! [`FeatureStats`] holds eval-mode statistics of `feat` (the decoder map averaged over
//! nodes) measured at the frame positions the online [`crate::stream::Pipeline`] decides:
//! per-class means, the whitening map of the shared (pooled within-class) covariance, and a
//! bounded, evenly spaced subsample of L2-normalised training features for k-NN. A model file
//! stores them as `novelty.*` tensors and describes them in [`FeatureStatsInfo`].
//!
//! [`Novelty`] is the one scoring rule every consumer (node, replay, evaluation) goes through:
//! a [`NoveltyDetector`] (score kind and threshold) plus the statistics the kind needs.
//!
//! Scores can be normalised per predicted class ([`ScoreNorm`]): a frame's score minus the mean
//! of that score over the validation known frames the model gave the same class, divided by
//! their standard deviation. Some known classes are uncertain by nature (short transitions such
//! as lift and place), others confident; one global threshold then flags the former's own
//! frames and misses novel frames that land in the latter. Normalised, every class keeps about
//! the same share of its frames known at one threshold.
//!
//! [`calibrate`] fits the statistics on training frames, calibrates a threshold for every score
//! on validation in-distribution frames, and picks the default score on validation. Validation
//! has no novel classes, so the choice uses *held-out known classes*: for each known class h,
//! h is removed from what the scores know (its logit from the softmax / energy, its mean and
//! scatter from the Mahalanobis statistics, its samples from the k-NN bank) and the score's
//! AUROC of telling h's validation frames from the others' is measured. The network itself
//! saw h in training, which favours no score family over another: each loses exactly its own
//! knowledge of h. The default is the fallback score (the paper's `max_softmax` unless
//! configured otherwise) unless another score's mean AUROC beats it by at least
//! [`SELECTION_MARGIN`] points.

use std::collections::HashMap;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::openworld::{score_frame, FrameScore, NoveltyDetector, ScoreKind};

/// Neighbour whose distance is the k-NN score, when nothing else is configured.
pub const DEFAULT_KNN_K: usize = 10;
/// Training features kept for k-NN at most.
pub const DEFAULT_BANK_SIZE: usize = 2048;
/// Ridge added to the shared covariance, relative to its mean diagonal: decoder features pass
/// a ReLU, so some channels are (nearly) constant and the plain estimate is singular.
pub const DEFAULT_RIDGE: f64 = 1e-3;
/// AUROC points by which a score must beat the fallback to become the default.
pub const SELECTION_MARGIN: f64 = 2.0;
/// Validation frames the held-out-class selection scores at most (evenly spaced).
pub const SELECTION_MAX_FRAMES: usize = 8000;

const MEANS: &str = "novelty.means";
const WHITEN: &str = "novelty.whiten";
const BANK: &str = "novelty.bank";
const SPREAD: &str = "novelty.spread";
/// Prefix of the per-class score normalisation tensors, `[2, K]` (mean, scale) per score.
const CLASS_NORM: &str = "novelty.class_norm.";
/// Prior weight, in frames, of the global mean and variance in a class's normalisation: a
/// class the model predicted on few validation frames is normalised mostly like all frames.
pub const CLASS_NORM_PRIOR_FRAMES: f64 = 50.0;
/// Quantile of the known frames' whitened distance to their class mean that
/// [`FeatureStats::spread`] measures.
pub const SPREAD_QUANTILE: f64 = 0.9;

/// Whether a tensor name belongs to the feature statistics.
pub fn is_stats_tensor(name: &str) -> bool {
    name.starts_with("novelty.")
}

/// Feature statistics for the feature-based scores (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureStats {
    dim: usize,
    /// Class means `[K, D]`.
    means: Vec<f32>,
    /// `L⁻¹` for the Cholesky factor `L` of the shared covariance, `[D, D]` row-major.
    whiten: Vec<f32>,
    /// Whitened class means `[K, D]`.
    wmeans: Vec<f32>,
    /// Unit-norm training features `[M, D]`.
    bank: Vec<f32>,
    knn_k: usize,
    /// Measured [`FeatureStats::spread`]; `None` in model files calibrated before it existed.
    spread: Option<f32>,
    /// Per-class normalisation of the scores that have one.
    norms: Vec<ScoreNorm>,
}

/// The normalisation of one score per predicted class (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct ScoreNorm {
    pub kind: ScoreKind,
    /// Per model class: the score's mean over the validation known frames predicted as it.
    pub mean: Vec<f32>,
    /// Per model class: their standard deviation (shrunk toward the pooled within-class one).
    pub scale: Vec<f32>,
}

impl ScoreNorm {
    /// Fits the normalisation of `kind` on `(predicted class, raw score)` pairs of known
    /// frames, over `k` classes. Each class's mean is shrunk toward the global mean and its
    /// variance toward the pooled within-class variance, with [`CLASS_NORM_PRIOR_FRAMES`] of
    /// weight. `None` without a finite score.
    pub fn fit(kind: ScoreKind, k: usize, scored: &[(usize, f32)]) -> Option<Self> {
        let finite: Vec<(usize, f64)> = scored
            .iter()
            .filter(|(c, s)| s.is_finite() && *c < k)
            .map(|&(c, s)| (c, s as f64))
            .collect();
        if finite.is_empty() {
            return None;
        }
        let n = finite.len() as f64;
        let mu = finite.iter().map(|p| p.1).sum::<f64>() / n;
        let var = finite.iter().map(|p| (p.1 - mu).powi(2)).sum::<f64>() / n;
        // A floor keeps a constant score (a dead model) from dividing by zero.
        let floor = (var * 1e-6).max(1e-12);
        let (mut cnt, mut sum) = (vec![0f64; k], vec![0f64; k]);
        for &(c, v) in &finite {
            cnt[c] += 1.0;
            sum[c] += v;
        }
        // The prior of a class's spread is the pooled within-class one: the global variance
        // also holds the spread between the class means, which is what is normalised away.
        let raw_mean: Vec<f64> = (0..k).map(|c| sum[c] / cnt[c].max(1.0)).collect();
        let within = finite
            .iter()
            .map(|&(c, v)| (v - raw_mean[c]).powi(2))
            .sum::<f64>()
            / n;
        let p = CLASS_NORM_PRIOR_FRAMES;
        let mean: Vec<f64> = (0..k).map(|c| (sum[c] + p * mu) / (cnt[c] + p)).collect();
        let mut sq = vec![0f64; k];
        for &(c, v) in &finite {
            sq[c] += (v - mean[c]).powi(2);
        }
        let scale = (0..k)
            .map(|c| {
                let v = (sq[c] + p * within) / (cnt[c] + p);
                v.max(floor).sqrt() as f32
            })
            .collect();
        Some(ScoreNorm {
            kind,
            mean: mean.into_iter().map(|m| m as f32).collect(),
            scale,
        })
    }

    /// The normalised score of a frame predicted as `class`; unchanged past the classes.
    pub fn apply(&self, class: usize, score: f32) -> f32 {
        match (self.mean.get(class), self.scale.get(class)) {
            (Some(m), Some(s)) => (score - m) / s,
            _ => score,
        }
    }

    /// The normalised novelty of a scored frame. A frame without a finite logit (confidence
    /// 0, see `score_frame`) stays novel whatever the threshold: its sentinel score means
    /// nothing in normalised units.
    pub fn normalise(&self, s: &FrameScore) -> f32 {
        if s.known_confidence == 0.0 {
            f32::INFINITY
        } else {
            self.apply(s.class, s.novelty)
        }
    }

    /// With `on`, the normalisation of `kind` fitted on the frames of `raw` that `fit` selects
    /// (`k` classes), and every frame of `raw` normalised by it; otherwise the raw scores.
    fn fit_and_apply(
        on: bool,
        kind: ScoreKind,
        k: usize,
        raw: &[FrameScore],
        fit: impl Fn(usize) -> bool,
    ) -> (Option<Self>, Vec<f32>) {
        let norm = on
            .then(|| {
                let known: Vec<(usize, f32)> = raw
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| fit(*i))
                    .map(|(_, f)| (f.class, f.novelty))
                    .collect();
                Self::fit(kind, k, &known)
            })
            .flatten();
        let scores = raw
            .iter()
            .map(|f| norm.as_ref().map_or(f.novelty, |n| n.normalise(f)))
            .collect();
        (norm, scores)
    }
}

impl FeatureStats {
    /// Feature dimension D.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of class means.
    pub fn num_classes(&self) -> usize {
        self.means.len() / self.dim
    }

    /// Stored k-NN features.
    pub fn bank_len(&self) -> usize {
        self.bank.len() / self.dim
    }

    /// The k of the k-NN score.
    pub fn knn_k(&self) -> usize {
        self.knn_k
    }

    /// Class means `[K, D]`, row-major.
    pub fn means(&self) -> &[f32] {
        &self.means
    }

    /// How far the known classes' own frames lie from their class means in the whitened
    /// space: the [`SPREAD_QUANTILE`] quantile of the validation frames' distances, as
    /// measured at calibration. Files without the measurement give the same quantile of a
    /// Gaussian class (`√χ²_D`), which is what whitening makes of one.
    pub fn spread(&self) -> f64 {
        match self.spread {
            Some(s) => s as f64,
            None => chi_quantile(self.dim, SPREAD_QUANTILE),
        }
    }

    /// Whether [`FeatureStats::spread`] was measured (rather than assumed Gaussian).
    pub fn spread_measured(&self) -> bool {
        self.spread.is_some()
    }

    /// The per-class normalisation of `kind`, when the statistics have one.
    pub fn norm(&self, kind: ScoreKind) -> Option<&ScoreNorm> {
        self.norms.iter().find(|n| n.kind == kind)
    }

    /// The scores normalised per predicted class.
    pub fn normalised_scores(&self) -> Vec<ScoreKind> {
        self.norms.iter().map(|n| n.kind).collect()
    }

    /// Normalises `kind` per predicted class with `norm` from now on (replacing any earlier).
    pub fn set_norm(&mut self, norm: ScoreNorm) {
        self.norms.retain(|n| n.kind != norm.kind);
        self.norms.push(norm);
    }

    /// The feature in the space where the shared covariance is the identity (`L⁻¹ x`), where
    /// one unit is one standard deviation of a known class; zeros for the wrong length.
    pub fn whiten(&self, feat: &[f32]) -> Vec<f32> {
        if feat.len() != self.dim {
            return vec![0.0; self.dim];
        }
        self.whitened(feat).into_iter().map(|v| v as f32).collect()
    }

    /// Whitened class means `[K, D]`.
    pub fn whitened_means(&self) -> &[f32] {
        &self.wmeans
    }

    fn whitened(&self, feat: &[f32]) -> Vec<f64> {
        let d = self.dim;
        (0..d)
            .map(|i| {
                // L⁻¹ is lower triangular.
                self.whiten[i * d..i * d + i + 1]
                    .iter()
                    .zip(feat)
                    .map(|(&w, &x)| w as f64 * x as f64)
                    .sum()
            })
            .collect()
    }

    /// Squared Mahalanobis distance to the nearest class mean; NaN for a feature of the
    /// wrong length.
    pub fn mahalanobis(&self, feat: &[f32]) -> f32 {
        if feat.len() != self.dim {
            return f32::NAN;
        }
        let z = self.whitened(feat);
        (0..self.wmeans.len() / self.dim)
            .map(|j| self.whitened_distance2(&z, j))
            .fold(f64::INFINITY, f64::min) as f32
    }

    /// Squared distance of a whitened feature `z` to the whitened mean of class `j`.
    fn whitened_distance2(&self, z: &[f64], j: usize) -> f64 {
        z.iter()
            .zip(&self.wmeans[j * self.dim..(j + 1) * self.dim])
            .map(|(&a, &b)| (a - b as f64).powi(2))
            .sum()
    }

    /// Euclidean distance of the unit-norm feature to its k-th nearest bank feature; NaN for
    /// a feature of the wrong length.
    pub fn knn(&self, feat: &[f32]) -> f32 {
        if feat.len() != self.dim || self.bank.is_empty() {
            return f32::NAN;
        }
        let z = unit(feat);
        let mut d: Vec<f32> = self
            .bank
            .chunks_exact(self.dim)
            .map(|b| z.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>())
            .collect();
        let k = self.knn_k.clamp(1, d.len()) - 1;
        let (_, kth, _) = d.select_nth_unstable_by(k, f32::total_cmp);
        kth.max(0.0).sqrt()
    }

    /// The statistics as named tensors for a model file.
    pub fn tensors(&self) -> Result<Vec<(String, Tensor)>> {
        let (k, d, m) = (self.num_classes(), self.dim, self.bank_len());
        let dev = Device::Cpu;
        let spread = self
            .spread
            .map(|s| Tensor::from_vec(vec![s], 1, &dev).map(|t| (SPREAD.to_string(), t)))
            .transpose()?;
        let norms = self
            .norms
            .iter()
            .map(|n| {
                let v: Vec<f32> = n.mean.iter().chain(&n.scale).copied().collect();
                let t = Tensor::from_vec(v, (2, n.mean.len()), &dev)?;
                Ok((format!("{CLASS_NORM}{}", n.kind.name()), t))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(spread
            .into_iter()
            .chain(norms)
            .chain([
                (
                    MEANS.into(),
                    Tensor::from_vec(self.means.clone(), (k, d), &dev)?,
                ),
                (
                    WHITEN.into(),
                    Tensor::from_vec(self.whiten.clone(), (d, d), &dev)?,
                ),
                (
                    BANK.into(),
                    Tensor::from_vec(self.bank.clone(), (m, d), &dev)?,
                ),
            ])
            .collect())
    }

    /// Reads the statistics back from a model file's tensors.
    pub fn from_tensors(tensors: &HashMap<String, Tensor>, knn_k: usize) -> Result<Self> {
        let get = |name: &str| -> Result<Tensor> {
            tensors
                .get(name)
                .cloned()
                .ok_or_else(|| Error::Input(format!("feature statistics: no tensor `{name}`")))
        };
        let (means, whiten, bank) = (get(MEANS)?, get(WHITEN)?, get(BANK)?);
        let (k, d) = means.dims2()?;
        let (_, d2) = bank.dims2()?;
        if whiten.dims2()? != (d, d) || d2 != d || d == 0 || k == 0 {
            return Err(Error::Input(format!(
                "feature statistics of inconsistent shapes: means {:?}, whiten {:?}, bank {:?}",
                means.dims(),
                whiten.dims(),
                bank.dims()
            )));
        }
        let flat = |t: Tensor| -> Result<Vec<f32>> {
            Ok(t.to_dtype(candle_core::DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?)
        };
        let (means, whiten, bank) = (flat(means)?, flat(whiten)?, flat(bank)?);
        if means
            .iter()
            .chain(&whiten)
            .chain(&bank)
            .any(|v| !v.is_finite())
        {
            return Err(Error::Input("non-finite feature statistics".into()));
        }
        let mut s = Self::assemble(d, means, whiten, bank, knn_k);
        if let Some(t) = tensors.get(SPREAD) {
            let v = flat(t.clone())?;
            match v.as_slice() {
                [x] if x.is_finite() && *x > 0.0 => s.spread = Some(*x),
                _ => {
                    return Err(Error::Input(format!(
                        "feature statistics: `{SPREAD}` must be one positive number, got {v:?}"
                    )))
                }
            }
        }
        for kind in ScoreKind::ALL {
            let name = format!("{CLASS_NORM}{}", kind.name());
            let Some(t) = tensors.get(&name) else {
                continue;
            };
            // One column per model class (classes without training frames included, which
            // the means leave out).
            let dims = t.dims().to_vec();
            let bad = |why: String| Error::Input(format!("feature statistics: `{name}` {why}"));
            if dims.len() != 2 || dims[0] != 2 || dims[1] == 0 {
                return Err(bad(format!(
                    "must be [2, classes] (means, scales), got {dims:?}"
                )));
            }
            let v = flat(t.clone()).map_err(|e| bad(format!("is unreadable: {e}")))?;
            let n = v.len() / 2;
            if v.iter().any(|x| !x.is_finite()) {
                return Err(bad("holds a non-finite value".into()));
            }
            if v[n..].iter().any(|&x| x <= 0.0) {
                return Err(bad("holds a scale that is not positive".into()));
            }
            s.norms.push(ScoreNorm {
                kind,
                mean: v[..n].to_vec(),
                scale: v[n..].to_vec(),
            });
        }
        Ok(s)
    }

    fn assemble(
        dim: usize,
        means: Vec<f32>,
        whiten: Vec<f32>,
        bank: Vec<f32>,
        knn_k: usize,
    ) -> Self {
        let mut s = FeatureStats {
            dim,
            means,
            whiten,
            wmeans: Vec::new(),
            bank,
            knn_k: knn_k.max(1),
            spread: None,
            norms: Vec::new(),
        };
        s.wmeans = s
            .means
            .chunks_exact(dim)
            .flat_map(|m| s.whitened(m).into_iter().map(|v| v as f32))
            .collect();
        s
    }
}

/// The `q` quantile of a χ distribution with `d` degrees of freedom (the norm of a standard
/// Gaussian vector): the square root of the χ² quantile (statrs).
pub fn chi_quantile(d: usize, q: f64) -> f64 {
    use statrs::distribution::{ChiSquared, ContinuousCDF};
    let q = q.clamp(1e-12, 1.0 - 1e-12);
    // d ≥ 1 is a valid number of degrees of freedom, so the constructor cannot fail.
    ChiSquared::new(d.max(1) as f64)
        .map(|c| c.inverse_cdf(q).max(0.0).sqrt())
        .unwrap_or(0.0)
}

/// The measured spread: the [`SPREAD_QUANTILE`] quantile of the frames' whitened distance
/// to their own class mean.
/// `present[j]` is the class of mean `j`.
fn measure_spread(
    stats: &FeatureStats,
    frames: &Frames,
    dim: usize,
    present: &[usize],
) -> Option<f32> {
    let mut d: Vec<f64> = frames
        .labels
        .iter()
        .enumerate()
        .filter_map(|(i, &y)| Some((i, present.iter().position(|&c| c == y)?)))
        .map(|(i, y)| {
            let z = stats.whitened(&frames.feats[i * dim..(i + 1) * dim]);
            stats.whitened_distance2(&z, y).sqrt()
        })
        .collect();
    if d.is_empty() {
        return None;
    }
    d.sort_by(f64::total_cmp);
    let i = ((d.len() - 1) as f64 * SPREAD_QUANTILE).round() as usize;
    let s = d[i] as f32;
    (s.is_finite() && s > 0.0).then_some(s)
}

fn unit(x: &[f32]) -> Vec<f32> {
    let n = x.iter().map(|v| v * v).sum::<f32>().sqrt();
    if n > 0.0 {
        x.iter().map(|v| v / n).collect()
    } else {
        vec![0.0; x.len()]
    }
}

/// What a model file says about its feature statistics (metadata next to the tensors).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeatureStatsInfo {
    /// Feature dimension.
    pub dim: usize,
    /// Training frames per class behind the means and the covariance (model class order).
    pub frames_per_class: Vec<usize>,
    /// Training features stored for k-NN.
    pub bank: usize,
    /// The k of the k-NN score.
    pub knn_k: usize,
    /// Ridge on the shared covariance, relative to its mean diagonal.
    pub ridge: f64,
    /// Pipeline window, hop and lookahead whose decided frames were measured.
    pub window: usize,
    pub hop: usize,
    pub lookahead: usize,
    /// The pipeline's `novelty_pool` the thresholds were measured at (0 = frame scores).
    #[serde(default)]
    pub novelty_pool: usize,
}

/// Held-out-class validation figure of one score.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScoreAuroc {
    pub score: ScoreKind,
    /// Mean over held-out classes of the AUROC (percent) of telling the held-out class's
    /// validation frames from the other classes' frames.
    pub auroc: f64,
}

/// How the default score was chosen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScoreSelection {
    /// The score chosen as default.
    pub chosen: ScoreKind,
    /// The score kept unless another beats it by `margin`.
    pub fallback: ScoreKind,
    /// AUROC points needed to replace the fallback.
    pub margin: f64,
    /// Classes held out one at a time (model class indices).
    pub held_out: Vec<usize>,
    /// Validation frames scored per held-out class.
    pub frames: usize,
    /// Every score's figure.
    pub aurocs: Vec<ScoreAuroc>,
}

/// The scoring rule in effect: a detector and the feature statistics its score may need.
#[derive(Debug, Clone)]
pub struct Novelty {
    detector: NoveltyDetector,
    stats: Option<Arc<FeatureStats>>,
}

impl Novelty {
    /// A rule for `detector`; a feature-based score without statistics is an error.
    pub fn new(detector: NoveltyDetector, stats: Option<Arc<FeatureStats>>) -> Result<Self> {
        if detector.kind.needs_features() && stats.is_none() {
            return Err(Error::Config(format!(
                "novelty score `{}` needs feature statistics, and the model has none (add them \
                 with `owas calibrate`)",
                detector.kind.name()
            )));
        }
        Ok(Novelty { detector, stats })
    }

    /// The detector (score kind and threshold).
    pub fn detector(&self) -> &NoveltyDetector {
        &self.detector
    }

    /// Changes the threshold (a live parameter of the node); the score kind stays.
    pub fn set_threshold(&mut self, threshold: f32) {
        self.detector.threshold = threshold;
    }

    /// The feature statistics, when the model has them.
    pub fn stats(&self) -> Option<&FeatureStats> {
        self.stats.as_deref()
    }

    /// The feature statistics as a shared handle (the clusterer whitens with them too).
    pub fn shared_stats(&self) -> Option<Arc<FeatureStats>> {
        self.stats.clone()
    }

    /// Scores one frame: class and confidence from the logits, novelty by the detector's kind.
    pub fn score(&self, logits: &[f32], feat: &[f32]) -> FrameScore {
        score_with(self.detector.kind, logits, feat, self.stats.as_deref())
    }

    /// Whether the frame counts as novel.
    pub fn is_novel(&self, s: &FrameScore) -> bool {
        self.detector.is_novel(s)
    }
}

/// Scores one frame under `kind`, normalised per predicted class when `stats` carry a
/// normalisation of `kind`; a feature score without statistics gives NaN novelty.
pub fn score_with(
    kind: ScoreKind,
    logits: &[f32],
    feat: &[f32],
    stats: Option<&FeatureStats>,
) -> FrameScore {
    let mut s = score_frame(logits, kind);
    match (kind, stats) {
        (ScoreKind::Mahalanobis, Some(st)) => s.novelty = st.mahalanobis(feat),
        (ScoreKind::Knn, Some(st)) => s.novelty = st.knn(feat),
        _ => {}
    }
    if let Some(norm) = stats.and_then(|st| st.norm(kind)) {
        s.novelty = norm.normalise(&s);
    }
    s
}

/// Every frame of `val` scored under `kind` with `stats`.
fn frame_scores(kind: ScoreKind, stats: &FeatureStats, val: &Frames, k: usize) -> Vec<FrameScore> {
    let dim = stats.dim();
    (0..val.len())
        .map(|i| {
            score_with(
                kind,
                &val.logits[i * k..(i + 1) * k],
                &val.feats[i * dim..(i + 1) * dim],
                Some(stats),
            )
        })
        .collect()
}

/// Labelled frames for calibration: features `[n, D]`, logits `[n, K]`, model classes.
#[derive(Debug, Clone, Default)]
pub struct Frames {
    pub feats: Vec<f32>,
    pub logits: Vec<f32>,
    pub labels: Vec<usize>,
}

impl Frames {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// True without frames.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    fn check(&self, dim: usize, k: usize, what: &str) -> Result<()> {
        let n = self.len();
        if self.feats.len() != n * dim || self.logits.len() != n * k {
            return Err(Error::Input(format!(
                "{what}: {} feature values and {} logits for {n} frames of dimension {dim} and \
                 {k} classes",
                self.feats.len(),
                self.logits.len()
            )));
        }
        if let Some(y) = self.labels.iter().find(|&&y| y >= k) {
            return Err(Error::Input(format!("{what}: class {y} of {k}")));
        }
        if self
            .feats
            .iter()
            .chain(&self.logits)
            .any(|v| !v.is_finite())
        {
            return Err(Error::Input(format!("{what}: non-finite feature or logit")));
        }
        Ok(())
    }
}

/// Settings of [`calibrate`].
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationOptions {
    /// Share of validation ID frames every threshold keeps known.
    pub target_id_recall: f64,
    /// Default score unless another separates held-out classes clearly better.
    pub fallback: ScoreKind,
    /// k-NN bank size at most.
    pub bank: usize,
    /// The k of the k-NN score.
    pub knn_k: usize,
    /// Covariance ridge (relative).
    pub ridge: f64,
    /// Normalise every score per predicted class ([`ScoreNorm`]) before its threshold is set.
    pub class_norm: bool,
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        CalibrationOptions {
            target_id_recall: crate::openworld::DEFAULT_TARGET_ID_RECALL,
            fallback: ScoreKind::MaxSoftmax,
            bank: DEFAULT_BANK_SIZE,
            knn_k: DEFAULT_KNN_K,
            ridge: DEFAULT_RIDGE,
            class_norm: true,
        }
    }
}

/// What [`calibrate`] produced.
#[derive(Debug, Clone)]
pub struct Calibration {
    pub stats: FeatureStats,
    /// Per-class training frame counts, bank size, k and ridge (the pipeline regime is left
    /// for the caller to fill in).
    pub info: FeatureStatsInfo,
    /// A threshold for every score at the target recall.
    pub thresholds: Vec<NoveltyDetector>,
    pub selection: ScoreSelection,
    /// The default detector: the chosen score with its threshold.
    pub default: NoveltyDetector,
}

/// Per-class moments of training features, from which statistics without any one class
/// follow without another pass over the data.
struct Moments {
    dim: usize,
    counts: Vec<usize>,
    sums: Vec<Vec<f64>>,
    /// Σ f fᵀ per class.
    outer: Vec<DMatrix<f64>>,
}

impl Moments {
    fn new(frames: &Frames, k: usize, dim: usize) -> Self {
        let mut by_class: Vec<Vec<usize>> = vec![Vec::new(); k];
        for (i, &y) in frames.labels.iter().enumerate() {
            by_class[y].push(i);
        }
        let mut m = Moments {
            dim,
            counts: by_class.iter().map(Vec::len).collect(),
            sums: Vec::with_capacity(k),
            outer: Vec::with_capacity(k),
        };
        for idx in &by_class {
            let x = DMatrix::<f64>::from_fn(idx.len(), dim, |r, c| {
                frames.feats[idx[r] * dim + c] as f64
            });
            m.sums
                .push((0..dim).map(|c| x.column(c).iter().sum()).collect());
            m.outer.push(x.transpose() * &x);
        }
        m
    }

    /// Means of the kept classes and the whitening map of their pooled covariance.
    fn fit(&self, keep: &[usize], ridge: f64) -> Result<(Vec<f32>, Vec<f32>)> {
        let d = self.dim;
        let mut scatter = DMatrix::<f64>::zeros(d, d);
        let mut means = Vec::with_capacity(keep.len() * d);
        let mut n = 0usize;
        for &c in keep {
            let nc = self.counts[c];
            if nc == 0 {
                return Err(Error::Input(format!("no training frame of class {c}")));
            }
            let mu: Vec<f64> = self.sums[c].iter().map(|s| s / nc as f64).collect();
            let mu_v = nalgebra::DVector::from_vec(mu.clone());
            scatter += &self.outer[c] - (&mu_v * mu_v.transpose()) * nc as f64;
            means.extend(mu.iter().map(|&v| v as f32));
            n += nc;
        }
        let dof = n.saturating_sub(keep.len()).max(1) as f64;
        let mut cov = scatter / dof;
        let mean_diag = cov.diagonal().iter().sum::<f64>() / d as f64;
        // A floor keeps an all-constant feature map (a dead model) invertible too.
        let lambda = ridge * mean_diag.max(0.0) + 1e-12;
        for i in 0..d {
            cov[(i, i)] += lambda;
        }
        let chol = cov.cholesky().ok_or_else(|| {
            Error::Other("shared feature covariance is not positive definite".into())
        })?;
        let l_inv = chol
            .l()
            .solve_lower_triangular(&DMatrix::<f64>::identity(d, d))
            .ok_or_else(|| Error::Other("singular Cholesky factor".into()))?;
        let whiten = (0..d)
            .flat_map(|r| (0..d).map(move |c| (r, c)))
            .map(|(r, c)| l_inv[(r, c)] as f32)
            .collect();
        Ok((means, whiten))
    }
}

/// Evenly spaced unit-norm training features with their classes, at most `max` of them.
fn bank_of(frames: &Frames, dim: usize, max: usize) -> (Vec<f32>, Vec<usize>) {
    let n = frames.len();
    let m = n.min(max.max(1));
    let mut bank = Vec::with_capacity(m * dim);
    let mut labels = Vec::with_capacity(m);
    for j in 0..m {
        let i = j * n / m;
        bank.extend(unit(&frames.feats[i * dim..(i + 1) * dim]));
        labels.push(frames.labels[i]);
    }
    (bank, labels)
}

/// Fits the statistics on `train`, calibrates a threshold per score on `val` and picks the
/// default score (see the module docs). Both sets are frames as the pipeline decides them.
pub fn calibrate(
    train: &Frames,
    val: &Frames,
    dim: usize,
    k: usize,
    opts: &CalibrationOptions,
) -> Result<Calibration> {
    train.check(dim, k, "training frames")?;
    val.check(dim, k, "validation frames")?;
    if train.is_empty() || val.is_empty() {
        return Err(Error::Input(format!(
            "calibration needs training and validation frames ({} and {})",
            train.len(),
            val.len()
        )));
    }
    let moments = Moments::new(train, k, dim);
    let present: Vec<usize> = (0..k).filter(|&c| moments.counts[c] > 0).collect();
    if present.len() < k {
        tracing::warn!(
            missing = k - present.len(),
            "some classes have no training frame: the feature scores measure distance to the others"
        );
    }
    let (means, whiten) = moments.fit(&present, opts.ridge)?;
    let (bank, bank_labels) = bank_of(train, dim, opts.bank);
    let mut stats = FeatureStats::assemble(dim, means, whiten, bank.clone(), opts.knn_k);
    // Measured on validation, not on the frames the means came from, as the novel frames the
    // clusterer will see were not fitted either.
    stats.spread = measure_spread(&stats, val, dim, &present);

    // Thresholds on every validation ID frame, full statistics, each score normalised (with
    // `class_norm`) by moments of the same frames' raw scores, which are computed once.
    let mut thresholds = Vec::with_capacity(ScoreKind::ALL.len());
    for kind in ScoreKind::ALL {
        let raw = frame_scores(kind, &stats, val, k);
        let (norm, scores) = ScoreNorm::fit_and_apply(opts.class_norm, kind, k, &raw, |_| true);
        if let Some(norm) = norm {
            stats.set_norm(norm);
        }
        thresholds.push(NoveltyDetector::calibrate(
            kind,
            &scores,
            opts.target_id_recall,
        )?);
    }

    let selection = select(&moments, &present, val, &bank, &bank_labels, dim, k, opts)?;
    let default = thresholds
        .iter()
        .find(|d| d.kind == selection.chosen)
        .cloned()
        .ok_or_else(|| Error::Other("chosen score has no threshold".into()))?;
    let info = FeatureStatsInfo {
        dim,
        frames_per_class: moments.counts.clone(),
        bank: stats.bank_len(),
        knn_k: stats.knn_k(),
        ridge: opts.ridge,
        window: 0,
        hop: 0,
        lookahead: 0,
        novelty_pool: 0,
    };
    Ok(Calibration {
        stats,
        info,
        thresholds,
        selection,
        default,
    })
}

/// A threshold for every score that keeps `recall` of the ID frames `val` known, under
/// `stats` (the offline protocol's thresholds come from here too, on its own frames).
pub fn thresholds_on(
    stats: &FeatureStats,
    val: &Frames,
    k: usize,
    recall: f64,
) -> Result<Vec<NoveltyDetector>> {
    val.check(stats.dim(), k, "validation frames")?;
    ScoreKind::ALL
        .into_iter()
        .map(|kind| {
            let scores: Vec<f32> = frame_scores(kind, stats, val, k)
                .iter()
                .map(|s| s.novelty)
                .collect();
            NoveltyDetector::calibrate(kind, &scores, recall)
        })
        .collect()
}

#[allow(clippy::too_many_arguments)]
fn select(
    moments: &Moments,
    present: &[usize],
    val: &Frames,
    bank: &[f32],
    bank_labels: &[usize],
    dim: usize,
    k: usize,
    opts: &CalibrationOptions,
) -> Result<ScoreSelection> {
    let n = val.len();
    let m = n.min(SELECTION_MAX_FRAMES);
    let rows: Vec<usize> = (0..m).map(|j| j * n / m).collect();
    let mut sums = vec![0f64; ScoreKind::ALL.len()];
    let mut held_out = Vec::new();
    for &h in present {
        let pos: Vec<bool> = rows.iter().map(|&i| val.labels[i] == h).collect();
        let npos = pos.iter().filter(|&&p| p).count();
        if npos == 0 || npos == pos.len() || present.len() < 2 {
            continue;
        }
        let keep: Vec<usize> = present.iter().copied().filter(|&c| c != h).collect();
        let (means, whiten) = moments.fit(&keep, opts.ridge)?;
        let (b, _): (Vec<&[f32]>, Vec<usize>) = bank
            .chunks_exact(dim)
            .zip(bank_labels)
            .filter(|(_, &y)| y != h)
            .map(|(row, &y)| (row, y))
            .unzip();
        if b.is_empty() {
            continue;
        }
        let stats = FeatureStats::assemble(dim, means, whiten, b.concat(), opts.knn_k);
        let logit_keep: Vec<usize> = (0..k).filter(|&c| c != h).collect();
        for (s, kind) in ScoreKind::ALL.into_iter().enumerate() {
            let raw: Vec<FrameScore> = rows
                .iter()
                .map(|&i| {
                    let row = &val.logits[i * k..(i + 1) * k];
                    let lg: Vec<f32> = logit_keep.iter().map(|&c| row[c]).collect();
                    score_with(kind, &lg, &val.feats[i * dim..(i + 1) * dim], Some(&stats))
                })
                .collect();
            // Normalised as calibration will normalise it, from the kept classes' frames
            // only: the held-out class is as unknown to the normalisation as to the score.
            let (_, scores) =
                ScoreNorm::fit_and_apply(opts.class_norm, kind, k - 1, &raw, |i| !pos[i]);
            sums[s] += crate::metrics::auroc(&pos, &scores)?;
        }
        held_out.push(h);
    }
    let aurocs: Vec<ScoreAuroc> = ScoreKind::ALL
        .into_iter()
        .zip(&sums)
        .map(|(score, &s)| ScoreAuroc {
            score,
            auroc: if held_out.is_empty() {
                f64::NAN
            } else {
                s / held_out.len() as f64
            },
        })
        .collect();
    let of = |kind: ScoreKind| {
        aurocs
            .iter()
            .find(|a| a.score == kind)
            .map_or(f64::NAN, |a| a.auroc)
    };
    let base = of(opts.fallback);
    let best = aurocs
        .iter()
        .filter(|a| a.auroc.is_finite())
        .max_by(|a, b| a.auroc.total_cmp(&b.auroc));
    let chosen = match best {
        Some(b) if b.score != opts.fallback && b.auroc >= base + SELECTION_MARGIN => b.score,
        _ => opts.fallback,
    };
    tracing::info!(
        chosen = chosen.name(),
        held_out = held_out.len(),
        "novelty score chosen on validation: {}",
        aurocs
            .iter()
            .map(|a| format!("{} {:.2}", a.score.name(), a.auroc))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(ScoreSelection {
        chosen,
        fallback: opts.fallback,
        margin: SELECTION_MARGIN,
        held_out,
        frames: m,
        aurocs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two well separated Gaussian classes in 3-D.
    fn frames(n: usize, seed: u64) -> Frames {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let g = Normal::new(0.0f32, 1.0).unwrap();
        let mut f = Frames::default();
        for i in 0..n {
            let c = i % 2;
            let mu = if c == 0 {
                [5.0, 0.0, 0.0]
            } else {
                [0.0, 5.0, 0.0]
            };
            for m in mu {
                f.feats.push(m + g.sample(&mut rng));
            }
            f.logits
                .extend(if c == 0 { [3.0, -3.0] } else { [-3.0, 3.0] });
            f.labels.push(c);
        }
        f
    }

    #[test]
    fn mahalanobis_and_knn_grow_away_from_the_data() {
        let train = frames(400, 1);
        let val = frames(200, 2);
        let cal = calibrate(&train, &val, 3, 2, &CalibrationOptions::default()).unwrap();
        let s = &cal.stats;
        let near = s.mahalanobis(&[5.0, 0.0, 0.0]);
        let far = s.mahalanobis(&[5.0, 0.0, 9.0]);
        assert!(near < 1.0 && far > 50.0, "{near} {far}");
        assert!(s.knn(&[5.0, 0.1, 0.0]) < s.knn(&[0.0, 0.0, 5.0]));
        assert_eq!(cal.thresholds.len(), ScoreKind::ALL.len());
        // Round trip through tensors.
        let t: HashMap<String, Tensor> = s.tensors().unwrap().into_iter().collect();
        let back = FeatureStats::from_tensors(&t, s.knn_k()).unwrap();
        assert_eq!(&back, s);
        assert!(s.mahalanobis(&[1.0]).is_nan());
    }

    #[test]
    fn class_norm_equalises_what_each_predicted_class_keeps_known() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        // Class 0 is confident (scores near -6), class 1 uncertain (near -3, wider); class 2
        // is predicted on 5 frames only.
        let g = Normal::new(0.0f32, 1.0).unwrap();
        let mut scored: Vec<(usize, f32)> = Vec::new();
        for i in 0..4000 {
            let c = i % 2;
            let s = if c == 0 {
                -6.0 + 0.3 * g.sample(&mut rng)
            } else {
                -3.0 + 0.9 * g.sample(&mut rng)
            };
            scored.push((c, s));
        }
        scored.extend((0..5).map(|_| (2, 10.0)));
        let norm = ScoreNorm::fit(ScoreKind::Energy, 3, &scored).unwrap();
        assert!((norm.mean[0] + 6.0).abs() < 0.05 && (norm.mean[1] + 3.0).abs() < 0.1);
        assert!((norm.scale[0] - 0.3).abs() < 0.05 && (norm.scale[1] - 0.9).abs() < 0.1);
        // Five frames weigh against 50 of prior: the rare class stays near the global moments.
        let all: Vec<f32> = scored.iter().map(|p| p.1).collect();
        let mu = all.iter().sum::<f32>() / all.len() as f32;
        assert!((norm.mean[2] - mu).abs() < 1.5, "{} vs {mu}", norm.mean[2]);
        // One threshold on the normalised score keeps ~95 % of each class known; on the raw
        // score it keeps every frame of class 0 and about 90 % of class 1's.
        let kept = |c: usize, t: f32, f: &dyn Fn(usize, f32) -> f32| {
            let v: Vec<f32> = scored
                .iter()
                .filter(|p| p.0 == c)
                .map(|p| f(p.0, p.1))
                .collect();
            v.iter().filter(|&&x| x <= t).count() as f64 / v.len() as f64
        };
        let zt = 1.645;
        for c in 0..2 {
            let k = kept(c, zt, &|c, s| norm.apply(c, s));
            assert!((k - 0.95).abs() < 0.02, "class {c} keeps {k}");
        }
        let mut raw = all.clone();
        raw.sort_by(f32::total_cmp);
        let t = raw[(raw.len() as f64 * 0.95) as usize];
        assert_eq!(kept(0, t, &|_, s| s), 1.0);
        assert!(kept(1, t, &|_, s| s) < 0.92);
        // Out of range classes pass unchanged; no finite score, no normalisation.
        assert_eq!(norm.apply(7, 1.5), 1.5);
        assert!(ScoreNorm::fit(ScoreKind::Energy, 2, &[(0, f32::NAN)]).is_none());
    }

    #[test]
    fn calibration_stores_the_class_norms_and_thresholds_apply_to_normalised_scores() {
        let train = frames(400, 1);
        let val = frames(200, 2);
        let on = calibrate(&train, &val, 3, 2, &CalibrationOptions::default()).unwrap();
        let off = CalibrationOptions {
            class_norm: false,
            ..CalibrationOptions::default()
        };
        let off = calibrate(&train, &val, 3, 2, &off).unwrap();
        assert_eq!(on.stats.normalised_scores(), ScoreKind::ALL.to_vec());
        assert!(off.stats.normalised_scores().is_empty());
        // Normalised scores of the validation frames have mean ~0: so do the thresholds' sides.
        let d = on
            .thresholds
            .iter()
            .find(|d| d.kind == ScoreKind::Mahalanobis)
            .unwrap();
        assert!(d.threshold > 0.5 && d.threshold < 4.0, "{}", d.threshold);
        let t: HashMap<String, Tensor> = on.stats.tensors().unwrap().into_iter().collect();
        assert!(t.contains_key("novelty.class_norm.energy"));
        let back = FeatureStats::from_tensors(&t, on.stats.knn_k()).unwrap();
        assert_eq!(&back, &on.stats);
        let raw = score_with(
            ScoreKind::Energy,
            &[3.0, -3.0],
            &[5.0, 0.0, 0.0],
            Some(&off.stats),
        );
        let n = score_with(
            ScoreKind::Energy,
            &[3.0, -3.0],
            &[5.0, 0.0, 0.0],
            Some(&on.stats),
        );
        let norm = on.stats.norm(ScoreKind::Energy).unwrap();
        assert_eq!(n.novelty, norm.apply(0, raw.novelty));
        // A damaged normalisation tensor is refused with its name.
        let mut bad = t.clone();
        bad.insert(
            "novelty.class_norm.energy".into(),
            Tensor::from_vec(vec![0f32, 0.0, 1.0, -1.0], (2, 2), &Device::Cpu).unwrap(),
        );
        let e = FeatureStats::from_tensors(&bad, 10)
            .unwrap_err()
            .to_string();
        assert!(e.contains("novelty.class_norm.energy"), "{e}");
    }

    #[test]
    fn chi_quantile_matches_closed_forms() {
        // χ with 1 degree of freedom is |z|: its 0.95 quantile is z at 0.975.
        assert!((chi_quantile(1, 0.95) - 1.959_963_984_540_054).abs() < 1e-9);
        // χ² with 2 degrees of freedom is exponential with mean 2.
        for q in [0.5, 0.9, 0.99] {
            let want = (-2.0 * (1.0f64 - q).ln()).sqrt();
            assert!((chi_quantile(2, q) - want).abs() < 1e-9, "q = {q}");
        }
        // Large d: the norm concentrates near √d.
        let c = chi_quantile(256, 0.5);
        assert!((c - 256f64.sqrt()).abs() < 0.1, "{c}");
    }

    #[test]
    fn feature_score_without_statistics_is_refused() {
        let d = NoveltyDetector {
            kind: ScoreKind::Knn,
            threshold: 0.5,
        };
        assert!(Novelty::new(d, None).is_err());
    }
}
