//! How many novel classes: the batch estimate of M for evaluation.
//!
//! Frames come in segments, and one action's frames cycle through its phases, so clustering
//! single frames finds the phases: on the synthetic benchmark the gap statistic, the
//! silhouette and a Gaussian-mixture BIC all answered the largest M offered for one novel
//! class. The estimate therefore works on **segment means** (runs of frames cut into chunks of
//! [`EstimateConfig::chunk`] frames), which average the phases out, in the space whitened by
//! the known classes' shared covariance.
//!
//! The criterion is **Ward's hierarchical clustering cut at the height where the known
//! classes come out as themselves**: the same segment means are made of the frames the model
//! kept known, grouped by the class it published, and the dendrogram of those is cut between
//! K and K + 1 clusters (K = known classes present). That height is the scale at which two
//! groups of segments count as two actions; the novel segments' dendrogram cut there gives
//! M̂. No truth is needed, only the model's own decisions on the same stream. Ward's merge
//! cost grows with the groups' sizes, which makes a split of many frames easier to accept than
//! one of a few; both dendrograms come from the same stream, so their sizes are of one scale.
//!
//! The confidence is the share of thresholds within a factor of two of the calibrated one
//! (on a log scale) that give the same M̂.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Settings of [`estimate_m`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EstimateConfig {
    /// Frames per segment mean (runs longer than this are cut into chunks; a chunk shorter
    /// than half of it is left out).
    pub chunk: usize,
    /// Segment means used at most per dendrogram (evenly spaced), to bound the O(n²) cost.
    pub max_segments: usize,
}

impl Default for EstimateConfig {
    fn default() -> Self {
        EstimateConfig {
            chunk: 20,
            max_segments: 2000,
        }
    }
}

/// The estimate and how it was reached.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MEstimate {
    /// M̂.
    pub m: usize,
    /// Share (0..1) of the thresholds within a factor 2 of the calibrated one that give M̂.
    pub confidence: f64,
    /// The calibrated cut height.
    pub threshold: f64,
    /// Segment means of the novel frames.
    pub segments: usize,
    /// Segment means of the known frames behind the threshold.
    pub known_segments: usize,
}

/// Ward's agglomerative clustering of a set of points, kept as its sorted merge heights
/// (Ward is monotone, so the heights alone say how many clusters any cut leaves).
#[derive(Clone, Debug, PartialEq)]
pub struct WardTree {
    n: usize,
    /// Merge heights, ascending (`n − 1` of them), in SciPy's convention:
    /// `√(2 nₐ n_b / (nₐ + n_b)) · ‖μₐ − μ_b‖`.
    heights: Vec<f64>,
}

impl WardTree {
    /// The dendrogram of `n` points of dimension `dim` (`[n, dim]` row-major).
    ///
    /// The nearest-neighbour-chain algorithm (Murtagh 1983) with the Lance–Williams update of
    /// squared distances: O(n²) time and memory. Written here because no maintained crate in
    /// the dependency tree offers hierarchical clustering.
    pub fn new(points: &[f32], dim: usize) -> Result<Self> {
        let n = super::check_points(points, dim)?;
        if n == 0 {
            return Err(Error::Input("Ward clustering of no points".into()));
        }
        let mut d2 = vec![0f64; n * n];
        for i in 0..n {
            for j in (i + 1)..n {
                let v: f64 = points[i * dim..(i + 1) * dim]
                    .iter()
                    .zip(&points[j * dim..(j + 1) * dim])
                    .map(|(a, b)| ((a - b) as f64).powi(2))
                    .sum();
                d2[i * n + j] = v;
                d2[j * n + i] = v;
            }
        }
        let mut size = vec![1f64; n];
        let mut active = vec![true; n];
        let mut heights = Vec::with_capacity(n.saturating_sub(1));
        let mut chain: Vec<usize> = Vec::with_capacity(n);
        for _ in 1..n {
            if chain.is_empty() {
                chain.push(active.iter().position(|&a| a).unwrap_or(0));
            }
            loop {
                let a = chain[chain.len() - 1];
                let prev = (chain.len() >= 2).then(|| chain[chain.len() - 2]);
                // Nearest active neighbour of a; ties go to the previous chain element so that
                // the chain cannot cycle.
                let mut best = (usize::MAX, f64::INFINITY);
                for k in 0..n {
                    if k == a || !active[k] {
                        continue;
                    }
                    let v = d2[a * n + k];
                    if v < best.1 || (v == best.1 && Some(k) == prev) {
                        best = (k, v);
                    }
                }
                let b = best.0;
                if Some(b) == prev {
                    chain.pop();
                    chain.pop();
                    heights.push(best.1.max(0.0).sqrt());
                    // The merged cluster takes slot a; b leaves.
                    let (na, nb) = (size[a], size[b]);
                    for k in 0..n {
                        if !active[k] || k == a || k == b {
                            continue;
                        }
                        let nk = size[k];
                        let v = ((na + nk) * d2[a * n + k] + (nb + nk) * d2[b * n + k]
                            - nk * d2[a * n + b])
                            / (na + nb + nk);
                        d2[a * n + k] = v;
                        d2[k * n + a] = v;
                    }
                    size[a] = na + nb;
                    active[b] = false;
                    break;
                }
                chain.push(b);
            }
        }
        heights.sort_by(f64::total_cmp);
        Ok(WardTree { n, heights })
    }

