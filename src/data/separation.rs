//! How far each novel class is from the known ones, in motion.
//!
//! An open-world benchmark is only a test if every novel class is a motion of its own (not a
//! known motion under a new name) and yet not trivially told apart. This module measures both
//! with deliberately simple tools, on the frames the model sees
//! ([`crate::stream::assemble_take`]):
//!
//! * **Windows.** Every ground-truth run of one class (label runs of at least
//!   [`SeparationConfig::min_s`]) is cut into near-equal windows of at most
//!   [`SeparationConfig::window_s`]; each window is one sample.
//! * **Motion statistics per window** ([`FEATURES_BIMACS`], [`FEATURES_H2O`]), per tracked
//!   hand: the wrist velocity's mean and spread per axis, the wrist height (Bimacs: above
//!   MidHip), the dominant frequency of the wrist velocity (0.3–6 Hz), the nearest object's
//!   mean distance to the wrist and its speed relative to the wrist (the object nearest the
//!   wrist over the window: the held one while something is held), and the speed spread of the
//!   elbow (Bimacs) or the mean and spread of the finger aperture (H2O, mean fingertip–wrist
//!   distance) and the speed of the fingertips' centre relative to the wrist (H2O).
//!   H2O has two hands: the one nearer the object comes first. Missing nodes
//!   (zeros) are left out of every statistic.
//! * **Nearest known class** of a novel class: the known class whose window centroid is
//!   nearest the novel class's centroid, features standardised over every window.
//! * **Pairwise separation**: a nearest-centroid classifier on the windows of the two classes
//!   only, under leave-one-recording-out (every window of one recording — for Bimacs both
//!   hands' sequences of it — is classified by centroids fitted, and standardised, on the
//!   windows of every other recording). The score is the balanced accuracy (mean of the two
//!   classes' recalls), so the usually much larger known class cannot dominate it; 50 % is
//!   chance. Known-class windows come from every split, novel ones exist only in test.
//!
//! The band the benchmark aims for is 70–90 %: distinct by construction, not trivially so.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::Take;
use crate::error::{Error, Result};
use crate::layout::{Layout, ObjectNodes};
use crate::stream::{assemble_take, SyncConfig};

/// Feature names of the Bimacs layout (one tracked arm), in vector order.
pub const FEATURES_BIMACS: [&str; 11] = [
    "wrist_vel_mean_x",
    "wrist_vel_mean_y",
    "wrist_vel_mean_z",
    "wrist_vel_sd_x",
    "wrist_vel_sd_y",
    "wrist_vel_sd_z",
    "wrist_height",
    "wrist_freq_hz",
    "object_dist",
    "object_rel_speed",
    "elbow_speed_sd",
];

/// Feature names of the H2O layout, per hand (`a_`: the hand nearer the object, `b_`: the
/// other), in vector order.
pub const FEATURES_H2O: [&str; 26] = [
    "a_wrist_vel_mean_x",
    "a_wrist_vel_mean_y",
    "a_wrist_vel_mean_z",
    "a_wrist_vel_sd_x",
    "a_wrist_vel_sd_y",
    "a_wrist_vel_sd_z",
    "a_wrist_height",
    "a_wrist_freq_hz",
    "a_object_dist",
    "a_object_rel_speed",
    "a_aperture_mean",
    "a_aperture_sd",
    "a_tip_rel_speed",
    "b_wrist_vel_mean_x",
    "b_wrist_vel_mean_y",
    "b_wrist_vel_mean_z",
    "b_wrist_vel_sd_x",
    "b_wrist_vel_sd_y",
    "b_wrist_vel_sd_z",
    "b_wrist_height",
    "b_wrist_freq_hz",
    "b_object_dist",
    "b_object_rel_speed",
    "b_aperture_mean",
    "b_aperture_sd",
    "b_tip_rel_speed",
];

/// Windowing of the ground-truth runs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SeparationConfig {
    /// Longest window, in seconds; longer runs are cut into near-equal windows.
    pub window_s: f64,
    /// Shortest run that counts, in seconds.
    pub min_s: f64,
}

