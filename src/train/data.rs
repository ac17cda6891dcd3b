//! Training data: takes read from bags, the windows cut from them and their augmentation.

use std::path::{Path, PathBuf};

use rand::Rng;
use rand_distr::Beta;

use crate::bag::{BagHealth, BagStatus};
use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::loss::IGNORE;
use crate::stream::{assemble_take, SyncConfig};

use super::config::{AugmentConfig, LossConfig};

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
pub(super) fn window_data(
    s: &Sequence,
    start: usize,
    window: usize,
    v: usize,
) -> (Vec<f32>, Vec<i64>) {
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

/// The bags under `paths`, which must hold at least one (`what` names them in the error).
pub(super) fn bags_of(paths: &[PathBuf], what: &str) -> Result<Vec<PathBuf>> {
    let bags = find_bags(paths)?;
    if bags.is_empty() {
        return Err(Error::Input(format!("no {what} bags under {paths:?}")));
    }
    Ok(bags)
}

/// The Beta(α, α) that Mixup draws λ from.
pub(super) fn mixup_beta(loss: &LossConfig) -> Result<Beta<f64>> {
    Beta::new(loss.mixup_alpha, loss.mixup_alpha)
        .map_err(|e| Error::Config(format!("loss.mixup_alpha: {e}")))
}
