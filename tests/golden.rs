//! Numerical parity with the golden tensors of the independent PyTorch implementation
//! (`../shared/golden/`, or `OWAS_GOLDEN_DIR`): eval and train outputs, encoder taps, losses
//! and the gradient of the total loss for every parameter.

mod common;

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{Device, Tensor};
use common::rel_err;
use owas::loss::{self, TcConfig, TemporalClustering};
use owas::model::{Config, DecoderKind, Mode, Model};
use owas::Layout;

fn golden_dir() -> PathBuf {
    if let Ok(d) = std::env::var("OWAS_GOLDEN_DIR") {
        return PathBuf::from(d);
    }
    let here = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    for cand in [here.join("../shared/golden"), here.join("tests/golden")] {
        if cand.join("README.md").exists() || cand.join("teu_bimacs.safetensors").exists() {
            return cand;
        }
    }
    panic!("golden tensors not found: set OWAS_GOLDEN_DIR or place them in ../shared/golden")
}

fn max_abs(t: &Tensor) -> f64 {
    t.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64
}

/// Parameters whose gradient is zero by construction (see `train_parity`).
fn structurally_zero(name: &str) -> bool {
    [
        ".gcn.b",
        ".gcn.down.0.bias",
        ".tcn.conv.bias",
        ".res.conv.bias",
        ".dw_bn.bias",
        "decoder.conv_a.1.bias",
    ]
    .iter()
    .any(|s| name.ends_with(s))
}

struct Golden {
    name: &'static str,
    t: HashMap<String, Tensor>,
    cfg: Config,
}

fn load(name: &'static str) -> Golden {
    let dir = golden_dir();
    let t = candle_core::safetensors::load(dir.join(format!("{name}.safetensors")), &Device::Cpu)
        .unwrap();
    let side: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join(format!("{name}.json"))).unwrap())
            .unwrap();
    let layout = Layout::by_name(side["layout"].as_str().unwrap()).unwrap();
    assert_eq!(
        side["num_classes"].as_u64().unwrap() as usize,
        layout.num_classes()
    );
    let w: Vec<usize> = side["encoder_widths"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect();
    let decoder = match side["decoder"].as_str().unwrap() {
        "teu" => DecoderKind::Teu,
        "pgcn" => DecoderKind::Pgcn,
        d => panic!("decoder {d}"),
    };
    let cfg = Config {
        layout: layout.name.clone(),
        classes: layout.class_names.clone(),
        decoder,
        classifier: None,
        encoder_widths: [w[0], w[1], w[2]],
        jpu_width: side["jpu_width"].as_u64().unwrap() as usize,
        teu_width: side["teu_width"].as_u64().unwrap() as usize,
        in_channels: 3,
        encoder: Default::default(),
    };
    Golden { name, t, cfg }
}

/// A model holding the golden weights and BN statistics.
fn model_of(g: &Golden) -> Model {
    let m = Model::init(&g.cfg, &Device::Cpu).unwrap();
    let mut set = 0;
    for (k, v) in &g.t {
        let Some(name) = k
            .strip_prefix("param.")
            .or_else(|| k.strip_prefix("buffer."))
        else {
            continue;
        };
        if name.ends_with(".gcn.A") {
            continue;
        }
        m.set_var(name, v)
            .unwrap_or_else(|e| panic!("{}: {e}", g.name));
        set += 1;
    }
    assert_eq!(
        set,
        m.named_vars().len(),
        "{}: every model variable has a golden value",
        g.name
    );
    let golden_params = g.t.keys().filter(|k| k.starts_with("param.")).count();
    assert_eq!(
        golden_params,
        m.trainable().len(),
        "{}: same parameter set",
        g.name
    );
    m
}

fn labels(g: &Golden) -> Vec<i64> {
    g.t["loss.labels"]
        .flatten_all()
        .unwrap()
        .to_vec1::<i64>()
        .unwrap()
}

fn check(what: &str, got: &Tensor, want: &Tensor, tol: f64) -> f64 {
    let e = rel_err(got, want);
    eprintln!("{what:<48} rel err {e:.2e}");
    assert!(e <= tol, "{what}: relative error {e:.3e} > {tol:.0e}");
    e
}

