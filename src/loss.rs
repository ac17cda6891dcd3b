//! The EPGCN training losses (EPGCN-SPEC §5): cross-entropy that ignores unlabelled frames,
//! the Mixup mixed cross-entropy, and the temporal clustering loss with EMA class means.

use candle_core::{DType, Device, Result, Tensor};

/// Label value of frames that take no part in the loss.
pub const IGNORE: i64 = -1;

/// Mean cross-entropy over frames whose label is not [`IGNORE`].
///
/// `logits [N, K, T]`, `labels` row-major `[N, T]`. With no valid frame the loss is 0.
pub fn cross_entropy(logits: &Tensor, labels: &[i64]) -> Result<Tensor> {
    let (n, k, t) = logits.dims3()?;
    if labels.len() != n * t {
        candle_core::bail!("cross_entropy: {} labels for {n}×{t} frames", labels.len())
    }
    let mut rows = Vec::new();
    let mut targets = Vec::new();
    for (i, &y) in labels.iter().enumerate() {
        if y == IGNORE {
            continue;
        }
        if y < 0 || y as usize >= k {
            candle_core::bail!("cross_entropy: label {y} outside 0..{k}")
        }
        rows.push(i as u32);
        targets.push(y as u32);
    }
    if rows.is_empty() {
        return Tensor::zeros((), logits.dtype(), logits.device());
    }
    let dev = logits.device();
    let flat = logits.transpose(1, 2)?.reshape((n * t, k))?;
    let picked = flat.index_select(&Tensor::from_vec(rows.clone(), rows.len(), dev)?, 0)?;
    let target = Tensor::from_vec(targets, rows.len(), dev)?;
    candle_nn::loss::cross_entropy(&picked, &target)
}

/// Mixup cross-entropy: `λ·CE(y_a) + (1−λ)·CE(y_b)`, each the mean over its own valid frames.
pub fn mixup_cross_entropy(
    logits: &Tensor,
    y_a: &[i64],
    y_b: &[i64],
    lambda: f64,
) -> Result<Tensor> {
    let ca = cross_entropy(logits, y_a)?;
    let cb = cross_entropy(logits, y_b)?;
    (ca * lambda)? + (cb * (1.0 - lambda))?
}

/// Labels of a batch permuted by `perm` (batch index → source index); rows of length `t`.
pub fn permute_labels(labels: &[i64], perm: &[usize], t: usize) -> Vec<i64> {
    perm.iter()
        .flat_map(|&p| labels[p * t..(p + 1) * t].iter().copied())
        .collect()
}

/// The label set the clustering term uses on a mixed batch: the one with the larger weight.
pub fn dominant_labels<'a>(y_a: &'a [i64], y_b: &'a [i64], lambda: f64) -> &'a [i64] {
    if lambda >= 0.5 {
        y_a
    } else {
        y_b
    }
}

/// Settings of the temporal clustering loss.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TcConfig {
    /// EMA factor γ of the class means.
    pub gamma: f64,
    /// δ in `1 / (‖μ_i − μ_j‖² + δ)`.
    pub delta: f64,
    /// Means start at `anchor · e_i`.
    pub anchor: f64,
    /// Weight β of `L_intra + L_inter` in the total loss.
    pub beta: f64,
}

impl Default for TcConfig {
    fn default() -> Self {
        Self {
            gamma: 0.9,
            delta: 1.0,
            anchor: 20.0,
            beta: 1.0,
        }
    }
}

/// Temporal clustering loss with EMA class means `μ [K, d]` (no gradient through the stored
/// means; the current batch term carries it).
#[derive(Debug, Clone)]
pub struct TemporalClustering {
    cfg: TcConfig,
    mu: Tensor,
    k: usize,
    d: usize,
}

/// Class means closer than this many `√δ` all count as one point: each pair's share of
/// `L_inter` is then within 1 % of its ceiling `1/δ`, so the term sits at its largest value
/// `(K − 1)/δ` and its gradient, `∝ ‖μ_i − μ_j‖`, has all but vanished.
pub const COLLAPSE_DISTANCE: f64 = 0.1;

/// How far apart the clustering loss's class means are.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeanDistances {
    /// The closest two classes' distance.
    pub min: f64,
    /// The farthest two classes' distance.
    pub max: f64,
}

