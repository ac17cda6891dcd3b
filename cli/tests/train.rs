//! `owas train` on a tiny synthetic set: the run's files, the training curves included (the
//! library leaves drawing them to the binary).

mod common;

use common::{owas, root, tempdir};
use owas::data::synth;

#[test]
fn train_writes_the_model_log_and_curves() {
    let dir = tempdir("cli-train");
    let data = dir.join("data");
    common::write_split_bags(
        &data,
        synth::generate(&common::cooking_and_pouring(3)).unwrap(),
    );
    let run = dir.join("run");
    let set = |key: &str, path: &std::path::Path| format!("{key}={}", path.display());
    let o = owas()
        .arg("train")
        .arg("--config")
        .arg(root().join("config/train_bimacs_small.yaml"))
        .arg("--output")
        .arg(&run)
        .args(["--epochs", "2", "--quiet"])
        .args(["--set", &set("data.train.0", &data.join("train"))])
        .args(["--set", &set("data.val.0", &data.join("val"))])
        .args(["--set", "data.window=32", "--set", "data.stride=32"])
        .args(["--set", "calibration.feature_stats=false"])
        .env("OWAS_LOG", "warn")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("trained 2 epochs"));
    for f in ["best.safetensors", "last.safetensors"] {
        assert!(run.join(f).is_file(), "{f}");
    }
    let log = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 2);
    let curves = std::fs::read(run.join("curves.png")).unwrap();
    assert!(
        curves.starts_with(b"\x89PNG\r\n\x1a\n"),
        "curves.png is no PNG"
    );
}

/// The paper's comparison systems (config/compare/) go through the same trainer, calibration,
/// model file, `owas info` and replay as EPGCN, on candle where the fast engine does not
/// implement their encoder (CTR-GCN, UQ-TFGCN). UQ-TFGCN's eight temporal branches need
/// widths of 8; UQ-TFGCN+ also trains with Mixup and L_TC on its own head's feature.
#[test]
fn comparison_systems_train_calibrate_and_replay() {
    let dir = tempdir("cli-compare");
    let data = dir.join("data");
    common::write_split_bags(
        &data,
        synth::generate(&common::cooking_and_pouring(3)).unwrap(),
    );
    let set = |key: &str, path: &std::path::Path| format!("{key}={}", path.display());
    for (system, encoder, engine, widths) in [
        ("stgcn_tpp", "stgcn", "fast", "[4,4,8]"),
        ("agcn_tpp", "agcn", "fast", "[4,4,8]"),
        ("ctrgcn_tpp", "ctrgcn", "candle", "[4,4,8]"),
        ("uqtfgcn", "tfgcn", "candle", "[8,8,8]"),
        ("uqtfgcn_plus", "tfgcn", "candle", "[8,8,8]"),
    ] {
        let run = dir.join(system);
        let o = owas()
            .arg("train")
            .arg("--config")
            .arg(root().join(format!("config/compare/{system}.yaml")))
            .arg("--output")
            .arg(&run)
            .args(["--epochs", "1", "--quiet"])
            .args(["--set", &set("data.train.0", &data.join("train"))])
            .args(["--set", &set("data.val.0", &data.join("val"))])
            .args(["--set", "data.window=32", "--set", "data.stride=32"])
            .args([
                "--set",
                &format!("model.encoder_widths={widths}"),
                "--set",
                "model.jpu_width=4",
            ])
            .env("OWAS_LOG", "warn")
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{system}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let model = run.join("best.safetensors");
        let info = owas().arg("info").arg(&model).output().unwrap();
        let info = String::from_utf8_lossy(&info.stdout).into_owned();
        assert!(
            info.contains(&format!("encoder:       {encoder} (engine: {engine}")),
            "{system}: {info}"
        );
        assert!(info.contains("feature stats:"), "{system}: {info}");
        let out = dir.join(format!("{system}_replay"));
        let o = owas()
            .arg("replay")
            .arg(data.join("val"))
            .arg("--model")
            .arg(&model)
            .args([
                "--no-plots",
                "--set",
                "pipeline.window=32",
                "--set",
                "pipeline.hop=8",
            ])
            .arg("--out")
            .arg(&out)
            .env("OWAS_LOG", "warn")
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{system} replay: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap())
                .unwrap();
        let totals = &report["totals"];
        let frames = totals["frames"].as_u64().unwrap_or(0);
        assert!(frames > 0, "{system}: report {report}");
        assert_eq!(totals["labelled_frames"].as_u64(), Some(frames), "{system}");
    }
}
