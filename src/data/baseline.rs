//! The per-frame nearest-centroid baseline on raw coordinates.
//!
//! It is the floor every model must clear and the check that a benchmark is not a toy: one
//! centroid per known class over the flattened `[V, 3]` frame (missing nodes stay zeros, as
//! the model sees them), each test frame takes the class of the nearest centroid. Frames come
//! from [`crate::stream::assemble_take`], the same message → frame path the model uses.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::{Split, Take};
use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::stream::{assemble_take, SyncConfig};

/// Running class sums, so training frames can be streamed take by take.
#[derive(Debug, Clone)]
pub struct CentroidAccumulator {
    dim: usize,
    sums: Vec<Vec<f64>>,
    counts: Vec<u64>,
}

impl CentroidAccumulator {
    /// An empty accumulator for `num_classes` classes of `dim`-dimensional frames.
    pub fn new(num_classes: usize, dim: usize) -> Self {
        CentroidAccumulator {
            dim,
            sums: vec![vec![0.0; dim]; num_classes],
            counts: vec![0; num_classes],
        }
    }

    /// Adds the frames of one sequence: `coords` is `[T, dim]`, `labels` one id per frame
    /// (−1 and ids out of range are skipped).
    pub fn add(&mut self, coords: &[f32], labels: &[i64]) -> Result<()> {
        check_shape(coords, labels, self.dim)?;
        for (t, &l) in labels.iter().enumerate() {
            let Some(c) = usize::try_from(l).ok().filter(|&c| c < self.counts.len()) else {
                continue;
            };
            let row = &coords[t * self.dim..(t + 1) * self.dim];
            for (s, &x) in self.sums[c].iter_mut().zip(row) {
                *s += x as f64;
            }
            self.counts[c] += 1;
        }
        Ok(())
    }

    /// The classifier over every class that has at least one frame.
    pub fn finish(self) -> Result<NearestCentroid> {
        let mut classes = vec![];
        let mut centroids = vec![];
        for (c, (s, &n)) in self.sums.iter().zip(&self.counts).enumerate() {
            if n > 0 {
                classes.push(c);
                centroids.extend(s.iter().map(|v| v / n as f64));
            }
        }
        if classes.is_empty() {
            return Err(Error::Input(
                "nearest centroid: no labelled training frames".into(),
            ));
        }
        Ok(NearestCentroid {
            dim: self.dim,
            classes,
            centroids,
        })
    }
}

fn check_shape(coords: &[f32], labels: &[i64], dim: usize) -> Result<()> {
    if dim == 0 || coords.len() != labels.len() * dim {
        return Err(Error::Input(format!(
            "nearest centroid: {} coordinates do not match {} frames of {dim}",
            coords.len(),
            labels.len()
        )));
    }
    Ok(())
}

/// One centroid per class seen in training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NearestCentroid {
    /// Frame dimension (V × 3).
    pub dim: usize,
    /// Class id of each centroid.
    pub classes: Vec<usize>,
    /// Centroids, `[classes.len(), dim]` row-major.
    pub centroids: Vec<f64>,
}

impl NearestCentroid {
    /// Class id of the centroid nearest to `frame` (squared Euclidean distance).
    pub fn predict(&self, frame: &[f32]) -> usize {
        let mut best = (f64::INFINITY, 0);
        for (k, c) in self.centroids.chunks(self.dim).enumerate() {
            let d: f64 = c
                .iter()
                .zip(frame)
                .map(|(a, &b)| (a - b as f64).powi(2))
                .sum();
            if d < best.0 {
                best = (d, self.classes[k]);
            }
        }
        best.1
    }

    /// Counts correct frames of one sequence into `acc`.
    pub fn score(
        &self,
        coords: &[f32],
        labels: &[i64],
        novel: &[usize],
        acc: &mut Accuracy,
    ) -> Result<()> {
        check_shape(coords, labels, self.dim)?;
        for (t, &l) in labels.iter().enumerate() {
            let Ok(truth) = usize::try_from(l) else {
                continue;
            };
            let hit = self.predict(&coords[t * self.dim..(t + 1) * self.dim]) == truth;
            acc.all.add(hit);
            if !novel.contains(&truth) {
                acc.id.add(hit);
            }
        }
        Ok(())
    }
}

/// Correct / total frame counter.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Count {
    pub correct: u64,
    pub total: u64,
}

impl Count {
    fn add(&mut self, hit: bool) {
        self.total += 1;
        self.correct += hit as u64;
    }
    /// Fraction correct (0 when empty).
    pub fn rate(&self) -> f64 {
        if self.total == 0 {
            0.0
        } else {
            self.correct as f64 / self.total as f64
        }
    }
}

