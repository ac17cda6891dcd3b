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