impl Default for SeparationConfig {
    fn default() -> Self {
        SeparationConfig {
            window_s: 1.0,
            min_s: 0.5,
        }
    }
}

/// One window's statistics.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    pub class: usize,
    /// Index of the recording it comes from (the leave-one-out group).
    pub recording: usize,
    pub features: Vec<f64>,
}

/// A novel class against its nearest known class.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NovelSeparation {
    pub novel: String,
    /// Windows of the novel class.
    pub novel_windows: usize,
    /// The known class with the nearest window centroid.
    pub nearest_known: String,
    /// Distance of the two centroids (standardised features).
    pub centroid_distance: f64,
    /// Windows of the nearest known class.
    pub known_windows: usize,
    /// Balanced leave-one-recording-out accuracy of a two-class nearest-centroid classifier.
    pub pairwise_accuracy: f64,
    /// Recall on the novel class's windows.
    pub novel_recall: f64,
    /// Recall on the known class's windows.
    pub known_recall: f64,
    /// The known class hardest to tell from the novel one (lowest pairwise accuracy) and that
    /// accuracy: a check that the centroid-nearest class is indeed the close one.
    pub hardest_known: String,
    pub hardest_accuracy: f64,
}

/// The separation of every novel class of a data set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeparationReport {
    pub layout: String,
    pub config: SeparationConfig,
    pub features: Vec<String>,
    pub protocol: String,
    /// Recordings and windows used.
    pub recordings: usize,
    pub windows: usize,
    pub novel: Vec<NovelSeparation>,
    /// Novel classes seen in fewer than two recordings: leave-one-recording-out cannot
    /// score them.
    pub too_few_recordings: Vec<String>,
}

/// Tracked nodes of a layout.
struct Limb {
    wrist: usize,
    elbow: Option<usize>,
    root: Option<usize>,
    tips: Vec<usize>,
}

fn limbs(layout: &Layout) -> Result<Vec<Limb>> {
    match layout.name.as_str() {
        "bimacs" => Ok(vec![Limb {
            wrist: 4,
            elbow: Some(3),
            root: Some(5),
            tips: vec![],
        }]),
        "h2o" => Ok([0usize, 21]
            .iter()
            .map(|&w| Limb {
                wrist: w,
                elbow: None,
                root: None,
                tips: vec![w + 4, w + 8, w + 12, w + 16, w + 20],
            })
            .collect()),
        other => Err(Error::UnknownLayout(other.to_string())),
    }
}

/// The feature names of a layout.
pub fn feature_names(layout: &Layout) -> Vec<String> {
    let names: &[&str] = if layout.name == "h2o" {
        &FEATURES_H2O
    } else {
        &FEATURES_BIMACS
    };
    names.iter().map(|s| s.to_string()).collect()
}

type P3 = [f64; 3];

fn sub(a: P3, b: P3) -> P3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn norm(a: P3) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

/// Node positions of one frame in mm; `None` where the node is missing (all zeros).
struct Frames<'a> {
    coords: &'a [f32],
    v: usize,
    unit: f64,
}

impl Frames<'_> {
    fn at(&self, t: usize, node: usize) -> Option<P3> {
        let o = (t * self.v + node) * 3;
        let p = &self.coords[o..o + 3];
        if p.iter().all(|&x| x == 0.0) {
            None
        } else {
            Some([
                p[0] as f64 * self.unit,
                p[1] as f64 * self.unit,
                p[2] as f64 * self.unit,
            ])
        }
    }
    fn mean_of(&self, t: usize, nodes: &[usize]) -> Option<P3> {
        let mut s = [0.0; 3];
        for &n in nodes {
            let p = self.at(t, n)?;
            for k in 0..3 {
                s[k] += p[k] / nodes.len() as f64;
            }
        }
        Some(s)
    }
}

/// Mean and standard deviation of a sample (0, 0 when empty).
fn mean_sd(x: &[f64]) -> (f64, f64) {
    if x.is_empty() {
        return (0.0, 0.0);
    }
    let m = x.iter().sum::<f64>() / x.len() as f64;
    let v = x.iter().map(|a| (a - m).powi(2)).sum::<f64>() / x.len() as f64;
    (m, v.sqrt())
}

