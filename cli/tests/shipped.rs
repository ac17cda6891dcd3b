//! The shipped model and sample bags: README's first command must work as written.

mod common;

const MODEL: &str = "models/epgcn_bimacs_small.safetensors";

#[test]
fn shipped_model_describes_itself_and_is_calibrated() {
    let root = common::root();
    let meta = owas::checkpoint::read_meta(&root.join(MODEL)).unwrap();
    assert_eq!(meta.model.layout, "bimacs");
    assert_eq!(meta.model.classes.len(), 11);
    assert_eq!(meta.novel_classes, vec!["screw", "drink", "wipe"]);
    let det = meta
        .novelty
        .expect("the shipped model carries a calibrated novelty threshold");
    assert!(det.threshold.is_finite());
    // Feature statistics, a threshold per score and the offline protocol's thresholds,
    // calibrated under the shipped runtime config's pipeline.
    assert!(meta.feature_stats.is_some() && !meta.thresholds.is_empty());
    assert_eq!(
        meta.offline_thresholds.first().map(|d| d.kind),
        Some(det.kind)
    );
    let rc: owas::config::RuntimeConfig =
        owas::config::load(Some(&root.join("config/bimacs.yaml")), &[]).unwrap();
    let f = meta.feature_stats.as_ref().unwrap();
    assert_eq!(
        (f.window, f.hop, f.lookahead),
        (rc.pipeline.window, rc.pipeline.hop, rc.pipeline.lookahead)
    );
    assert_eq!(rc.model.as_deref(), Some(std::path::Path::new(MODEL)));
    assert!(std::fs::metadata(root.join(MODEL)).unwrap().len() < 10 * 1024 * 1024);
}

#[test]
fn readme_replay_command_runs_on_the_sample_bags() {
    let root = common::root();
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    assert!(
        readme.contains("replay bags/bimacs/test --config config/bimacs.yaml"),
        "README's first command changed"
    );
    let out = std::env::temp_dir().join(format!("owas-shipped-{}", std::process::id()));
    let o = common::owas()
        .current_dir(root)
        .args([
            "replay",
            "bags/bimacs/test",
            "--config",
            "config/bimacs.yaml",
            "--no-plots",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "replay failed: {}\n{}",
        stdout,
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(out.join("report.json").exists());
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert!(report.to_string().contains("acc_close"));
    let _ = std::fs::remove_dir_all(&out);
}

/// The shipped model with `cluster.m: auto` on test sequences that hold only known actions,
/// from a benchmark seed no setting was tuned on: its false alarms open no pseudo-class.
#[test]
fn no_pseudo_class_opens_on_sequences_of_known_actions_only() {
    use owas::data::synth::{self, SynthConfig};
    use owas::data::Split;
    let root = common::root();
    let dir = std::env::temp_dir().join(format!("owas_known_only_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut cfg = SynthConfig::for_layout("bimacs").unwrap();
    cfg.seed = 11;
    // Two takes per task: the shipped smoothing leaves under 100 false alarms on one.
    cfg.takes_per_task = 2;
    // The tasks whose test-subject version has no novel step.
    cfg.tasks = [
        "cooking",
        "cooking_with_bowls",
        "cereals",
        "hammering",
        "sawing",
    ]
    .map(String::from)
    .to_vec();
    let takes = synth::plan(&cfg)
        .unwrap()
        .into_iter()
        .filter(|s| s.split == Split::Test)
        .map(|s| synth::generate_take(&cfg, &s).unwrap());
    let bags: Vec<std::path::PathBuf> = common::write_split_bags(&dir, takes)
        .into_iter()
        .map(|(_, p)| p)
        .collect();
    assert_eq!(bags.len(), 20);
    let rc: owas::config::RuntimeConfig =
        owas::config::load(Some(&root.join("config/bimacs.yaml")), &[]).unwrap();
    assert_eq!(rc.cluster.m, owas::openworld::ClusterM::Auto);
    let rt = owas::runtime::Runtime::load(&rc, Some(&root.join(MODEL))).unwrap();
    let opts = owas::replay::ReplayOptions {
        out_dir: None,
        keep_features: false,
        keep_logits: false,
        feature_frames: None,
        progress: None,
        rosbag2: false,
        jobs: 0,
    };
    let results = owas::replay::replay_bags(&rt, &bags, &opts).unwrap();
    let frames: Vec<&owas::replay::FrameRow> = results.iter().flat_map(|r| &r.frames).collect();
    assert!(frames
        .iter()
        .all(|f| f.truth < 0 || !rt.classes.novel.contains(&(f.truth as usize))));
    let flagged = frames.iter().filter(|f| f.novel).count();
    // The test has teeth only if there are false alarms to group.
    assert!(
        flagged > 100,
        "{flagged} frames flagged of {}",
        frames.len()
    );
    let opened: std::collections::BTreeSet<i32> = frames
        .iter()
        .filter(|f| f.novel && f.pseudo_class >= 0)
        .map(|f| f.pseudo_class)
        .collect();
    assert!(
        opened.is_empty(),
        "pseudo-classes {opened:?} opened on {flagged} false alarms of {} frames",
        frames.len()
    );
    eprintln!(
        "{flagged} of {} frames flagged, no pseudo-class opened",
        frames.len()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
