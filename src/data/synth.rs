//! The synthetic open-world benchmark.
//!
//! Real Bimacs and H2O recordings cannot be shipped, so owas carries a generator whose motion
//! has the structure of the real data: parametric bodies and hands driven by motion primitives
//! (minimum-jerk reaches plus per-class stroke signatures), objects that are rigidly carried by
//! the hand that holds them, task scripts in the style of the real tasks, and nuisance variation
//! across subjects (scale, tempo, handedness, sensor noise, dropouts, flicker, label noise).
//!
//! Novel classes ([`Layout::novel_classes`]) occur only in the test subject's takes. The split
//! is by subject: the test subject's takes are [`Split::Test`]; from the training subjects one
//! take per task is [`Split::Val`]; everything else is [`Split::Train`].
//!
//! Everything is a pure function of [`SynthConfig`] (seed included): each recording draws from
//! its own ChaCha stream keyed by (seed, subject, task, take), so takes can be generated in any
//! order, alone or all together, with the same result.

mod bimacs;
mod h2o;

use std::collections::BTreeMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::data::{Split, Take};
use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::msg::{FrameLabel, Header, Object, Objects, Point, Skeleton, Time};

/// Version of the generator, recorded in every take so that bags made by different versions
/// are never silently mixed.
pub const GENERATOR_VERSION: &str = "owas-synth/2";

/// The knobs of the synthetic benchmark. Lengths are in millimetres for both layouts (H2O
/// output is converted to metres), times in seconds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthConfig {
    /// Layout to generate (`bimacs` or `h2o`).
    pub layout: String,
    /// Master seed; every random draw derives from it.
    pub seed: u64,
    /// Number of subjects (numbered 1..=subjects).
    pub subjects: usize,
    /// The subject whose takes form the test split (and the only one with novel classes).
    pub test_subject: usize,
    /// Recordings per task and subject.
    pub takes_per_task: usize,
    /// Task names to generate; empty = every task of the layout.
    pub tasks: Vec<String>,
    /// Subjects who are left-handed (their dominant hand is the left one).
    pub left_handed: Vec<usize>,
    /// Range of the per-subject body/hand scale factor.
    pub scale: [f64; 2],
    /// Range of the per-subject tempo factor (multiplies every duration).
    pub tempo: [f64; 2],
    /// Range of the per-subject Gaussian sensor noise σ, in mm.
    pub noise_mm: [f64; 2],
    /// Fraction of joint observations that are missing (confidence 0, zeros).
    pub dropout: f64,
    /// Mean length of a dropout burst, in frames.
    pub dropout_burst: f64,
    /// Fraction of object observations that are missing (the object is not in the message).
    pub flicker: f64,
    /// Mean length of an object flicker, in frames.
    pub flicker_burst: f64,
    /// Segment boundaries of the labels move by up to this many frames.
    pub label_jitter: usize,
    /// 0 = similar known classes (cut/saw/hammer; stir toward small fast circles) draw their
    /// amplitudes, frequencies and directions from disjoint ranges; 1 = from the same range.
    /// Novel classes always keep their own ranges: they differ from every known class by
    /// construction.
    pub overlap: f64,
    /// Range of the idle/background gaps between primitives, in seconds.
    pub gap_s: [f64; 2],
    /// Bimacs only: also emit the mirrored left-hand sequence of every recording.
    pub both_hands: bool,
    /// H2O only: scale of the head-mounted camera's motion (0 = static camera).
    pub camera_motion: f64,
    /// Every subject, not only the test subject, runs the novel variants and the test-only
    /// tasks, so the novel classes occur in training and validation too and a training
    /// config's `data.novel_classes` decides which classes are held out (studies with fewer
    /// held-out classes than the layout's). Off, the default, gives the paper's protocol.
    #[serde(default, skip_serializing_if = "is_false")]
    pub novel_in_train: bool,
}

fn is_false(b: &bool) -> bool {
    !*b
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self::for_layout("bimacs").unwrap_or_else(|_| unreachable_default())
    }
}