/// Frequency (Hz, 0.3–6) of the largest summed periodogram power of the velocity axes.
fn dominant_freq(vel: &[P3], fps: f64) -> f64 {
    if vel.len() < 6 {
        return 0.0;
    }
    let n = vel.len();
    let mut mean = [0.0; 3];
    for v in vel {
        for k in 0..3 {
            mean[k] += v[k] / n as f64;
        }
    }
    let mut best = (0.0, 0.0);
    let mut f = 0.3;
    while f <= 6.0 + 1e-9 && f < fps / 2.0 {
        let w = 2.0 * std::f64::consts::PI * f / fps;
        let mut power = 0.0;
        for k in 0..3 {
            let (mut c, mut s) = (0.0, 0.0);
            for (i, v) in vel.iter().enumerate() {
                let x = v[k] - mean[k];
                c += x * (w * i as f64).cos();
                s += x * (w * i as f64).sin();
            }
            power += c * c + s * s;
        }
        if power > best.1 {
            best = (f, power);
        }
        f += 0.05;
    }
    best.0
}

/// Statistics of frames `a..b` for one limb, given the object tracks.
fn limb_features(
    fr: &Frames<'_>,
    limb: &Limb,
    objects: &[Vec<usize>],
    a: usize,
    b: usize,
    fps: f64,
) -> Vec<f64> {
    let wrist = |t: usize| fr.at(t, limb.wrist);
    let rel = |t: usize| -> Option<P3> {
        let w = wrist(t)?;
        match limb.root {
            Some(r) => Some(sub(w, fr.at(t, r)?)),
            None => Some(w),
        }
    };
    // Velocities from consecutive frames where both are present.
    let mut vel: Vec<P3> = vec![];
    for t in a..b.saturating_sub(1) {
        if let (Some(p), Some(q)) = (rel(t), rel(t + 1)) {
            let d = sub(q, p);
            vel.push([d[0] * fps, d[1] * fps, d[2] * fps]);
        }
    }
    let mut out = vec![];
    let axis: Vec<(f64, f64)> = (0..3)
        .map(|k| mean_sd(&vel.iter().map(|v| v[k]).collect::<Vec<_>>()))
        .collect();
    out.extend(axis.iter().map(|m| m.0));
    out.extend(axis.iter().map(|m| m.1));
    let heights: Vec<f64> = (a..b).filter_map(|t| rel(t).map(|p| p[1])).collect();
    out.push(mean_sd(&heights).0);
    out.push(dominant_freq(&vel, fps));
    // The object nearest the wrist over the window.
    let mut best: Option<(f64, &Vec<usize>)> = None;
    for o in objects {
        let d: Vec<f64> = (a..b)
            .filter_map(|t| Some(norm(sub(fr.mean_of(t, o)?, wrist(t)?))))
            .collect();
        if d.len() * 2 < b - a {
            continue;
        }
        let m = mean_sd(&d).0;
        if best.is_none_or(|(bd, _)| m < bd) {
            best = Some((m, o));
        }
    }
    match best {
        Some((dist, o)) => {
            let offs: Vec<Option<P3>> = (a..b)
                .map(|t| Some(sub(fr.mean_of(t, o)?, wrist(t)?)))
                .collect();
            let speeds: Vec<f64> = offs
                .windows(2)
                .filter_map(|w| Some(norm(sub(w[1]?, w[0]?)) * fps))
                .collect();
            out.push(dist);
            out.push(mean_sd(&speeds).0);
        }
        None => out.extend([0.0, 0.0]),
    }
    if let Some(e) = limb.elbow {
        let mut ev: Vec<f64> = vec![];
        for t in a..b.saturating_sub(1) {
            if let (Some(p), Some(q)) = (fr.at(t, e), fr.at(t + 1, e)) {
                ev.push(norm(sub(q, p)) * fps);
            }
        }
        out.push(mean_sd(&ev).1);
    }
    if !limb.tips.is_empty() {
        let ap: Vec<f64> = (a..b)
            .filter_map(|t| {
                let w = wrist(t)?;
                let d: Option<Vec<f64>> = limb
                    .tips
                    .iter()
                    .map(|&k| Some(norm(sub(fr.at(t, k)?, w))))
                    .collect();
                let d = d?;
                Some(d.iter().sum::<f64>() / d.len() as f64)
            })
            .collect();
        let (m, s) = mean_sd(&ap);
        out.push(m);
        out.push(s);
        let tips: Vec<Option<P3>> = (a..b)
            .map(|t| Some(sub(fr.mean_of(t, &limb.tips)?, wrist(t)?)))
            .collect();
        let speeds: Vec<f64> = tips
            .windows(2)
            .filter_map(|w| Some(norm(sub(w[1]?, w[0]?)) * fps))
            .collect();
        out.push(mean_sd(&speeds).0);
    }
    out
}

