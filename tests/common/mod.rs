//! Helpers shared by the integration tests (`mod common;` in each test file; the command-line
//! tests under `cli/tests` include this file from their own `common`).

// Each test binary uses only some of these.
#![allow(dead_code)]

use std::ops::Deref;
use std::path::{Path, PathBuf};
use std::time::Duration;

use candle_core::{Device, Tensor};
use owas::bag::{self, BagWriter, LABELS_TOPIC, OBJECTS_TOPIC, OWAS_METADATA, SKELETON_TOPIC};
use owas::checkpoint::{self, ModelMeta};
use owas::data::synth::SynthConfig;
use owas::data::{Split, Take};
use owas::layout::Layout;
use owas::loss::TcConfig;
use owas::model::DecoderKind;
use owas::model::{Config, Model};
use owas::openworld::{NoveltyDetector, ScoreKind};
use owas::stream::{WindowModel, WindowOutput};
use owas::train::{
    ArchConfig, AugmentConfig, CalibrationConfig, DataConfig, LossConfig, OptimConfig, TcOn,
    TrainConfig,
};

/// A fresh folder under the system's temporary folder, removed when dropped, except while a
/// test panics: a failing test keeps its files for inspection (the path is printed).
pub struct TestDir(Option<tempfile::TempDir>);

/// A [`TestDir`] named after `tag`.
pub fn tempdir(tag: &str) -> TestDir {
    let dir = tempfile::Builder::new()
        .prefix(&format!("owas-{tag}-"))
        .tempdir()
        .expect("creating a temporary folder");
    TestDir(Some(dir))
}

impl TestDir {
    /// The folder.
    pub fn path(&self) -> &Path {
        self.0.as_ref().map(|d| d.path()).expect("test folder")
    }
}

impl Deref for TestDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        self.path()
    }
}

impl AsRef<Path> for TestDir {
    fn as_ref(&self) -> &Path {
        self.path()
    }
}

impl Drop for TestDir {
    fn drop(&mut self) {
        if let Some(d) = self.0.take() {
            if std::thread::panicking() {
                eprintln!("test files kept in {}", d.keep().display());
            }
        }
    }
}

/// Relative error: max |a − b| / max |b|.
pub fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
    let diff = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs() as f64)
        .fold(0.0, f64::max);
    let scale = b
        .iter()
        .map(|y| y.abs() as f64)
        .fold(0.0, f64::max)
        .max(1e-12);
    diff / scale
}

/// A deterministic stand-in for the network with K = 3 classes and Cd = 2 features: class
/// scores follow the frame's mean x (class c peaks at x = 10c), so different frames get
/// different decisions, some novel; the features are the frame's mean x and mean y. `delay`
/// makes each inference slow on purpose.
#[derive(Debug, Clone, Default)]
pub struct MeanX {
    pub delay: Duration,
}

impl WindowModel for MeanX {
    fn infer(&mut self, coords: &[f32], t: usize) -> owas::Result<WindowOutput> {
        if !self.delay.is_zero() {
            std::thread::sleep(self.delay);
        }
        let v = coords.len() / (3 * t);
        let k = 3;
        let mut logits = vec![0.0; k * t];
        let mut feat = vec![0.0; 2 * t];
        for f in 0..t {
            let frame = &coords[f * v * 3..(f + 1) * v * 3];
            let mx = frame.chunks(3).map(|p| p[0]).sum::<f32>() / v as f32;
            let my = frame.chunks(3).map(|p| p[1]).sum::<f32>() / v as f32;
            for c in 0..k {
                logits[c * t + f] = -((mx - 10.0 * c as f32).powi(2)) / 20.0;
            }
            feat[f] = mx;
            feat[t + f] = my;
        }
        Ok(WindowOutput { logits, feat })
    }
    fn num_classes(&self) -> usize {
        3
    }
    fn feat_dim(&self) -> usize {
        2
    }
}

/// Saves a tiny random-weight EPGCN for `layout` at `path`: the layout's known classes, its
/// novel classes named, and a max-softmax novelty threshold when one is given.
pub fn tiny_model(path: &Path, layout: &str, threshold: Option<f32>) -> PathBuf {
    let l = Layout::by_name(layout).unwrap();
    let names = l
        .known_classes()
        .iter()
        .map(|&i| l.class_names[i].clone())
        .collect();
    let mut c = Config::epgcn(layout, names);
    c.encoder_widths = [8, 8, 16];
    c.teu_width = 8;
    let m = Model::init(&c, &Device::Cpu).unwrap();
    let mut meta = ModelMeta::new(c);
    meta.novel_classes = l
        .novel_classes
        .iter()
        .map(|&i| l.class_names[i].clone())
        .collect();
    meta.novelty = threshold.map(|t| NoveltyDetector {
        kind: ScoreKind::MaxSoftmax,
        threshold: t,
    });
    checkpoint::save(path, &m, &meta, &[]).unwrap();
    path.to_path_buf()
}

/// A small synthetic Bimacs plan: the test subject and one training subject, the pouring
/// task only (it holds the novel `drink`), one hand, `takes_per_task` takes each.
pub fn pouring(takes_per_task: usize) -> SynthConfig {
    let mut cfg = SynthConfig::for_layout("bimacs").unwrap();
    cfg.subjects = 2;
    cfg.takes_per_task = takes_per_task;
    cfg.tasks = vec!["pouring".into()];
    cfg.both_hands = false;
    cfg
}

/// A small training-sized synthetic Bimacs plan: three subjects (subject 1 for test), the
/// cooking and pouring tasks, one hand, two takes each.
pub fn cooking_and_pouring(seed: u64) -> SynthConfig {
    let mut cfg = SynthConfig::for_layout("bimacs").unwrap();
    cfg.seed = seed;
    cfg.subjects = 3;
    cfg.test_subject = 1;
    cfg.takes_per_task = 2;
    cfg.tasks = vec!["cooking".into(), "pouring".into()];
    cfg.both_hands = false;
    cfg
}