/// Missing keys take the defaults of the config's `layout` (Bimacs when it names none), so a
/// file, or `--set layout=h2o` alone, gives a complete config; unknown keys are an error.
impl crate::config::Loadable for SynthConfig {
    fn prepare(tree: &mut serde_norway::Value) -> std::result::Result<(), String> {
        let layout = match tree.get("layout") {
            None => "bimacs",
            Some(v) => v.as_str().ok_or("layout: expected a layout name")?,
        };
        let defaults = Self::for_layout(layout).map_err(|e| e.to_string())?;
        let serde_norway::Value::Mapping(mut merged) =
            serde_norway::to_value(defaults).map_err(|e| e.to_string())?
        else {
            return Err("the layout defaults are not a mapping".into());
        };
        if let serde_norway::Value::Mapping(m) = std::mem::take(tree) {
            merged.extend(m);
        }
        *tree = serde_norway::Value::Mapping(merged);
        Ok(())
    }

    fn check(&self) -> Result<()> {
        self.validate()
    }
}

/// Bimacs defaults, written out so that `Default` needs no fallible lookup.
fn unreachable_default() -> SynthConfig {
    SynthConfig {
        layout: "bimacs".into(),
        seed: 7,
        subjects: 6,
        test_subject: 1,
        takes_per_task: 3,
        tasks: vec![],
        left_handed: vec![4],
        scale: [0.85, 1.15],
        tempo: [0.75, 1.35],
        noise_mm: [5.0, 15.0],
        dropout: 0.03,
        dropout_burst: 4.0,
        flicker: 0.02,
        flicker_burst: 4.0,
        label_jitter: 2,
        overlap: 0.5,
        gap_s: [0.3, 1.5],
        both_hands: true,
        camera_motion: 0.0,
        novel_in_train: false,
    }
}

impl SynthConfig {
    /// The documented defaults of `layout` (also in `config/synth_<layout>.yaml`).
    pub fn for_layout(layout: &str) -> Result<SynthConfig> {
        let base = unreachable_default();
        match layout {
            "bimacs" => Ok(base),
            "h2o" => Ok(SynthConfig {
                layout: "h2o".into(),
                subjects: 4,
                test_subject: 4,
                left_handed: vec![3],
                noise_mm: [2.0, 6.0],
                dropout: 0.02,
                flicker: 0.01,
                label_jitter: 3,
                gap_s: [0.3, 1.2],
                both_hands: false,
                camera_motion: 1.0,
                ..base
            }),
            other => Err(Error::UnknownLayout(other.to_string())),
        }
    }

    /// Checks ranges and cross-field consistency.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        let layout = Layout::by_name(&self.layout)?;
        if self.subjects < 2 {
            return bad("synth: need at least 2 subjects (one for test)".into());
        }
        if self.test_subject < 1 || self.test_subject > self.subjects {
            return bad(format!(
                "synth: test_subject {} not in 1..={}",
                self.test_subject, self.subjects
            ));
        }
        if self.takes_per_task < 1 {
            return bad("synth: takes_per_task must be >= 1".into());
        }
        for (name, r, lo) in [
            ("scale", self.scale, 0.1),
            ("tempo", self.tempo, 0.1),
            ("noise_mm", self.noise_mm, 0.0),
            ("gap_s", self.gap_s, 0.0),
        ] {
            if !(r[0].is_finite() && r[1].is_finite() && r[0] >= lo && r[0] <= r[1]) {
                return bad(format!(
                    "synth: {name} must be an increasing range >= {lo}, got {r:?}"
                ));
            }
        }
        for (name, v) in [
            ("dropout", self.dropout),
            ("flicker", self.flicker),
            ("overlap", self.overlap),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return bad(format!("synth: {name} must be in [0, 1], got {v}"));
            }
        }
        if self.dropout >= 0.5 || self.flicker >= 0.5 {
            return bad("synth: dropout and flicker must be below 0.5".into());
        }
        if self.dropout_burst < 1.0 || self.flicker_burst < 1.0 {
            return bad("synth: burst lengths must be >= 1 frame".into());
        }
        if !(0.0..=10.0).contains(&self.camera_motion) {
            return bad("synth: camera_motion must be in [0, 10]".into());
        }
        let known = task_names(&layout.name);
        for t in &self.tasks {
            if !known.contains(&t.as_str()) {
                return bad(format!(
                    "synth: unknown task `{t}` for {} (known: {})",
                    layout.name,
                    known.join(", ")
                ));
            }
        }
        Ok(())
    }

    /// The knobs as one JSON line, for take metadata.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }
}

