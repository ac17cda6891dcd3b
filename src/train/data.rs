//! Training data: takes read from bags into the training and validation splits, the windows
//! cut from them, and the batches an epoch trains on (augmentation, then Mixup).

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use rand::seq::SliceRandom;
use rand::Rng;
use rand_distr::{Beta, Distribution};

use crate::bag::{BagHealth, BagStatus};
use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::loss::{self, IGNORE};
use crate::model::runner::batch_input;
use crate::stream::{assemble_take, SyncConfig};

use super::config::{AugmentConfig, LossConfig, TrainConfig};

/// One take ready for training: coordinates `[T, V, 3]` and model-class labels (−1 = none).
#[derive(Debug, Clone)]
pub struct Sequence {
    /// The take's name.
    pub name: String,
    /// Coordinates `[T, V, 3]`, row-major.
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

/// A training window: `(sequence, start)`, preceded by `lead` frames of front padding (a
/// window reaching before the take's first frame); frames past the end are zero-padded,
/// unlabelled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WindowRef {
    /// Index of the take in its split.
    pub seq: usize,
    /// First real frame.
    pub start: usize,
    /// Padding frames before `start` (copies of it, unlabelled).
    pub lead: usize,
}

/// Cuts windows of `window` frames every `stride` frames, plus `start_windows` per take that
/// reach before its first frame (with (2j + 1)·window / (2·start_windows) real frames, j =
/// 0, 1, …), padded as the pipeline pads a young stream ([`crate::stream::pad_front`]).
/// Windows with a novel-class frame are dropped (returned count); a take shorter than a
/// window yields one padded window.
pub fn cut_windows(
    seqs: &[Sequence],
    window: usize,
    stride: usize,
    start_windows: usize,
) -> (Vec<WindowRef>, usize) {
    let mut out = Vec::new();
    let mut dropped = 0;
    for (si, s) in seqs.iter().enumerate() {
        let t = s.len();
        if t == 0 {
            continue;
        }
        let last = t.saturating_sub(window);
        let mut refs: Vec<WindowRef> = (0..=last)
            .step_by(stride)
            .map(|start| WindowRef {
                seq: si,
                start,
                lead: 0,
            })
            .collect();
        if last > 0 && refs.last().map(|r| r.start) != Some(last) {
            // Keep the tail of the take too.
            refs.push(WindowRef {
                seq: si,
                start: last,
                lead: 0,
            });
        }
        for j in 0..start_windows {
            let have = ((2 * j + 1) * window / (2 * start_windows)).clamp(1, window);
            if have < window {
                refs.push(WindowRef {
                    seq: si,
                    start: 0,
                    lead: window - have,
                });
            }
        }
        for r in refs {
            let end = (r.start + window - r.lead).min(t);
            if s.labels[r.start..end].contains(&NOVEL) {
                dropped += 1;
            } else {
                out.push(r);
            }
        }
    }
    (out, dropped)
}