fn partition_matches(g: &Golden) {
    let layout = Layout::by_name(&g.cfg.layout).unwrap();
    let v = layout.num_nodes();
    let ours = Tensor::from_vec(layout.partition(), (3, v, v), &Device::Cpu).unwrap();
    for (k, a) in &g.t {
        if k.ends_with(".gcn.A") {
            check(&format!("{} {k}", g.name), &ours, a, 1e-6);
        }
    }
}

fn eval_parity(name: &'static str) {
    let g = load(name);
    partition_matches(&g);
    let m = model_of(&g);
    let out = m.net.forward_t(&g.t["input"], Mode::Eval).unwrap();
    check(
        &format!("{name} eval.logits"),
        &out.logits,
        &g.t["eval.logits"],
        1e-4,
    );
    check(
        &format!("{name} eval.feat"),
        &out.feat,
        &g.t["eval.feat"],
        1e-4,
    );
    check(
        &format!("{name} eval.feat_head"),
        &out.feat_head,
        &g.t["eval.feat_head"],
        1e-4,
    );
    check(
        &format!("{name} eval.tap.g4"),
        &out.taps.g4,
        &g.t["eval.tap.g4"],
        1e-4,
    );
    check(
        &format!("{name} eval.tap.g7"),
        &out.taps.g7,
        &g.t["eval.tap.g7"],
        1e-4,
    );
    check(
        &format!("{name} eval.tap.g10"),
        &out.taps.g10,
        &g.t["eval.tap.g10"],
        1e-4,
    );
    check(
        &format!("{name} eval.tap.dec"),
        &out.dec,
        &g.t["eval.tap.dec"],
        1e-4,
    );
}

fn scalar(t: &Tensor) -> f32 {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()[0]
}

fn train_parity(name: &'static str) {
    let g = load(name);
    let m = model_of(&g);
    let y = labels(&g);
    let out = m.net.forward_t(&g.t["input"], Mode::Train).unwrap();
    check(
        &format!("{name} train.logits"),
        &out.logits,
        &g.t["train.logits"],
        1e-4,
    );
    check(
        &format!("{name} train.feat"),
        &out.feat,
        &g.t["train.feat"],
        1e-4,
    );

    let ce = loss::cross_entropy(&out.logits, &y).unwrap();
    let cfg = TcConfig {
        gamma: 0.9,
        delta: 1.0,
        anchor: 20.0,
        beta: 1.0,
    };
    let mut tc =
        TemporalClustering::new(g.cfg.num_classes(), g.cfg.feat_dim(), cfg, &Device::Cpu).unwrap();
    let terms = tc.forward(&out.feat, &y, true).unwrap();
    let total = (&ce + ((&terms.intra + &terms.inter).unwrap() * cfg.beta).unwrap()).unwrap();
    check(
        &format!("{name} loss.ce"),
        &ce.reshape(1).unwrap(),
        &g.t["loss.ce"],
        1e-4,
    );
    check(
        &format!("{name} loss.tc_intra"),
        &terms.intra.reshape(1).unwrap(),
        &g.t["loss.tc_intra"],
        1e-4,
    );
    check(
        &format!("{name} loss.tc_inter"),
        &terms.inter.reshape(1).unwrap(),
        &g.t["loss.tc_inter"],
        1e-4,
    );
    check(
        &format!("{name} loss.total"),
        &total.reshape(1).unwrap(),
        &g.t["loss.total"],
        1e-4,
    );

    let grads = total.backward().unwrap();
    // Some gradients are analytically zero: a bias followed (through linear ops only) by a
    // training-mode BatchNorm, whose mean subtraction removes it, and TEU's `conv_a` BN bias,
    // which is constant over the time axis that its softmax normalises. Their values are float
    // noise (golden: ~1e-7 against gradients of order 10) with no scale to be relative to, so
    // they must be noise on our side too. Every other gradient must agree to 1e-3 relative.
    let global =
        g.t.iter()
            .filter(|(k, _)| k.starts_with("grad."))
            .map(|(_, v)| max_abs(v))
            .fold(0.0, f64::max);
    let mut worst = (0.0f64, String::new());
    let mut zero = 0;
    for (pname, var) in m.trainable() {
        let want = &g.t[&format!("grad.{pname}")];
        let got = grads.get(var.as_tensor()).cloned().unwrap_or_else(|| {
            Tensor::zeros(var.dims(), candle_core::DType::F32, &Device::Cpu).unwrap()
        });
        if structurally_zero(&pname) {
            zero += 1;
            assert!(
                max_abs(want) < 1e-6 * global,
                "{name} grad.{pname} is not zero in the golden file"
            );
            let g_abs = max_abs(&got);
            assert!(
                g_abs < 1e-5 * global,
                "{name} grad.{pname} should be ~0, got {g_abs:.3e}"
            );
            continue;
        }
        let e = rel_err(&got, want);
        assert!(
            e <= 1e-3,
            "{name} grad.{pname}: relative error {e:.3e} > 1e-3"
        );
        if e > worst.0 {
            worst = (e, pname.clone());
        }
    }
    eprintln!(
        "{name} gradients: {} parameters ({zero} analytically zero), worst rel err {:.2e} ({})",
        m.trainable().len(),
        worst.0,
        worst.1
    );
    // The clustering means moved towards the batch means.
    assert!(
        rel_err(
            tc.means(),
            &TemporalClustering::new(g.cfg.num_classes(), g.cfg.feat_dim(), cfg, &Device::Cpu)
                .unwrap()
                .means()
                .clone()
        ) > 0.0
    );
}