/// Task names of a layout, in generation order.
pub fn task_names(layout: &str) -> Vec<&'static str> {
    match layout {
        "bimacs" => bimacs::TASKS.iter().map(|t| t.name).collect(),
        "h2o" => h2o::TASKS.iter().map(|t| t.name).collect(),
        _ => vec![],
    }
}

/// Which hand's labels a sequence carries (Bimacs makes one sequence per hand).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Hand {
    Right,
    Left,
}

/// One sequence to generate: the plan entry behind one [`Take`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TakeSpec {
    /// Subject number, 1-based.
    pub subject: usize,
    /// Task name (see [`task_names`]).
    pub task: String,
    /// Index of the recording within (subject, task).
    pub take: usize,
    /// Labelled hand (Bimacs); H2O sequences carry both hands and use `Right`.
    pub hand: Hand,
    pub split: Split,
    /// Whether the task runs its test-only (novel) variant.
    pub novel_variant: bool,
}

impl TakeSpec {
    /// Stable take name, unique within a data set.
    pub fn name(&self, layout: &str) -> String {
        match layout {
            "bimacs" => format!(
                "s{}_{}_t{}_{}",
                self.subject,
                self.task,
                self.take,
                if self.hand == Hand::Right { "r" } else { "l" }
            ),
            _ => format!("s{}_{}_t{}", self.subject, self.task, self.take),
        }
    }
}

/// Every sequence the config asks for, in a fixed order, with its split.
pub fn plan(cfg: &SynthConfig) -> Result<Vec<TakeSpec>> {
    cfg.validate()?;
    let all = task_names(&cfg.layout);
    let tasks: Vec<&str> = if cfg.tasks.is_empty() {
        all.clone()
    } else {
        all.iter()
            .copied()
            .filter(|t| cfg.tasks.iter().any(|c| c == t))
            .collect()
    };
    let train_subjects: Vec<usize> = (1..=cfg.subjects)
        .filter(|&s| s != cfg.test_subject)
        .collect();
    let hands: &[Hand] = if cfg.layout == "bimacs" && cfg.both_hands {
        &[Hand::Right, Hand::Left]
    } else {
        &[Hand::Right]
    };
    let mut out = Vec::new();
    for subject in 1..=cfg.subjects {
        let is_test = subject == cfg.test_subject;
        for (ti, &task) in tasks.iter().enumerate() {
            let info = task_info(&cfg.layout, task);
            if !is_test && info.test_only && !cfg.novel_in_train {
                continue;
            }
            // One validation recording per task, rotating over the training subjects.
            let val_subject = train_subjects[ti % train_subjects.len()];
            for take in 0..cfg.takes_per_task {
                let split = if is_test {
                    Split::Test
                } else if subject == val_subject
                    && take == 0
                    && train_subjects.len() * cfg.takes_per_task > 1
                {
                    Split::Val
                } else {
                    Split::Train
                };
                for &hand in hands {
                    out.push(TakeSpec {
                        subject,
                        task: task.to_string(),
                        take,
                        hand,
                        split,
                        novel_variant: (is_test || cfg.novel_in_train) && info.has_novel_variant,
                    });
                }
            }
        }
    }
    Ok(out)
}

/// Static facts about a task.
#[derive(Debug, Clone, Copy)]
pub(crate) struct TaskInfo {
    pub name: &'static str,
    /// Only generated for the test subject (its main action is novel).
    pub test_only: bool,
    /// The test subject runs a variant containing novel actions.
    pub has_novel_variant: bool,
}

fn task_info(layout: &str, task: &str) -> TaskInfo {
    let list: &[TaskInfo] = if layout == "bimacs" {
        &bimacs::TASKS
    } else {
        &h2o::TASKS
    };
    list.iter()
        .copied()
        .find(|t| t.name == task)
        .unwrap_or(TaskInfo {
            name: "unknown",
            test_only: false,
            has_novel_variant: false,
        })
}