/// Copies a window's coordinates and labels (front-padded by `wr.lead` copies of its first
/// frame, zero-padded at the end to `window`).
fn window_data(s: &Sequence, wr: &WindowRef, window: usize, v: usize) -> (Vec<f32>, Vec<i64>) {
    let (start, lead) = (wr.start, wr.lead.min(window));
    let end = (start + window - lead).min(s.len());
    let n = end - start;
    let mut coords = vec![0f32; window * v * 3];
    coords[lead * v * 3..(lead + n) * v * 3].copy_from_slice(&s.coords[start * v * 3..end * v * 3]);
    crate::stream::pad_front(&mut coords[..(lead + n) * v * 3], v, n);
    let mut labels = vec![IGNORE; window];
    labels[lead..lead + n].copy_from_slice(&s.labels[start..end]);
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
fn bags_of(paths: &[PathBuf], what: &str) -> Result<Vec<PathBuf>> {
    let bags = crate::bag::find_bags(paths)?;
    if bags.is_empty() {
        return Err(Error::Input(format!("no {what} bags under {paths:?}")));
    }
    Ok(bags)
}

/// The bags of one split and the takes read from them.
#[derive(Debug, Clone)]
pub struct Split {
    /// The bags, sorted.
    pub bags: Vec<PathBuf>,
    /// The takes read from them (a bag from which none can be read is left out).
    pub seqs: Vec<Sequence>,
    /// The bags that were damaged, salvaged or unreadable.
    pub damaged: DamagedBags,
}

impl Split {
    /// Reads `bags` as training does, damaged bags salvaged.
    fn read(bags: Vec<PathBuf>, cfg: &TrainConfig) -> Result<Self> {
        let layout = Layout::by_name(&cfg.layout)?;
        let known = cfg.known_classes()?;
        let (seqs, damaged) = load_sequences_salvaged(&bags, &layout, &known, &cfg.data.sync)?;
        Ok(Self {
            bags,
            seqs,
            damaged,
        })
    }

    /// The training split of `cfg`, which must name at least one bag.
    pub fn training(cfg: &TrainConfig) -> Result<Self> {
        Self::read(bags_of(&cfg.data.train, "training")?, cfg)
    }
}

/// Everything a run trains and validates on.
#[derive(Debug, Clone)]
pub struct TrainingData {
    /// The training takes.
    pub train: Split,
    /// The validation takes, novel-class frames unlabelled: validation measures the known
    /// classes only.
    pub val: Split,
    /// The training windows.
    pub windows: Vec<WindowRef>,
    /// Training windows left out for touching a novel-class frame.
    pub dropped_novel: usize,
}

impl TrainingData {
    /// Reads both splits of `cfg` and cuts the training windows; fails when a split has no
    /// bag or no window is left.
    pub fn load(cfg: &TrainConfig) -> Result<Self> {
        // Both bag lists first, so that a missing split fails before any bag is read.
        let train_bags = bags_of(&cfg.data.train, "training")?;
        let val_bags = bags_of(&cfg.data.val, "validation")?;
        let train = Split::read(train_bags, cfg)?;
        let mut val = Split::read(val_bags, cfg)?;
        for s in &mut val.seqs {
            for y in &mut s.labels {
                if *y == NOVEL {
                    *y = IGNORE;
                }
            }
        }
        let (windows, dropped_novel) = cut_windows(
            &train.seqs,
            cfg.data.window,
            cfg.data.stride,
            cfg.data.start_windows,
        );
        if windows.is_empty() {
            return Err(Error::Input(
                "no training window without novel-class frames".into(),
            ));
        }
        tracing::info!(
            train_takes = train.seqs.len(),
            val_takes = val.seqs.len(),
            windows = windows.len(),
            dropped_novel,
            "training data"
        );
        Ok(Self {
            train,
            val,
            windows,
            dropped_novel,
        })
    }

    /// The damaged bags of both splits; a bag in both is counted once.
    pub fn damaged(&self) -> DamagedBags {
        let mut out = self.train.damaged.clone();
        for d in &self.val.damaged {
            if !out.iter().any(|(p, _)| *p == d.0) {
                out.push(d.clone());
            }
        }
        out
    }
}

/// A training batch, what one [`super::Trainer::step`] trains on: the input, its labels and,
/// after [`Mixup`], the labels mixed in with their weight.
#[derive(Debug, Clone)]
pub struct Batch {
    x: Tensor,
    labels: Vec<i64>,
    mixed_labels: Vec<i64>,
    lam: f64,
}

impl Batch {
    /// An unmixed batch of input `x [N, C, W, V]` with per-frame model-class `labels`
    /// (`N·W`, −1 = none).
    pub fn new(x: Tensor, labels: Vec<i64>) -> Result<Self> {
        let (n, _, w, _) = x.dims4()?;
        if labels.len() != n * w {
            return Err(Error::Other(format!(
                "training batch of {n} windows of {w} frames has {} labels",
                labels.len()
            )));
        }
        Ok(Self {
            x,
            mixed_labels: labels.clone(),
            labels,
            lam: 1.0,
        })
    }

    /// The input `[N, C, W, V]`.
    pub fn x(&self) -> &Tensor {
        &self.x
    }

    /// Number of windows.
    pub fn len(&self) -> usize {
        self.x.dims()[0]
    }

    /// True without windows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Frames per window.
    pub fn frames(&self) -> usize {
        self.x.dims()[2]
    }

    /// Per-frame labels of the windows (`N·W`, −1 = none).
    pub fn labels(&self) -> &[i64] {
        &self.labels
    }

    /// Per-frame labels of the windows mixed into each (the labels themselves unmixed).
    pub fn mixed_labels(&self) -> &[i64] {
        &self.mixed_labels
    }

    /// Weight λ of [`Batch::labels`] in the mixture (1 unmixed).
    pub fn lam(&self) -> f64 {
        self.lam
    }

    /// Per frame, the label with the larger share of the mixture.
    pub fn dominant_labels(&self) -> &[i64] {
        loss::dominant_labels(&self.labels, &self.mixed_labels, self.lam)
    }
}

/// Mixup: every window of a batch blended with another of the same batch,
/// `x ← λ·x + (1 − λ)·x[perm]`, with λ ~ Beta(α, α) and a random pairing `perm`.
#[derive(Debug, Clone)]
pub struct Mixup {
    beta: Beta<f64>,
}

impl Mixup {
    /// Mixup with λ ~ Beta(`alpha`, `alpha`).
    pub fn new(alpha: f64) -> Result<Self> {
        let beta =
            Beta::new(alpha, alpha).map_err(|e| Error::Config(format!("loss.mixup_alpha: {e}")))?;
        Ok(Self { beta })
    }

    /// The Mixup of `loss`; `None` when it is off.
    pub fn from_config(loss: &LossConfig) -> Result<Option<Self>> {
        // A bad α is reported even while Mixup is off, not first when it is switched on.
        let m = Self::new(loss.mixup_alpha)?;
        Ok(loss.mixup.then_some(m))
    }

    /// Mixes an unmixed `batch`, drawing λ and then the pairing from `rng`. A batch of one
    /// window has no partner and is returned as it is.
    pub fn apply(&self, batch: Batch, rng: &mut impl Rng) -> Result<Batch> {
        let n = batch.len();
        if n < 2 {
            return Ok(batch);
        }
        let lam = self.beta.sample(rng);
        let mut perm: Vec<usize> = (0..n).collect();
        perm.shuffle(rng);
        let idx = Tensor::from_vec(
            perm.iter().map(|&p| p as u32).collect::<Vec<_>>(),
            n,
            batch.x.device(),
        )?;
        let x = ((&batch.x * lam)? + (batch.x.index_select(&idx, 0)? * (1.0 - lam))?)?;
        let mixed_labels = loss::permute_labels(&batch.labels, &perm, batch.frames());
        Ok(Batch {
            x,
            labels: batch.labels,
            mixed_labels,
            lam,
        })
    }
}

/// Assembles the batches an epoch trains on from windows of training takes: every window
/// copied (zero-padded) and augmented, then the batch mixed when Mixup is on.
pub struct Batcher<'a> {
    seqs: &'a [Sequence],
    window: usize,
    nodes: usize,
    augment: AugmentConfig,
    mixup: Option<Mixup>,
    device: Device,
}