    /// Points clustered.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether it holds no points (never: [`WardTree::new`] refuses that).
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Merge heights, ascending.
    pub fn heights(&self) -> &[f64] {
        &self.heights
    }

    /// Clusters left by a cut at height `t` (merges at heights ≤ t are made).
    pub fn clusters_at(&self, t: f64) -> usize {
        self.n - self.heights.partition_point(|&h| h <= t)
    }

    /// Heights `(lo, hi)` between which a cut leaves exactly `k` clusters (`lo` = 0 for
    /// `k = n`, `hi` = ∞ for `k = 1`); `None` for `k` outside `1..=n`.
    pub fn range_for(&self, k: usize) -> Option<(f64, f64)> {
        if k == 0 || k > self.n {
            return None;
        }
        let merges = self.n - k;
        let lo = if merges == 0 {
            0.0
        } else {
            self.heights[merges - 1]
        };
        let hi = self.heights.get(merges).copied().unwrap_or(f64::INFINITY);
        Some((lo, hi))
    }

    /// A cut height leaving `k` clusters: the geometric mean of the range's ends (the
    /// arithmetic one at the open ends); `None` when no cut gives `k` (tied heights).
    pub fn cut_for(&self, k: usize) -> Option<f64> {
        let (lo, hi) = self.range_for(k)?;
        if hi <= lo {
            return None;
        }
        Some(match (lo > 0.0, hi.is_finite()) {
            (true, true) => (lo * hi).sqrt(),
            (false, true) => hi / 2.0,
            (true, false) => lo * 2.0,
            (false, false) => 1.0,
        })
    }
}

/// Means of the runs of rows that share a run id (`runs[i]` for row i, rows of one run
/// contiguous), each run cut into chunks of `chunk` rows; chunks shorter than half of it are
/// left out unless the run is that short as a whole and has at least 3 rows.
pub fn segment_means(data: &[f32], dim: usize, runs: &[u64], chunk: usize) -> Vec<f32> {
    let n = (data.len() / dim.max(1)).min(runs.len());
    let chunk = chunk.max(1);
    let mut out = Vec::new();
    let mut i = 0;
    while i < n {
        let mut j = i;
        while j + 1 < n && runs[j + 1] == runs[i] {
            j += 1;
        }
        let len = j + 1 - i;
        let mut a = i;
        while a <= j {
            let b = (a + chunk).min(j + 1);
            let keep = b - a >= chunk.div_ceil(2) || (len < chunk.div_ceil(2) && len >= 3);
            if keep {
                let mut m = vec![0f64; dim];
                for r in a..b {
                    for (s, &v) in m.iter_mut().zip(&data[r * dim..(r + 1) * dim]) {
                        *s += v as f64;
                    }
                }
                out.extend(m.iter().map(|s| (s / (b - a) as f64) as f32));
            }
            a = b;
        }
        i = j + 1;
    }
    out
}

/// At most `max` points, evenly spaced.
fn evenly(data: &[f32], dim: usize, max: usize) -> Vec<f32> {
    let n = data.len() / dim;
    if n <= max {
        return data.to_vec();
    }
    (0..max)
        .flat_map(|j| {
            let i = j * n / max;
            data[i * dim..(i + 1) * dim].iter().copied()
        })
        .collect()
}