/// Generates one sequence.
pub fn generate_take(cfg: &SynthConfig, spec: &TakeSpec) -> Result<Take> {
    let layout = Layout::by_name(&cfg.layout)?;
    let subject = SubjectParams::draw(cfg, spec.subject);
    let mut rng = take_rng(cfg.seed, spec);
    let sim = match cfg.layout.as_str() {
        "bimacs" => bimacs::simulate(cfg, &subject, spec, &mut rng)?,
        "h2o" => h2o::simulate(cfg, &subject, spec, &mut rng)?,
        other => return Err(Error::UnknownLayout(other.to_string())),
    };
    let mut meta = BTreeMap::new();
    meta.insert("generator".into(), GENERATOR_VERSION.into());
    meta.insert("seed".into(), cfg.seed.to_string());
    meta.insert("synth_config".into(), cfg.to_json());
    meta.insert("task".into(), spec.task.clone());
    meta.insert("take_index".into(), spec.take.to_string());
    meta.insert("hand".into(), format!("{:?}", spec.hand).to_lowercase());
    meta.insert("novel_variant".into(), spec.novel_variant.to_string());
    meta.insert(
        "subject_params".into(),
        serde_json::to_string(&subject).unwrap_or_default(),
    );
    Ok(to_take(&layout, spec, sim, meta))
}

/// Every sequence of the plan, generated lazily in plan order.
pub fn takes(cfg: &SynthConfig) -> Result<impl Iterator<Item = Result<Take>> + '_> {
    let specs = plan(cfg)?;
    Ok(specs.into_iter().map(move |s| generate_take(cfg, &s)))
}

/// Every sequence of the plan, in memory.
pub fn generate(cfg: &SynthConfig) -> Result<Vec<Take>> {
    takes(cfg)?.collect()
}

/// Per-subject nuisance parameters, drawn from the subject's own stream.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SubjectParams {
    pub id: usize,
    pub scale: f64,
    pub tempo: f64,
    pub left_handed: bool,
    /// Sensor noise σ in mm.
    pub noise_mm: f64,
    /// Elbow swivel angle (rad) of the 2-link arm IK (Bimacs).
    pub swivel: f64,
    /// Seed of the subject's style (stroke frequencies and amplitudes per class).
    pub style_seed: u64,
}

impl SubjectParams {
    /// Draws the subject's parameters; the same (seed, subject) always gives the same person.
    pub fn draw(cfg: &SynthConfig, subject: usize) -> SubjectParams {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(&[cfg.seed, 0x5u64, subject as u64]));
        SubjectParams {
            id: subject,
            scale: uniform(&mut rng, cfg.scale),
            tempo: uniform(&mut rng, cfg.tempo),
            left_handed: cfg.left_handed.contains(&subject),
            noise_mm: uniform(&mut rng, cfg.noise_mm),
            swivel: uniform(&mut rng, [0.15, 0.7]),
            style_seed: rng.random(),
        }
    }
}

/// SplitMix64 over a list of words: a stable, well-mixed seed for a (seed, tag, …) key.
pub(crate) fn mix(words: &[u64]) -> u64 {
    let mut h: u64 = 0x243F_6A88_85A3_08D3;
    for &w in words {
        h ^= w;
        h = h.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = h;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        h = z ^ (z >> 31);
    }
    h
}

fn str_hash(s: &str) -> u64 {
    mix(&s.bytes().map(u64::from).collect::<Vec<_>>())
}

/// The stream of one recording; both hands' sequences of a Bimacs recording share it, so they
/// show the same motion and the same noise.
fn take_rng(seed: u64, spec: &TakeSpec) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(mix(&[
        seed,
        0x7A4E,
        spec.subject as u64,
        str_hash(&spec.task),
        spec.take as u64,
    ]))
}

/// Uniform draw from `[lo, hi]` (a degenerate range returns `lo`).
pub(crate) fn uniform(rng: &mut impl Rng, r: [f64; 2]) -> f64 {
    if r[1] > r[0] {
        rng.random_range(r[0]..=r[1])
    } else {
        r[0]
    }
}