/// Writes each take as the bag `dir/<split>/<name>.mcap`; returns their splits and paths.
pub fn write_split_bags(
    dir: &Path,
    takes: impl IntoIterator<Item = Take>,
) -> Vec<(Split, PathBuf)> {
    takes
        .into_iter()
        .map(|t| {
            let split = t.split.expect("a take with a split");
            let d = dir.join(split.as_str());
            std::fs::create_dir_all(&d).unwrap();
            let p = d.join(format!("{}.mcap", t.name));
            bag::write_take(&p, &t).unwrap();
            (split, p)
        })
        .collect()
}

/// Keeps `frames` skeletons (with their objects and labels), centred on the first novel
/// label when the take has one, so that short takes still hold known and novel frames.
pub fn cut(t: &mut Take, frames: usize) {
    let n = t.skeletons.len();
    if n <= frames {
        return;
    }
    let novel = Layout::bimacs().novel_classes;
    let centre = t
        .labels
        .iter()
        .find(|l| l.label_id >= 0 && novel.contains(&(l.label_id as usize)))
        .map(|l| t.skeletons.partition_point(|s| s.header.stamp < l.stamp))
        .unwrap_or(0);
    let start = centre.saturating_sub(frames / 2).min(n - frames);
    let lo = t.skeletons[start].header.stamp.to_nanos();
    let hi = t.skeletons[start + frames - 1].header.stamp.to_nanos();
    t.skeletons = t.skeletons[start..start + frames].to_vec();
    t.objects
        .retain(|o| (lo..=hi).contains(&o.header.stamp.to_nanos()));
    t.labels.retain(|l| (lo..=hi).contains(&l.stamp.to_nanos()));
}

/// The largest |a − b| over two tensors of one shape.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// The training recipe at tiny widths (8/8/16) on the given bag folders: windows of 32 frames
/// every 32 plus one start window per take (16 real frames), Mixup and the temporal clustering
/// loss on, 2 epochs of batches of 8, seed 11.
pub fn tiny_train_config(train: Vec<PathBuf>, val: Vec<PathBuf>, out: &Path) -> TrainConfig {
    TrainConfig {
        layout: "bimacs".into(),
        seed: 11,
        output: out.to_path_buf(),
        init: None,
        data: DataConfig {
            train,
            val,
            window: 32,
            stride: 32,
            start_windows: 1,
            novel_classes: None,
            sync: Default::default(),
        },
        model: ArchConfig {
            encoder: Default::default(),
            decoder: DecoderKind::Teu,
            classifier: None,
            encoder_widths: [8, 8, 16],
            jpu_width: 8,
            teu_width: 8,
        },
        loss: LossConfig {
            mixup: true,
            mixup_alpha: 0.2,
            temporal_clustering: true,
            tc_on: TcOn::Decoder,
            tc: TcConfig {
                beta: 0.1,
                ..Default::default()
            },
        },
        optim: OptimConfig {
            lr: 0.05,
            momentum: 0.9,
            nesterov: true,
            weight_decay: 1e-4,
            lr_decay: 0.95,
            batch_size: 8,
            epochs: 2,
        },
        augment: AugmentConfig {
            rotation_deg: 5.0,
            scale: [0.95, 1.05],
            shift: 10.0,
        },
        calibration: CalibrationConfig::default(),
    }
}

/// The test subject's pouring take (it holds the novel `drink`), cut to `frames` frames.
pub fn pouring_test_take(frames: usize) -> Take {
    let cfg = pouring(1);
    let plan = owas::data::synth::plan(&cfg).unwrap();
    let s = plan
        .iter()
        .find(|s| s.split == Split::Test)
        .expect("a test take");
    let mut t = owas::data::synth::generate_take(&cfg, s).unwrap();
    cut(&mut t, frames);
    t
}

/// Writes `take` as a robot records it: skeletons logged 3 ms after their stamp, objects
/// 150 ms late, the ground truth all at the end, and the file order reversed within blocks of
/// 9 records (as chunks that overlap in time leave it).
pub fn write_skewed(path: &Path, take: &Take) {
    let ns = |t: owas::msg::Time| t.to_nanos() as u64;
    let last = take.skeletons.last().unwrap().header.stamp;
    let mut items: Vec<(u64, u8, usize)> = Vec::new();
    items.extend(
        take.skeletons
            .iter()
            .enumerate()
            .map(|(i, m)| (ns(m.header.stamp) + 3 * 1_000_000, 0, i)),
    );
    items.extend(
        take.objects
            .iter()
            .enumerate()
            .map(|(i, m)| (ns(m.header.stamp) + 150 * 1_000_000, 1, i)),
    );
    items.extend((0..take.labels.len()).map(|i| (ns(last) + 1_000 * 1_000_000 + i as u64, 2, i)));
    items.sort_by_key(|&(t, k, i)| (t, k, i));
    // File order differs from log time inside each block of 9 records.
    for block in items.chunks_mut(9) {
        block.reverse();
    }
    let mut w = BagWriter::create(path).unwrap();
    w.write_metadata(OWAS_METADATA, &bag::take_metadata(take))
        .unwrap();
    for (t, kind, i) in items {
        match kind {
            0 => w.write(SKELETON_TOPIC, t, &take.skeletons[i]).unwrap(),
            1 => w.write(OBJECTS_TOPIC, t, &take.objects[i]).unwrap(),
            _ => w.write(LABELS_TOPIC, t, &take.labels[i]).unwrap(),
        }
    }
    w.finish().unwrap();
}
