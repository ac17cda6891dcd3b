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