/// Range of a class whose similar class has range `other`: with `overlap` 1 both use the
/// union, with 0 each keeps its own.
pub(crate) fn overlapped(own: [f64; 2], other: [f64; 2], overlap: f64) -> [f64; 2] {
    let o = overlap.clamp(0.0, 1.0);
    [
        own[0] + (own[0].min(other[0]) - own[0]) * o,
        own[1] + (own[1].max(other[1]) - own[1]) * o,
    ]
}

/// Minimum-jerk interpolation profile on [0, 1].
pub(crate) fn min_jerk(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)
}

/// Smooth 0 → 1 → 0 envelope with ramps of `ramp` (fraction of the segment) at both ends,
/// so oscillations start and stop without jumps.
pub(crate) fn envelope(t: f64, ramp: f64) -> f64 {
    let r = ramp.max(1e-6);
    min_jerk(t / r).min(min_jerk((1.0 - t) / r))
}

/// One simulated frame in the layout's node order (joints, then object data).
#[derive(Debug, Clone, Default)]
pub(crate) struct SimFrame {
    /// Joint positions in mm (layout frame) and confidence (0 = missing).
    pub joints: Vec<[f64; 3]>,
    pub conf: Vec<f32>,
    /// Objects seen this frame: (class label, centre, optional 8 corners), in mm.
    pub objects: Vec<SimObject>,
}

/// An object observation of a simulated frame.
#[derive(Debug, Clone)]
pub(crate) struct SimObject {
    pub label: String,
    pub instance: i32,
    pub centre: [f64; 3],
    pub corners: Vec<[f64; 3]>,
}

/// A simulated sequence: frames plus one layout class id per frame.
#[derive(Debug, Clone, Default)]
pub(crate) struct SimTake {
    pub frames: Vec<SimFrame>,
    pub labels: Vec<i32>,
}

/// Adds Gaussian sensor noise and bursty joint dropouts (a two-state Markov chain per joint
/// whose stationary missing fraction is `cfg.dropout`).
pub(crate) fn add_joint_nuisance(
    frames: &mut [SimFrame],
    sigma_mm: f64,
    cfg: &SynthConfig,
    rng: &mut impl Rng,
) {
    let Some(nj) = frames.first().map(|f| f.joints.len()) else {
        return;
    };
    let normal = Normal::new(0.0, sigma_mm.max(1e-9)).ok();
    let p_end = 1.0 / cfg.dropout_burst.max(1.0);
    let p_start = if cfg.dropout > 0.0 {
        cfg.dropout * p_end / (1.0 - cfg.dropout)
    } else {
        0.0
    };
    let mut missing = vec![false; nj];
    for f in frames.iter_mut() {
        for j in 0..nj {
            missing[j] = if missing[j] {
                !rng.random_bool(p_end.min(1.0))
            } else {
                rng.random_bool(p_start.min(1.0))
            };
            if let (Some(n), true) = (normal.as_ref(), sigma_mm > 0.0) {
                for c in 0..3 {
                    f.joints[j][c] += n.sample(rng);
                }
            }
            if missing[j] {
                f.joints[j] = [0.0; 3];
                f.conf[j] = 0.0;
            }
        }
    }
}

/// Adds noise to object observations (one rigid offset per object, so box corners stay a box)
/// and drops objects for bursts of frames.
pub(crate) fn add_object_nuisance(
    frames: &mut [SimFrame],
    sigma_mm: f64,
    cfg: &SynthConfig,
    rng: &mut impl Rng,
) {
    let normal = Normal::new(0.0, sigma_mm.max(1e-9)).ok();
    let p_end = 1.0 / cfg.flicker_burst.max(1.0);
    let p_start = if cfg.flicker > 0.0 {
        cfg.flicker * p_end / (1.0 - cfg.flicker)
    } else {
        0.0
    };
    let mut gone: BTreeMap<String, bool> = BTreeMap::new();
    for f in frames.iter_mut() {
        f.objects.retain_mut(|o| {
            let g = gone.entry(o.label.clone()).or_insert(false);
            *g = if *g {
                !rng.random_bool(p_end.min(1.0))
            } else {
                rng.random_bool(p_start.min(1.0))
            };
            if let (Some(n), true) = (normal.as_ref(), sigma_mm > 0.0) {
                let d = [n.sample(rng), n.sample(rng), n.sample(rng)];
                for c in 0..3 {
                    o.centre[c] += d[c];
                }
                for k in o.corners.iter_mut() {
                    for c in 0..3 {
                        k[c] += d[c] + 0.3 * n.sample(rng);
                    }
                }
            }
            !*g
        });
    }
}