/// Whether class means whose largest pairwise distance is `max` have collapsed to one point
/// for the loss's `δ` (every mean within [`COLLAPSE_DISTANCE`]` · √δ` of every other): the
/// features the term acts on have shrunk to one point, where `L_intra` is 0 and `L_inter`
/// has no gradient left to push them apart.
pub fn collapsed(max: f64, delta: f64) -> bool {
    max <= COLLAPSE_DISTANCE * delta.sqrt()
}

/// The two clustering terms.
#[derive(Debug, Clone)]
pub struct TcTerms {
    pub intra: Tensor,
    pub inter: Tensor,
}

impl TemporalClustering {
    /// Means for `k` classes in a `d`-dimensional feature space, anchored at `anchor · e_i`.
    pub fn new(k: usize, d: usize, cfg: TcConfig, device: &Device) -> crate::Result<Self> {
        if d < k {
            return Err(crate::Error::Config(format!(
                "the clustering loss anchors need feat_dim ≥ classes, got {d} < {k}"
            )));
        }
        let mut mu = vec![0f32; k * d];
        for i in 0..k {
            mu[i * d + i] = cfg.anchor as f32;
        }
        Ok(Self {
            cfg,
            mu: Tensor::from_vec(mu, (k, d), device)?,
            k,
            d,
        })
    }

    /// Current class means `[K, d]`.
    pub fn means(&self) -> &Tensor {
        &self.mu
    }

    /// Replaces the class means (when resuming training).
    pub fn set_means(&mut self, mu: Tensor) -> Result<()> {
        if mu.dims() != [self.k, self.d] {
            candle_core::bail!(
                "class means must be [{}, {}], got {:?}",
                self.k,
                self.d,
                mu.dims()
            )
        }
        self.mu = mu.detach();
        Ok(())
    }

    /// The loss settings.
    pub fn config(&self) -> &TcConfig {
        &self.cfg
    }

    /// The smallest and the largest distance between two class means (`None` for fewer
    /// than two classes).
    pub fn mean_distances(&self) -> Result<Option<MeanDistances>> {
        if self.k < 2 {
            return Ok(None);
        }
        let mu = self.mu.to_vec2::<f32>()?;
        let (mut min, mut max) = (f64::INFINITY, 0f64);
        for i in 0..self.k {
            for j in i + 1..self.k {
                let d = f64::from(crate::openworld::sq_dist(&mu[i], &mu[j])).sqrt();
                min = min.min(d);
                max = max.max(d);
            }
        }
        Ok(Some(MeanDistances { min, max }))
    }