/// Cuts the label runs of one assembled sequence into windows and computes their statistics.
pub fn windows_of(
    layout: &Layout,
    coords: &[f32],
    labels: &[i64],
    recording: usize,
    cfg: &SeparationConfig,
) -> Result<Vec<Window>> {
    let v = layout.num_nodes();
    if coords.len() != labels.len() * v * 3 {
        return Err(Error::Input(format!(
            "separation: {} coordinates do not match {} frames of {v} nodes",
            coords.len(),
            labels.len()
        )));
    }
    let unit = if layout.unit == "m" { 1000.0 } else { 1.0 };
    let fr = Frames { coords, v, unit };
    let objects: Vec<Vec<usize>> = match &layout.objects {
        ObjectNodes::Centres { classes } => (0..classes.len())
            .map(|k| vec![layout.num_joints + k])
            .collect(),
        ObjectNodes::BoxCorners { .. } => vec![(layout.num_joints..v).collect()],
    };
    let limbs = limbs(layout)?;
    let fps = layout.fps;
    let max_len = ((cfg.window_s * fps).round() as usize).max(2);
    let min_len = ((cfg.min_s * fps).round() as usize).max(3);
    let mut out = vec![];
    let mut start = 0;
    while start < labels.len() {
        let mut end = start + 1;
        while end < labels.len() && labels[end] == labels[start] {
            end += 1;
        }
        let run = end - start;
        if let Ok(class) = usize::try_from(labels[start]) {
            if run >= min_len && class < layout.num_classes() {
                let pieces = run.div_ceil(max_len);
                for p in 0..pieces {
                    let a = start + run * p / pieces;
                    let b = start + run * (p + 1) / pieces;
                    let mut per: Vec<(f64, Vec<f64>)> = limbs
                        .iter()
                        .map(|l| {
                            let f = limb_features(&fr, l, &objects, a, b, fps);
                            // Index 8: distance to the nearest object.
                            (f[8], f)
                        })
                        .collect();
                    // Two hands: the one nearer the object first.
                    per.sort_by(|x, y| x.0.total_cmp(&y.0));
                    out.push(Window {
                        class,
                        recording,
                        features: per.into_iter().flat_map(|p| p.1).collect(),
                    });
                }
            }
        }
        start = end;
    }
    Ok(out)
}

/// Key of the recording a take belongs to: both hands' sequences of a Bimacs recording share
/// one (they show the same motion and noise).
fn recording_key(t: &Take) -> String {
    let m = |k: &str| t.meta.get(k).cloned().unwrap_or_default();
    if t.meta.contains_key("task") && t.meta.contains_key("take_index") {
        format!(
            "{}/{}/{}",
            t.subject.clone().unwrap_or_default(),
            m("task"),
            m("take_index")
        )
    } else {
        t.name.clone()
    }
}

/// Windows of every take, grouped by recording.
pub fn collect<I: IntoIterator<Item = Result<Take>>>(
    layout: &Layout,
    takes: I,
    cfg: &SeparationConfig,
) -> Result<(Vec<Window>, usize)> {
    let sync = SyncConfig::default();
    let mut keys: BTreeMap<String, usize> = BTreeMap::new();
    let mut out = vec![];
    for t in takes {
        let t = t?;
        let n = keys.len();
        let rec = *keys.entry(recording_key(&t)).or_insert(n);
        let a = assemble_take(layout, &t, &sync)?;
        out.extend(windows_of(layout, &a.coords, &a.labels, rec, cfg)?);
    }
    Ok((out, keys.len()))
}