/// Moves every label boundary by a random offset in `[-k, k]` frames, never letting a
/// segment shrink below one frame: real annotations are not frame-accurate.
pub(crate) fn jitter_labels(labels: &mut [i32], k: usize, rng: &mut impl Rng) {
    if k == 0 || labels.len() < 3 {
        return;
    }
    let orig = labels.to_vec();
    let bounds: Vec<usize> = (1..orig.len())
        .filter(|&i| orig[i] != orig[i - 1])
        .collect();
    for (bi, &b) in bounds.iter().enumerate() {
        let prev = if bi == 0 { 0 } else { bounds[bi - 1] };
        let next = bounds.get(bi + 1).copied().unwrap_or(orig.len());
        let room_left = (b - prev).saturating_sub(1) / 2;
        let room_right = (next - b).saturating_sub(1) / 2;
        let d = rng.random_range(-(k as i64)..=(k as i64));
        if d > 0 {
            let d = (d as usize).min(room_right);
            for l in labels.iter_mut().skip(b).take(d) {
                *l = orig[b - 1];
            }
        } else if d < 0 {
            let d = ((-d) as usize).min(room_left);
            for l in labels.iter_mut().take(b).skip(b - d) {
                *l = orig[b];
            }
        }
    }
}

/// Stamp of frame `i` at `fps`, from 0.
pub(crate) fn stamp(i: usize, fps: f64) -> Time {
    Time::from_nanos((i as f64 * 1e9 / fps).round() as i64)
}

fn to_take(layout: &Layout, spec: &TakeSpec, sim: SimTake, meta: BTreeMap<String, String>) -> Take {
    // Bimacs is in mm; H2O in metres.
    let unit = if layout.unit == "m" { 1e-3 } else { 1.0 };
    let frame_id = if layout.name == "h2o" {
        "cam4"
    } else {
        "camera"
    };
    let joint_names: Vec<String> = layout.node_names[..layout.num_joints].to_vec();
    let pt = |p: &[f64; 3]| Point {
        x: p[0] * unit,
        y: p[1] * unit,
        z: p[2] * unit,
    };
    let mut take = Take {
        name: spec.name(&layout.name),
        layout: layout.name.clone(),
        split: Some(spec.split),
        subject: Some(format!("subject_{}", spec.subject)),
        meta,
        ..Default::default()
    };
    for (i, f) in sim.frames.iter().enumerate() {
        let header = Header {
            stamp: stamp(i, layout.fps),
            frame_id: frame_id.to_string(),
        };
        take.skeletons.push(Skeleton {
            header: header.clone(),
            joint_names: joint_names.clone(),
            positions: f.joints.iter().map(pt).collect(),
            confidence: f.conf.clone(),
        });
        take.objects.push(Objects {
            header: header.clone(),
            objects: f
                .objects
                .iter()
                .map(|o| Object {
                    label: o.label.clone(),
                    instance_id: o.instance,
                    center: pt(&o.centre),
                    corners: o.corners.iter().map(pt).collect(),
                    confidence: 1.0,
                })
                .collect(),
        });
        let id = sim.labels.get(i).copied().unwrap_or(-1);
        take.labels.push(FrameLabel {
            stamp: header.stamp,
            label_id: id,
            label_name: usize::try_from(id)
                .ok()
                .and_then(|c| layout.class_names.get(c).cloned())
                .unwrap_or_default(),
        });
    }
    take
}

/// Number of frames of a primitive lasting `dur_s` seconds at the subject's tempo.
pub(crate) fn frames_of(dur_s: f64, tempo: f64, fps: f64) -> usize {
    ((dur_s * tempo * fps).round() as usize).max(2)
}