    /// `feat [N, d, T]`, `labels [N, T]` row-major. Returns `(L_intra, L_inter)` using the means
    /// after this batch's EMA update; when `update` the stored means take that update.
    pub fn forward(&mut self, feat: &Tensor, labels: &[i64], update: bool) -> Result<TcTerms> {
        let (n, d, t) = feat.dims3()?;
        if d != self.d || labels.len() != n * t {
            candle_core::bail!(
                "clustering loss: feat {:?} with {} labels, means of width {}",
                feat.dims(),
                labels.len(),
                self.d
            )
        }
        let dev = feat.device().clone();
        let k = self.k;
        let mut rows = Vec::new();
        let mut ys = Vec::new();
        for (i, &y) in labels.iter().enumerate() {
            if y == IGNORE {
                continue;
            }
            if y < 0 || y as usize >= k {
                candle_core::bail!("clustering loss: label {y} outside 0..{k}")
            }
            rows.push(i as u32);
            ys.push(y as usize);
        }
        let m = rows.len();
        let mut counts = vec![0usize; k];
        for &y in &ys {
            counts[y] += 1;
        }
        let present: Vec<bool> = counts.iter().map(|&c| c > 0).collect();
        let n_present = present.iter().filter(|&&p| p).count();
        if m == 0 {
            let z = Tensor::zeros((), DType::F32, &dev)?;
            return Ok(TcTerms {
                intra: z.clone(),
                inter: self.inter(&self.mu.clone())?,
            });
        }
        let f = feat
            .transpose(1, 2)?
            .reshape((n * t, d))?
            .index_select(&Tensor::from_vec(rows, m, &dev)?, 0)?; // [M, d]
                                                                  // Batch means through one GEMM with a row-normalised one-hot matrix.
        let mut onehot = vec![0f32; k * m];
        for (j, &y) in ys.iter().enumerate() {
            onehot[y * m + j] = 1.0 / counts[y] as f32;
        }
        let bmean = Tensor::from_vec(onehot, (k, m), &dev)?.matmul(&f)?; // [K, d]
        let g = self.cfg.gamma;
        let pmask: Vec<f32> = present.iter().map(|&p| if p { 1.0 } else { 0.0 }).collect();
        let pmask = Tensor::from_vec(pmask, (k, 1), &dev)?;
        // Every class is anchored, so every present class takes the EMA step.
        let ema = ((&self.mu * g)? + (bmean * (1.0 - g))?)?;
        let mu_new = (ema.broadcast_mul(&pmask)? + self.mu.broadcast_mul(&(1.0 - &pmask)?)?)?;
        let yidx = Tensor::from_vec(ys.iter().map(|&y| y as u32).collect::<Vec<_>>(), m, &dev)?;
        let sq = (f - mu_new.index_select(&yidx, 0)?)?.sqr()?.sum(1)?; // [M]
        let w: Vec<f32> = ys
            .iter()
            .map(|&y| 1.0 / (counts[y] * n_present) as f32)
            .collect();
        let intra = (sq * Tensor::from_vec(w, m, &dev)?)?.sum_all()?;
        let inter = self.inter(&mu_new)?;
        if update {
            self.mu = mu_new.detach();
        }
        Ok(TcTerms { intra, inter })
    }

    /// `(1/K) Σ_i Σ_{j≠i} 1 / (‖μ_i − μ_j‖² + δ)` over all K anchored classes.
    fn inter(&self, mu: &Tensor) -> Result<Tensor> {
        let k = self.k;
        if k < 2 {
            return Tensor::zeros((), DType::F32, mu.device());
        }
        let diff = mu.unsqueeze(1)?.broadcast_sub(&mu.unsqueeze(0)?)?; // [K, K, d]
        let dist2 = diff.sqr()?.sum(2)?;
        let inv = (dist2 + self.cfg.delta)?.recip()?;
        let off = (1.0 - Tensor::eye(k, DType::F32, mu.device())?)?;
        (inv * off)?.sum_all()? / k as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_distances_tell_anchored_means_from_collapsed_ones() {
        let dev = Device::Cpu;
        let mut tc = TemporalClustering::new(4, 6, TcConfig::default(), &dev).unwrap();
        let d = tc.mean_distances().unwrap().unwrap();
        let anchored = 20.0 * 2f64.sqrt();
        assert!((d.min - anchored).abs() < 1e-4 && (d.max - anchored).abs() < 1e-4);
        assert!(!collapsed(d.max, tc.config().delta));

        // Four means a hundredth apart: L_inter is within 1 % of (K − 1)/δ.
        let mut mu = vec![0f32; 24];
        for (i, row) in mu.chunks_mut(6).enumerate() {
            row[0] = 0.01 * i as f32;
        }
        tc.set_means(Tensor::from_vec(mu.clone(), (4, 6), &dev).unwrap())
            .unwrap();
        let d = tc.mean_distances().unwrap().unwrap();
        assert!(collapsed(d.max, tc.config().delta), "{d:?}");
        let inter = tc.inter(tc.means()).unwrap().to_scalar::<f32>().unwrap();
        assert!(inter > 0.99 * 3.0, "L_inter {inter}");

        // Two of them merged, two apart: not a collapse of the whole term.
        mu[2 * 6 + 1] = 5.0;
        tc.set_means(Tensor::from_vec(mu, (4, 6), &dev).unwrap())
            .unwrap();
        let d = tc.mean_distances().unwrap().unwrap();
        assert!(
            !collapsed(d.max, tc.config().delta) && d.min < 0.02 && d.max > 4.9,
            "{d:?}"
        );

        let one = TemporalClustering::new(1, 6, TcConfig::default(), &dev).unwrap();
        assert!(one.mean_distances().unwrap().is_none());
    }
}