/// Estimates M from the novel segment means `novel`, with the threshold calibrated on the
/// known segment means `known` of `k_known` classes (all `[n, dim]`, see the module docs).
pub fn estimate_m(
    novel: &[f32],
    known: &[f32],
    k_known: usize,
    dim: usize,
    cfg: &EstimateConfig,
) -> Result<MEstimate> {
    let novel = evenly(novel, dim, cfg.max_segments.max(2));
    let known = evenly(known, dim, cfg.max_segments.max(2));
    let (nn, nk) = (novel.len() / dim.max(1), known.len() / dim.max(1));
    if nn < 2 {
        return Err(Error::Input(format!(
            "estimating M needs at least 2 novel segments, got {nn}"
        )));
    }
    if k_known < 2 || nk <= k_known {
        return Err(Error::Input(format!(
            "calibrating the M threshold needs more known segments ({nk}) than known classes \
             ({k_known}), and at least 2 classes"
        )));
    }
    let kt = WardTree::new(&known, dim)?;
    let threshold = kt.cut_for(k_known).ok_or_else(|| {
        Error::Input(format!(
            "no cut of the known segments gives {k_known} clusters (tied heights)"
        ))
    })?;
    let tree = WardTree::new(&novel, dim)?;
    let m = tree.clusters_at(threshold);
    let (lo, hi) = tree.range_for(m).unwrap_or((threshold, threshold));
    let span = |a: f64, b: f64| (b.ln() - a.ln()).max(0.0);
    let inside = span(lo.max(threshold / 2.0), hi.min(threshold * 2.0));
    Ok(MEstimate {
        m,
        confidence: (inside / 4f64.ln()).clamp(0.0, 1.0),
        threshold,
        segments: nn,
        known_segments: nk,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    /// Segment means of `classes` clusters, `per` each, their centres `sep` apart on separate
    /// axes, within-class σ 1.
    fn segs(sizes: &[usize], sep: f32, dim: usize, axis0: usize, seed: u64) -> Vec<f32> {
        let mut rng = StdRng::seed_from_u64(seed);
        let g = Normal::new(0.0f32, 1.0).unwrap();
        let mut out = Vec::new();
        for (j, &n) in sizes.iter().enumerate() {
            for _ in 0..n {
                let mut x: Vec<f32> = (0..dim).map(|_| g.sample(&mut rng)).collect();
                x[(axis0 + j) % dim] += sep;
                out.extend(x);
            }
        }
        out
    }

    #[test]
    fn ward_heights_match_a_hand_computed_case() {
        // 0, 1 on a line and 10, 12: merges {0,1} at 1, {10,12} at 2, then the two pairs at
        // √(2·2·2/4)·|0.5 − 11| = √2 · 10.5.
        let t = WardTree::new(&[0.0, 1.0, 10.0, 12.0], 1).unwrap();
        let want = [1.0, 2.0, 2f64.sqrt() * 10.5];
        for (h, w) in t.heights().iter().zip(want) {
            assert!((h - w).abs() < 1e-9, "{:?}", t.heights());
        }
        assert_eq!(t.clusters_at(0.5), 4);
        assert_eq!(t.clusters_at(1.5), 3);
        assert_eq!(t.clusters_at(5.0), 2);
        assert_eq!(t.clusters_at(100.0), 1);
        let (lo, hi) = t.range_for(2).unwrap();
        assert!((lo - 2.0).abs() < 1e-9 && (hi - 2f64.sqrt() * 10.5).abs() < 1e-9);
        // Unequal sizes: {0,1} (n 2, mean 0.5) with 4 (n 1) costs √(2·2·1/3)·3.5.
        let t = WardTree::new(&[0.0, 1.0, 4.0], 1).unwrap();
        assert!((t.heights()[1] - (4f64 / 3.0).sqrt() * 3.5).abs() < 1e-9);
    }

    #[test]
    fn nn_chain_equals_the_greedy_algorithm() {
        // The O(n³) textbook version: always merge the globally closest pair.
        fn greedy(p: &[f32], dim: usize) -> Vec<f64> {
            let mut cl: Vec<(Vec<f64>, f64)> = p
                .chunks_exact(dim)
                .map(|x| (x.iter().map(|&v| v as f64).collect(), 1.0))
                .collect();
            let mut h = Vec::new();
            while cl.len() > 1 {
                let mut best = (0, 0, f64::INFINITY);
                for a in 0..cl.len() {
                    for b in (a + 1)..cl.len() {
                        let (na, nb) = (cl[a].1, cl[b].1);
                        let d2: f64 = cl[a]
                            .0
                            .iter()
                            .zip(&cl[b].0)
                            .map(|(x, y)| (x - y).powi(2))
                            .sum();
                        let w = (2.0 * na * nb / (na + nb) * d2).sqrt();
                        if w < best.2 {
                            best = (a, b, w);
                        }
                    }
                }
                let (a, b, w) = best;
                h.push(w);
                let (cb, nb) = cl.remove(b);
                let (ca, na) = &mut cl[a];
                for (x, y) in ca.iter_mut().zip(&cb) {
                    *x = (*x * *na + y * nb) / (*na + nb);
                }
                *na += nb;
            }
            h.sort_by(f64::total_cmp);
            h
        }
        let p = segs(&[7, 5, 9], 4.0, 3, 0, 3);
        let fast = WardTree::new(&p, 3).unwrap();
        for (a, b) in fast.heights().iter().zip(greedy(&p, 3)) {
            assert!((a - b).abs() < 1e-6 * b.max(1.0), "{a} vs {b}");
        }
    }

    fn estimate(novel: &[usize], sep: f32, seed: u64) -> MEstimate {
        let dim = 12;
        // Six known classes, 40 segments each, as separated as the novel ones.
        let known = segs(&[40; 6], sep, dim, 0, seed);
        let novel = segs(novel, sep, dim, 6, seed + 100);
        estimate_m(&novel, &known, 6, dim, &EstimateConfig::default()).unwrap()
    }

    #[test]
    fn finds_one_to_five_novel_classes_including_more_than_the_known_ones() {
        for m in 1..=5 {
            let e = estimate(&vec![40; m], 8.0, m as u64);
            assert_eq!(e.m, m, "{e:?}");
            assert!(e.confidence > 0.5, "{e:?}");
        }
        // More novel classes than known ones: 8 against 6.
        let dim = 12;
        let known = segs(&[40; 6], 8.0, dim, 0, 9);
        let novel = segs(&[40; 8], 8.0, dim, 4, 10);
        assert_eq!(
            estimate_m(&novel, &known, 6, dim, &EstimateConfig::default())
                .unwrap()
                .m,
            8
        );
    }

    #[test]
    fn imbalanced_novel_classes_are_counted() {
        let e = estimate(&[120, 15, 40], 8.0, 21);
        assert_eq!(e.m, 3, "{e:?}");
    }

    #[test]
    fn one_action_seen_twice_is_one_and_confidence_falls_at_the_edge() {
        // Two novel groups of one distribution (together as many segments as a known class):
        // one class at the known classes' scale.
        let e = estimate(&[20, 20], 0.0, 31);
        assert_eq!(e.m, 1, "{e:?}");
        let clear = estimate(&[40, 40], 8.0, 31);
        let vague = estimate(&[40, 40], 2.5, 31);
        assert!(vague.confidence < clear.confidence, "{vague:?} {clear:?}");
    }

    #[test]
    fn segment_means_follow_runs_and_chunks() {
        // Runs: 5 rows of id 0, 2 rows of id 1, 1 row of id 2, 4 rows of id 3; chunk 4.
        let data: Vec<f32> = (0..12).map(|v| v as f32).collect();
        let runs = [0, 0, 0, 0, 0, 1, 1, 2, 3, 3, 3, 3];
        let m = segment_means(&data, 1, &runs, 4);
        // Run 0: chunk [0..4) mean 1.5, its 1-row rest left out; run 1 (half a chunk) mean
        // 5.5; run 2 (one row) left out; run 3 mean 9.5.
        assert_eq!(m, vec![1.5, 5.5, 9.5]);
    }

    #[test]
    fn too_few_segments_are_errors() {
        let known = segs(&[10; 3], 8.0, 4, 0, 1);
        assert!(estimate_m(&[1.0; 4], &known, 3, 4, &EstimateConfig::default()).is_err());
        assert!(estimate_m(&known, &known[..8], 3, 4, &EstimateConfig::default()).is_err());
    }
}