impl<'a> Batcher<'a> {
    /// Batches of `cfg`'s windows of `seqs`, on `device`.
    pub fn new(cfg: &TrainConfig, seqs: &'a [Sequence], device: &Device) -> Result<Self> {
        Ok(Self {
            seqs,
            window: cfg.data.window,
            nodes: Layout::by_name(&cfg.layout)?.num_nodes(),
            augment: cfg.augment.clone(),
            mixup: Mixup::from_config(&cfg.loss)?,
            device: device.clone(),
        })
    }

    /// The batch of `windows`. Draws from `rng` each window's augmentation in turn, then
    /// the Mixup.
    pub fn batch(&self, windows: &[WindowRef], rng: &mut impl Rng) -> Result<Batch> {
        let (w, v) = (self.window, self.nodes);
        let mut coords = Vec::with_capacity(windows.len());
        let mut labels = Vec::with_capacity(windows.len() * w);
        for wr in windows {
            let s = self
                .seqs
                .get(wr.seq)
                .filter(|s| wr.start < s.len())
                .ok_or_else(|| Error::Other(format!("{wr:?} lies outside the training takes")))?;
            let (mut c, l) = window_data(s, wr, w, v);
            augment(&mut c, &self.augment, rng);
            coords.push(c);
            labels.extend(l);
        }
        let refs: Vec<&[f32]> = coords.iter().map(|c| c.as_slice()).collect();
        let batch = Batch::new(batch_input(&refs, w, v, &self.device)?, labels)?;
        match &self.mixup {
            Some(m) => m.apply(batch, rng),
            None => Ok(batch),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn batch(n: usize, w: usize) -> Batch {
        let x: Vec<f32> = (0..n * 3 * w).map(|i| i as f32).collect();
        let x = Tensor::from_vec(x, (n, 3, w, 1), &Device::Cpu).unwrap();
        Batch::new(x, (0..(n * w) as i64).collect()).unwrap()
    }

    #[test]
    fn a_batch_needs_a_label_per_frame() {
        let x = Tensor::zeros((2, 3, 4, 1), candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(Batch::new(x, vec![0; 7]).is_err());
    }

    #[test]
    fn mixup_blends_each_window_with_its_partner() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let plain = batch(3, 4);
        let mixed = Mixup::new(0.2)
            .unwrap()
            .apply(plain.clone(), &mut rng)
            .unwrap();
        let lam = mixed.lam();
        assert!((0.0..=1.0).contains(&lam));
        assert_eq!(mixed.labels(), plain.labels());
        let x: Vec<Vec<f32>> = plain.x().flatten_from(1).unwrap().to_vec2().unwrap();
        let y: Vec<Vec<f32>> = mixed.x().flatten_from(1).unwrap().to_vec2().unwrap();
        for i in 0..3 {
            // The partner of window i is the one whose labels were mixed in.
            let p = mixed.mixed_labels()[i * 4] as usize / 4;
            assert_eq!(
                &mixed.mixed_labels()[i * 4..i * 4 + 4],
                &plain.labels()[p * 4..p * 4 + 4]
            );
            for (j, v) in y[i].iter().enumerate() {
                let want = lam * x[i][j] as f64 + (1.0 - lam) * x[p][j] as f64;
                assert!((*v as f64 - want).abs() < 1e-4, "{v} vs {want}");
            }
        }
        // One window has no partner.
        let one = Mixup::new(0.2)
            .unwrap()
            .apply(batch(1, 4), &mut rng)
            .unwrap();
        assert_eq!((one.lam(), one.mixed_labels()), (1.0, one.labels()));
    }

    #[test]
    fn start_windows_are_front_padded_with_the_first_frame_and_unlabelled() {
        // One node, 10 frames; frame i has x = i + 1 and class i % 3.
        let seq = Sequence {
            name: "s".into(),
            coords: (0..10).flat_map(|i| [i as f32 + 1.0, 0.5, 0.5]).collect(),
            labels: (0..10).map(|i| i % 3).collect(),
        };
        let (w, _) = cut_windows(std::slice::from_ref(&seq), 6, 4, 3);
        let starts: Vec<(usize, usize)> = w.iter().map(|r| (r.start, r.lead)).collect();
        // Regular windows at 0 and 4 (the tail), then 1, 3 and 5 real frames of the start.
        assert_eq!(starts, vec![(0, 0), (4, 0), (0, 5), (0, 3), (0, 1)]);
        let (c, l) = window_data(&seq, &w[3], 6, 1);
        let xs: Vec<f32> = c.chunks(3).map(|f| f[0]).collect();
        assert_eq!(xs, vec![1.0, 1.0, 1.0, 1.0, 2.0, 3.0]);
        assert_eq!(l, vec![IGNORE, IGNORE, IGNORE, 0, 1, 2]);
        // A novel frame among a start window's real frames drops it.
        let mut novel = seq.clone();
        novel.labels[2] = NOVEL;
        let (w, dropped) = cut_windows(std::slice::from_ref(&novel), 6, 4, 3);
        assert_eq!(
            dropped, 3,
            "the window at 0 and the start windows with 3 and 5 frames"
        );
        assert_eq!(w.len(), 2);
    }
}