fn mixup_parity(name: &'static str) {
    let g = load(name);
    let m = model_of(&g);
    let y = labels(&g);
    let lam = scalar(&g.t["loss.mix_lambda"]) as f64;
    let perm: Vec<usize> = g.t["loss.mix_perm"]
        .to_vec1::<i64>()
        .unwrap()
        .iter()
        .map(|&p| p as usize)
        .collect();
    let x = &g.t["input"];
    let idx = Tensor::from_vec(
        perm.iter().map(|&p| p as u32).collect::<Vec<_>>(),
        perm.len(),
        &Device::Cpu,
    )
    .unwrap();
    let xm =
        ((x * lam).unwrap() + (x.index_select(&idx, 0).unwrap() * (1.0 - lam)).unwrap()).unwrap();
    check(
        &format!("{name} loss.mix_input"),
        &xm,
        &g.t["loss.mix_input"],
        1e-6,
    );
    let out = m.net.forward_t(&xm, Mode::Train).unwrap();
    let t = x.dim(2).unwrap();
    let yb = loss::permute_labels(&y, &perm, t);
    let mix = loss::mixup_cross_entropy(&out.logits, &y, &yb, lam).unwrap();
    check(
        &format!("{name} loss.mix_ce"),
        &mix.reshape(1).unwrap(),
        &g.t["loss.mix_ce"],
        1e-4,
    );
}

#[test]
fn teu_bimacs_eval() {
    eval_parity("teu_bimacs");
}
#[test]
fn teu_h2o_eval() {
    eval_parity("teu_h2o");
}
#[test]
fn pgcn_bimacs_eval() {
    eval_parity("pgcn_bimacs");
}
#[test]
fn pgcn_h2o_eval() {
    eval_parity("pgcn_h2o");
}
#[test]
fn teu_bimacs_train_losses_and_gradients() {
    train_parity("teu_bimacs");
}
#[test]
fn teu_h2o_train_losses_and_gradients() {
    train_parity("teu_h2o");
}
#[test]
fn pgcn_bimacs_train_losses_and_gradients() {
    train_parity("pgcn_bimacs");
}
#[test]
fn pgcn_h2o_train_losses_and_gradients() {
    train_parity("pgcn_h2o");
}
#[test]
fn teu_bimacs_mixup() {
    mixup_parity("teu_bimacs");
}
#[test]
fn teu_h2o_mixup() {
    mixup_parity("teu_h2o");
}
#[test]
fn pgcn_bimacs_mixup() {
    mixup_parity("pgcn_bimacs");
}
#[test]
fn pgcn_h2o_mixup() {
    mixup_parity("pgcn_h2o");
}