/// Frame accuracy on in-distribution (known-class) frames and on all labelled frames.
/// Novel frames always count as errors in `all`: a closed-set classifier cannot name them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Accuracy {
    pub id: Count,
    pub all: Count,
}

/// Result of the baseline on one data set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BaselineReport {
    pub layout: String,
    /// Training frames used for the centroids.
    pub train_frames: u64,
    /// Accuracy on the training frames themselves (an upper bound of what centroids can do).
    pub train: Accuracy,
    pub val: Accuracy,
    pub test: Accuracy,
    /// Test frame accuracy on known-class frames.
    pub test_id_accuracy: f64,
    /// Test frame accuracy on all labelled frames.
    pub test_all_accuracy: f64,
}

/// Runs the baseline over takes in memory: centroids from the train split, scores on train,
/// val and test.
pub fn evaluate_takes(layout: &Layout, takes: &[Take]) -> Result<BaselineReport> {
    evaluate(layout, &mut |s| {
        Ok(Box::new(
            takes
                .iter()
                .filter(move |t| t.split == Some(s))
                .map(|t| Ok(t.clone())),
        ))
    })
}

/// Runs the baseline over a data set written by `owas synth` (`DIR/<split>/*.mcap`), reading
/// one bag at a time so memory stays at one take.
pub fn evaluate_dir(layout: &Layout, dir: &Path) -> Result<BaselineReport> {
    evaluate(layout, &mut |s| {
        let d = dir.join(s.as_str());
        let mut paths: Vec<PathBuf> = vec![];
        if d.is_dir() {
            for e in std::fs::read_dir(&d).map_err(|e| Error::io(&d, e))? {
                let p = e.map_err(|e| Error::io(&d, e))?.path();
                if p.extension().is_some_and(|x| x == "mcap") {
                    paths.push(p);
                }
            }
        }
        paths.sort();
        Ok(Box::new(
            paths.into_iter().map(|p| crate::bag::read_take(&p)),
        ))
    })
}

type TakeIter<'a> = Box<dyn Iterator<Item = Result<Take>> + 'a>;

/// Fits on `source(Train)`, then scores every split.
fn evaluate<'a>(
    layout: &Layout,
    source: &mut dyn FnMut(Split) -> Result<TakeIter<'a>>,
) -> Result<BaselineReport> {
    let sync = SyncConfig::default();
    let dim = layout.num_nodes() * 3;
    let mut acc = CentroidAccumulator::new(layout.num_classes(), dim);
    let mut train_frames = 0;
    for take in source(Split::Train)? {
        let a = assemble_take(layout, &take?, &sync)?;
        train_frames += a.labels.iter().filter(|&&l| l >= 0).count() as u64;
        acc.add(&a.coords, &a.labels)?;
    }
    let model = acc.finish()?;
    tracing::info!(
        classes = model.classes.len(),
        train_frames,
        "nearest-centroid baseline fitted"
    );
    let mut scores = [Accuracy::default(); 3];
    for (i, s) in [Split::Train, Split::Val, Split::Test]
        .into_iter()
        .enumerate()
    {
        for take in source(s)? {
            let a = assemble_take(layout, &take?, &sync)?;
            model.score(&a.coords, &a.labels, &layout.novel_classes, &mut scores[i])?;
        }
    }
    Ok(BaselineReport {
        layout: layout.name.clone(),
        train_frames,
        train: scores[0],
        val: scores[1],
        test: scores[2],
        test_id_accuracy: scores[2].id.rate(),
        test_all_accuracy: scores[2].all.rate(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn separable_clusters_are_classified_and_novel_frames_count_as_errors() {
        // Two classes at ±1 in 2-D; class 2 (novel) sits on class 0's side.
        let coords = [1.0f32, 1.0, 1.1, 0.9, -1.0, -1.0, -0.9, -1.1];
        let labels = [0i64, 0, 1, 1];
        let mut acc = CentroidAccumulator::new(3, 2);
        acc.add(&coords, &labels).unwrap();
        let m = acc.finish().unwrap();
        assert_eq!(m.classes, vec![0, 1]);
        let mut a = Accuracy::default();
        m.score(&[1.0, 1.0, -1.0, -1.0, 0.8, 0.8], &[0, 1, 2], &[2], &mut a)
            .unwrap();
        assert_eq!(
            a.id,
            Count {
                correct: 2,
                total: 2
            }
        );
        assert_eq!(
            a.all,
            Count {
                correct: 2,
                total: 3
            }
        );
    }

    #[test]
    fn shape_mismatch_is_an_error() {
        let mut acc = CentroidAccumulator::new(2, 3);
        assert!(acc.add(&[0.0; 5], &[0, 1]).is_err());
        assert!(CentroidAccumulator::new(2, 3).finish().is_err());
    }
}