fn standardiser(ws: &[&Window], dim: usize) -> (Vec<f64>, Vec<f64>) {
    (0..dim)
        .map(|k| {
            let (m, s) = mean_sd(&ws.iter().map(|w| w.features[k]).collect::<Vec<_>>());
            (m, if s > 1e-9 { s } else { 1.0 })
        })
        .unzip()
}

fn centroid(ws: &[&Window], mu: &[f64], sd: &[f64]) -> Option<Vec<f64>> {
    if ws.is_empty() {
        return None;
    }
    let dim = mu.len();
    let mut c = vec![0.0; dim];
    for w in ws {
        for k in 0..dim {
            c[k] += (w.features[k] - mu[k]) / sd[k] / ws.len() as f64;
        }
    }
    Some(c)
}

fn dist2(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum()
}

/// Balanced leave-one-recording-out accuracy of nearest-centroid on classes `n` vs `k`:
/// (balanced accuracy, recall of n, recall of k).
pub fn pairwise(windows: &[Window], n: usize, k: usize) -> (f64, f64, f64) {
    let pair: Vec<&Window> = windows
        .iter()
        .filter(|w| w.class == n || w.class == k)
        .collect();
    let Some(dim) = pair.first().map(|w| w.features.len()) else {
        return (0.0, 0.0, 0.0);
    };
    let mut recs: Vec<usize> = pair.iter().map(|w| w.recording).collect();
    recs.sort_unstable();
    recs.dedup();
    let mut hits = [(0usize, 0usize); 2];
    for r in recs {
        let train: Vec<&Window> = pair.iter().copied().filter(|w| w.recording != r).collect();
        let (mu, sd) = standardiser(&train, dim);
        let split =
            |c: usize| -> Vec<&Window> { train.iter().copied().filter(|w| w.class == c).collect() };
        let (Some(cn), Some(ck)) = (centroid(&split(n), &mu, &sd), centroid(&split(k), &mu, &sd))
        else {
            // One class has no training windows without this recording: its windows count
            // as misses.
            for w in pair.iter().filter(|w| w.recording == r) {
                hits[(w.class != n) as usize].1 += 1;
            }
            continue;
        };
        for w in pair.iter().filter(|w| w.recording == r) {
            let z: Vec<f64> = (0..dim).map(|j| (w.features[j] - mu[j]) / sd[j]).collect();
            let says_n = dist2(&z, &cn) <= dist2(&z, &ck);
            let slot = (w.class != n) as usize;
            hits[slot].1 += 1;
            hits[slot].0 += (says_n == (w.class == n)) as usize;
        }
    }
    let rate = |h: (usize, usize)| {
        if h.1 == 0 {
            0.0
        } else {
            h.0 as f64 / h.1 as f64
        }
    };
    let (rn, rk) = (rate(hits[0]), rate(hits[1]));
    (0.5 * (rn + rk), rn, rk)
}

