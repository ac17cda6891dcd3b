//! Training through the library on a tiny synthetic set: the loss falls, a stated accuracy is
//! reached, novel frames never reach training, and a resumed run equals an uninterrupted one.

mod common;

use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::Device;
use common::tempdir;
use owas::checkpoint;
use owas::data::synth;
use owas::train::{self, EpochRecord, RunOptions, TrainConfig};

/// A few short synthetic Bimacs takes written as bags under `dir/<split>/`.
fn make_data(dir: &Path) {
    let cfg = common::cooking_and_pouring(3);
    common::write_split_bags(dir, synth::generate(&cfg).unwrap());
}

fn config(data: &Path, out: &Path, epochs: usize) -> TrainConfig {
    let mut c = common::tiny_train_config(
        vec![data.join("train"), data.join("test")],
        vec![data.join("val")],
        out,
    );
    c.optim.epochs = epochs;
    c
}

#[test]
fn tiny_run_learns_drops_novel_windows_and_calibrates() {
    let dir = tempdir("train-learn");
    make_data(&dir.join("data"));
    let cfg = config(&dir.join("data"), &dir.join("run"), 5);
    let seen = Arc::new(Mutex::new(Vec::new()));
    let hook = {
        let seen = seen.clone();
        let log = dir.join("run/metrics.jsonl");
        move |h: &[EpochRecord]| {
            let logged = std::fs::read_to_string(&log).unwrap().lines().count();
            seen.lock().unwrap().push((h.len(), logged));
        }
    };
    let opts = RunOptions {
        epoch_done: Some(Arc::new(hook)),
        ..Default::default()
    };
    let s = train::run(&cfg, &Device::Cpu, &opts).unwrap();
    let h = &s.history;
    assert_eq!(h.len(), 5);
    eprintln!("{:#?}", h);
    // The test split (with novel-class takes) was given as training data on purpose: every
    // window touching a novel frame must have been dropped.
    assert!(
        s.windows_dropped_novel > 0,
        "novel windows were not dropped"
    );
    assert!(
        h.last().unwrap().train_ce < 0.8 * h[0].train_ce,
        "training CE did not fall: {h:?}"
    );
    // The stated bar for this tiny set: 11 known classes, chance ≈ 9 %.
    assert!(
        s.best_val.acc >= 0.40,
        "validation accuracy {:.3} below 0.40",
        s.best_val.acc
    );
    let meta = checkpoint::read_meta(&s.best).unwrap();
    assert_eq!(meta.model.classes.len(), 11);
    assert_eq!(meta.novel_classes, vec!["screw", "drink", "wipe"]);
    let det = meta.novelty.clone().expect("threshold calibrated");
    // The default score is chosen on validation. Every score is normalised per predicted
    // class (the recipe's calibration.class_norm), so each threshold is in spreads of the
    // validation known frames above their class's mean: the 95 % quantile of a mean-zero,
    // unit-spread score lies a little above 0.
    let stats = checkpoint::load(&s.best, &Device::Cpu)
        .unwrap()
        .stats
        .expect("feature statistics");
    assert_eq!(
        stats.normalised_scores(),
        owas::openworld::ScoreKind::ALL.to_vec()
    );
    let softmax = meta
        .detector_for(owas::openworld::ScoreKind::MaxSoftmax)
        .expect("max_softmax threshold");
    assert!(
        softmax.threshold > 0.0 && softmax.threshold < 6.0,
        "{}",
        softmax.threshold
    );
    assert!(det.threshold.is_finite());
    assert_eq!(Some(det.kind), meta.score_selection.map(|s| s.chosen));
    // The hook saw every epoch, each after its line was logged.
    let seen = seen.lock().unwrap().clone();
    assert_eq!(seen, (1..=5).map(|n| (n, n)).collect::<Vec<_>>());
    let lines = std::fs::read_to_string(dir.join("run/metrics.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 5);
    // Each line says how far apart the clustering loss's class means are, and this run's
    // stay apart.
    for line in lines.lines() {
        let rec: EpochRecord = serde_json::from_str(line).unwrap();
        let [min, max] = rec.tc_mean_distance.expect("class-mean distances logged");
        assert!(min > 0.0 && min <= max && max.is_finite(), "{line}");
        assert!(!owas::loss::collapsed(max, cfg.loss.tc.delta), "{line}");
    }
    // A line written before the distances were logged still reads.
    let mut old: serde_json::Value = serde_json::from_str(lines.lines().next().unwrap()).unwrap();
    old.as_object_mut().unwrap().remove("tc_mean_distance");
    let rec: EpochRecord = serde_json::from_value(old).unwrap();
    assert_eq!(rec.tc_mean_distance, None);
}

#[test]
fn resumed_run_equals_uninterrupted_run() {
    let dir = tempdir("train-resume");
    make_data(&dir.join("data"));
    let full = config(&dir.join("data"), &dir.join("full"), 2);
    train::run(&full, &Device::Cpu, &RunOptions::default()).unwrap();

    let part = config(&dir.join("data"), &dir.join("part"), 2);
    train::run(
        &part,
        &Device::Cpu,
        &RunOptions {
            stop_after: Some(1),
            ..Default::default()
        },
    )
    .unwrap();
    train::run(
        &part,
        &Device::Cpu,
        &RunOptions {
            resume: true,
            ..Default::default()
        },
    )
    .unwrap();

    let a = checkpoint::load(&dir.join("full/last.safetensors"), &Device::Cpu).unwrap();
    let b = checkpoint::load(&dir.join("part/last.safetensors"), &Device::Cpu).unwrap();
    let (va, vb) = (a.model.named_vars(), b.model.named_vars());
    assert_eq!(va.len(), vb.len());
    for ((na, ta), (nb, tb)) in va.iter().zip(&vb) {
        assert_eq!(na, nb);
        let d = common::max_abs_diff(ta.as_tensor(), tb.as_tensor());
        assert_eq!(d, 0.0, "{na} differs after resume by {d}");
    }
}

#[test]
fn bad_configs_are_rejected_with_the_field_named() {
    let dir = tempdir("train-bad");
    let mut c = config(&dir, &dir.join("o"), 1);
    c.data.window = 30;
    assert!(c
        .validate()
        .unwrap_err()
        .to_string()
        .contains("data.window"));
    let mut c = config(&dir, &dir.join("o"), 1);
    c.model.teu_width = 4; // feat 8 < 11 classes
    assert!(c
        .validate()
        .unwrap_err()
        .to_string()
        .contains("clustering loss"));
    for bad in [f64::NAN, 0.0] {
        let mut c = config(&dir, &dir.join("o"), 1);
        c.optim.lr = bad;
        assert!(c.validate().unwrap_err().to_string().contains("optim.lr"));
        let mut c = config(&dir, &dir.join("o"), 1);
        c.augment.scale = [bad, 1.1];
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("augment.scale"));
    }
    let p = dir.join("bad.yaml");
    std::fs::write(&p, "layout: bimacs\nseed: 1\nunknown_key: 3\n").unwrap();
    let e = TrainConfig::from_file(&p).unwrap_err().to_string();
    assert!(e.contains("bad.yaml"), "{e}");
}

#[test]
fn damaged_bags_are_salvaged_for_training() {
    let dir = tempdir("train-damaged");
    make_data(&dir);
    let train_dir = dir.join("train");
    let bags = train::find_bags(std::slice::from_ref(&train_dir)).unwrap();
    assert!(bags.len() >= 2);
    let layout = owas::layout::Layout::bimacs();
    let known: Vec<usize> = layout.known_classes();
    let sync = Default::default();
    let intact = train::load_sequences(&bags, &layout, &known, &sync).unwrap();

    // The first bag rewritten in small chunks and cut in the middle; an empty bag besides.
    let take = owas::bag::read_take(&bags[0]).unwrap();
    let opts = owas::bag::BagWriteOptions {
        chunk_size: 16 << 10,
        zstd: false,
    };
    owas::bag::write_take_with(&bags[0], &take, &opts).unwrap();
    let bytes = std::fs::read(&bags[0]).unwrap();
    std::fs::write(&bags[0], &bytes[..bytes.len() / 2]).unwrap();
    let empty = train_dir.join("zz_empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    let all = train::find_bags(std::slice::from_ref(&train_dir)).unwrap();

    let (seqs, damaged) = train::load_sequences_salvaged(&all, &layout, &known, &sync).unwrap();
    assert_eq!(
        seqs.len(),
        bags.len(),
        "every readable bag, the empty one left out"
    );
    assert_eq!(damaged.len(), 2);
    assert_eq!(damaged[0].0, bags[0]);
    assert_eq!(damaged[0].1.status, owas::bag::BagStatus::Salvaged);
    assert_eq!(damaged[1].0, empty);
    assert_eq!(damaged[1].1.status, owas::bag::BagStatus::Unreadable);
    // The salvaged take gives the frames its salvaged messages make; the others are whole.
    let (salvaged, _) = owas::bag::read_take_salvaged(&bags[0]).unwrap();
    let a = owas::stream::assemble_take(&layout, &salvaged, &sync).unwrap();
    assert_eq!(seqs[0].len(), a.labels.len());
    assert!(!seqs[0].is_empty() && seqs[0].len() < intact[0].len());
    for (s, i) in seqs[1..].iter().zip(&intact[1..]) {
        assert_eq!(s.len(), i.len());
        assert_eq!(s.labels, i.labels);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_run_can_start_from_a_model_file() {
    let dir = tempdir("train-init");
    make_data(&dir.join("data"));
    let base = config(&dir.join("data"), &dir.join("base"), 2);
    let first = train::run(&base, &Device::Cpu, &RunOptions::default()).unwrap();

    let mut cfg = config(&dir.join("data"), &dir.join("tuned"), 1);
    cfg.init = Some(first.best.clone());
    // The trainer starts from the file's weights, and the clustering loss's class means
    // from its feature statistics.
    let file = checkpoint::load(&first.best, &Device::Cpu).unwrap();
    let trainer = train::Trainer::from_model_file(&cfg, &first.best, &Device::Cpu).unwrap();
    for ((na, ta), (nb, tb)) in file
        .model
        .named_vars()
        .iter()
        .zip(&trainer.model().named_vars())
    {
        assert_eq!(na, nb);
        assert_eq!(
            common::max_abs_diff(ta.as_tensor(), tb.as_tensor()),
            0.0,
            "{na}"
        );
    }
    let mu = trainer
        .state()
        .into_iter()
        .find(|(n, _)| n == "train.tc_mu")
        .unwrap()
        .1;
    // Classes without training frames keep their anchors (anchor · e_i).
    let stats = file.stats.expect("feature statistics");
    let info = file.meta.feature_stats.expect("feature statistics info");
    let mu = mu.to_vec2::<f32>().unwrap();
    let d = stats.dim();
    let mut j = 0;
    for (c, &n) in info.frames_per_class.iter().enumerate() {
        if n > 0 {
            assert_eq!(mu[c], &stats.means()[j * d..(j + 1) * d], "class {c}");
            j += 1;
        } else {
            let a = cfg.loss.tc.anchor as f32;
            let anchor: Vec<f32> = (0..d).map(|i| if i == c { a } else { 0.0 }).collect();
            assert_eq!(mu[c], anchor, "class {c}");
        }
    }
    assert_eq!(j, stats.num_classes());
    // So its first epoch continues where the first run stopped, instead of from scratch.
    let tuned = train::run(&cfg, &Device::Cpu, &RunOptions::default()).unwrap();
    assert!(
        tuned.history[0].train_ce < first.history[0].train_ce,
        "fine-tuning started from scratch: {:?} against {:?}",
        tuned.history[0],
        first.history[0]
    );

    // A file of another architecture or other held-out classes is refused, by name.
    let mut other = cfg.clone();
    other.model.teu_width = 16;
    let e = train::run(&other, &Device::Cpu, &RunOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("init:") && e.contains("best.safetensors"), "{e}");
    let mut other = cfg.clone();
    other.data.novel_classes = Some(vec!["screw".into(), "drink".into(), "stir".into()]);
    let e = train::run(&other, &Device::Cpu, &RunOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("init:") && e.contains("holds out"), "{e}");
}