/// The separation report over a set of windows.
pub fn report(
    layout: &Layout,
    windows: &[Window],
    recordings: usize,
    cfg: &SeparationConfig,
) -> Result<SeparationReport> {
    let Some(dim) = windows.first().map(|w| w.features.len()) else {
        return Err(Error::Input("separation: no labelled windows".into()));
    };
    let all: Vec<&Window> = windows.iter().collect();
    let (mu, sd) = standardiser(&all, dim);
    let of = |c: usize| -> Vec<&Window> { windows.iter().filter(|w| w.class == c).collect() };
    let known: Vec<(usize, Vec<f64>, usize)> = layout
        .known_classes()
        .into_iter()
        .filter_map(|c| {
            let ws = of(c);
            centroid(&ws, &mu, &sd).map(|m| (c, m, ws.len()))
        })
        .collect();
    let name = |c: usize| layout.class_names[c].clone();
    let mut novel = vec![];
    let mut too_few = vec![];
    for &n in &layout.novel_classes {
        let ws = of(n);
        let Some(cn) = centroid(&ws, &mu, &sd) else {
            continue;
        };
        let mut recs: Vec<usize> = ws.iter().map(|w| w.recording).collect();
        recs.sort_unstable();
        recs.dedup();
        if recs.len() < 2 {
            too_few.push(name(n));
            continue;
        }
        let Some((k, d2, kn)) = known
            .iter()
            .map(|(k, c, kn)| (*k, dist2(&cn, c), *kn))
            .min_by(|a, b| a.1.total_cmp(&b.1))
        else {
            continue;
        };
        let (acc, rn, rk) = pairwise(windows, n, k);
        let (hard, hard_acc) = known
            .iter()
            .map(|(c, _, _)| (*c, pairwise(windows, n, *c).0))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or((k, acc));
        novel.push(NovelSeparation {
            novel: name(n),
            novel_windows: ws.len(),
            nearest_known: name(k),
            centroid_distance: d2.sqrt(),
            known_windows: kn,
            pairwise_accuracy: acc,
            novel_recall: rn,
            known_recall: rk,
            hardest_known: name(hard),
            hardest_accuracy: hard_acc,
        });
    }
    Ok(SeparationReport {
        layout: layout.name.clone(),
        config: *cfg,
        features: feature_names(layout),
        protocol: "windows of ground-truth runs; nearest known = nearest standardised centroid; \
                   pairwise = balanced accuracy of a two-class nearest-centroid classifier, \
                   leave-one-recording-out"
            .into(),
        recordings,
        windows: windows.len(),
        novel,
        too_few_recordings: too_few,
    })
}

/// The separation report of takes in memory (every split).
pub fn evaluate_takes(layout: &Layout, takes: &[Take]) -> Result<SeparationReport> {
    let cfg = SeparationConfig::default();
    let (w, r) = collect(layout, takes.iter().map(|t| Ok(t.clone())), &cfg)?;
    report(layout, &w, r, &cfg)
}

/// The separation report of a data set written by `owas synth` (`DIR/<split>/*.mcap`, every
/// split), reading one bag at a time.
pub fn evaluate_dir(layout: &Layout, dir: &Path) -> Result<SeparationReport> {
    let cfg = SeparationConfig::default();
    let mut paths: Vec<PathBuf> = vec![];
    for s in ["train", "val", "test"] {
        let d = dir.join(s);
        if d.is_dir() {
            let mut here = vec![];
            for e in std::fs::read_dir(&d).map_err(|e| Error::io(&d, e))? {
                let p = e.map_err(|e| Error::io(&d, e))?.path();
                if p.extension().is_some_and(|x| x == "mcap") {
                    here.push(p);
                }
            }
            here.sort();
            paths.extend(here);
        }
    }
    let (w, r) = collect(layout, paths.iter().map(|p| crate::bag::read_take(p)), &cfg)?;
    report(layout, &w, r, &cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dominant_frequency_finds_a_sine() {
        let fps = 15.0;
        let vel: Vec<P3> = (0..60)
            .map(|i| {
                let t = i as f64 / fps;
                [(2.0 * std::f64::consts::PI * 1.5 * t).sin(), 0.0, 0.0]
            })
            .collect();
        assert!((dominant_freq(&vel, fps) - 1.5).abs() < 0.11);
    }

    #[test]
    fn pairwise_is_chance_for_one_cloud_and_perfect_for_two() {
        let w = |class, recording, x: f64| Window {
            class,
            recording,
            features: vec![x, 1.0],
        };
        let mut far = vec![];
        let mut same = vec![];
        for r in 0..6 {
            for i in 0..4 {
                let j = (r * 4 + i) as f64 * 0.01;
                far.push(w(r % 2, r, if r % 2 == 0 { 10.0 + j } else { -10.0 - j }));
                same.push(w(r % 2, r, ((r * 7 + i * 3) % 5) as f64));
            }
        }
        assert_eq!(pairwise(&far, 0, 1).0, 1.0);
        assert!(pairwise(&same, 0, 1).0 < 0.8);
    }
}
