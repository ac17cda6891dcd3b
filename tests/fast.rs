//! The fast eval path (`model::fast`) computes the same function as the candle model in eval
//! mode: on random weights (every parameter and BN statistic perturbed, so that no folded term
//! is trivially zero or one) at small and full width, for both decoders and both layouts, on
//! frame counts that need padding; with a classifier other than the decoder's own over a
//! subset of the classes; and on the golden tensors of the PyTorch reference.

mod common;

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{Device, Tensor};
use common::rel_err;
use owas::checkpoint::{self, ModelMeta};
use owas::model::fast::FastEpgcn;
use owas::model::{names, ClassifierKind, Config, DecoderKind, Mode, Model};
use owas::Layout;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal, Uniform};

fn randn(rng: &mut rand_chacha::ChaCha8Rng, shape: &[usize], std: f32) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|_| {
            let z: f32 = StandardNormal.sample(rng);
            std * z
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// Gives every variable a non-trivial value: BN scales and variances in [0.5, 2], means and
/// shifts O(0.1), the adjacency offsets and zero-initialised biases random too.
fn perturb(m: &Model, seed: u64) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let u = Uniform::new(0.5f32, 2.0).unwrap();
    for (name, var) in m.named_vars() {
        let dims = var.dims().to_vec();
        let n: usize = dims.iter().product();
        let is_bn = name.contains("bn.")
            || name.contains("bn_")
            || name.contains(".1.")
            || name.starts_with(names::data_bn().as_str());
        let bn_like = is_bn && !name.ends_with("PA");
        let value = if bn_like && (name.ends_with(".weight") || name.ends_with(".running_var")) {
            let v: Vec<f32> = (0..n).map(|_| u.sample(&mut rng)).collect();
            Tensor::from_vec(v, dims.as_slice(), &Device::Cpu).unwrap()
        } else if bn_like && (name.ends_with(".bias") || name.ends_with(".running_mean")) {
            randn(&mut rng, &dims, 0.1)
        } else {
            (var.as_tensor() + randn(&mut rng, &dims, 0.02)).unwrap()
        };
        m.set_var(&name, &value).unwrap();
    }
}

fn cfg(layout: &str, dec: DecoderKind, small: bool) -> Config {
    let l = Layout::by_name(layout).unwrap();
    let mut c = match dec {
        DecoderKind::Teu => Config::epgcn(layout, l.class_names.clone()),
        DecoderKind::Pgcn => Config::pgcn(layout, l.class_names.clone()),
        DecoderKind::Tfgcn => Config::uq_tfgcn(layout, l.class_names.clone()),
    };
    if small {
        c.encoder_widths = [8, 16, 32];
        c.teu_width = 12;
        c.jpu_width = 8;
    }
    c
}

fn compare(m: &Model, x: &Tensor, tol: f64, what: &str) {
    let want = m.net.forward_t(x, Mode::Eval).unwrap();
    let fast = FastEpgcn::from_model(m).unwrap();
    let got = fast.forward(x).unwrap();
    for (name, g, w) in [
        ("logits", &got.logits, &want.logits),
        ("feat", &got.feat, &want.feat),
        ("feat_head", &got.feat_head, &want.feat_head),
    ] {
        let e = rel_err(g, w);
        eprintln!("{what:<32} {name:<10} rel err {e:.2e}");
        assert!(
            e <= tol,
            "{what} {name}: relative error {e:.3e} > {tol:.0e}"
        );
    }
    // The workspace is reused: a second call gives the same result.
    let again = fast.forward(x).unwrap();
    assert_eq!(
        rel_err(&again.logits, &got.logits),
        0.0,
        "{what}: second call differs"
    );
    // Single-threaded execution agrees too.
    let one = FastEpgcn::from_model(m)
        .unwrap()
        .with_threads(1)
        .forward(x)
        .unwrap();
    assert!(
        rel_err(&one.logits, &want.logits) <= tol,
        "{what}: one-thread run differs"
    );
}

#[test]
fn small_width_matches_candle_all_variants() {
    for (i, (layout, v)) in [("bimacs", 26), ("h2o", 50)].into_iter().enumerate() {
        for (j, dec) in [DecoderKind::Teu, DecoderKind::Pgcn]
            .into_iter()
            .enumerate()
        {
            let m = Model::init(&cfg(layout, dec, true), &Device::Cpu).unwrap();
            perturb(&m, 10 + (2 * i + j) as u64);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(99);
            // 22 frames pads to 24; 8 is the shortest divisible length; 13 pads to 16.
            for t in [22, 8, 13] {
                let x = randn(&mut rng, &[2, 3, t, v], 1.0);
                compare(&m, &x, 1e-5, &format!("{layout} {dec:?} T={t}"));
            }
        }
    }
}

/// The comparison encoders the fast path implements (2s-AGCN's softmax attention, ST-GCN's
/// fixed graph with its per-node bias) against candle, under both decoders.
#[test]
fn comparison_encoders_match_candle() {
    use owas::model::EncoderKind;
    for (i, enc) in [EncoderKind::Agcn, EncoderKind::Stgcn]
        .into_iter()
        .enumerate()
    {
        for (j, dec) in [DecoderKind::Pgcn, DecoderKind::Teu]
            .into_iter()
            .enumerate()
        {
            let mut c = cfg("bimacs", dec, true);
            c.encoder = enc;
            let m = Model::init(&c, &Device::Cpu).unwrap();
            perturb(&m, 40 + (2 * i + j) as u64);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
            for t in [22, 8] {
                let x = randn(&mut rng, &[2, 3, t, 26], 1.0);
                compare(&m, &x, 1e-5, &format!("{enc:?} {dec:?} T={t}"));
            }
        }
    }
}

#[test]
fn full_width_matches_candle() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for (layout, v, dec) in [
        ("bimacs", 26, DecoderKind::Teu),
        ("bimacs", 26, DecoderKind::Pgcn),
        ("h2o", 50, DecoderKind::Teu),
    ] {
        let m = Model::init(&cfg(layout, dec, false), &Device::Cpu).unwrap();
        perturb(&m, 3);
        let x = randn(&mut rng, &[1, 3, 30, v], 1.0);
        compare(&m, &x, 1e-5, &format!("full {layout} {dec:?} T=30"));
    }
}

/// A model whose classifier is not its decoder's default and whose classes are a subset of the
/// layout's (as a run that holds classes out trains it), with the classifier's weights replaced
/// after construction: the fast path reads that classifier, directly and through a checkpoint.
#[test]
fn classifier_override_matches_candle() {
    let dir = tempfile::tempdir().unwrap();
    for (i, (layout, dec, kind)) in [
        ("bimacs", DecoderKind::Teu, ClassifierKind::Joint),
        ("h2o", DecoderKind::Pgcn, ClassifierKind::Mean1x1),
    ]
    .into_iter()
    .enumerate()
    {
        let l = Layout::by_name(layout).unwrap();
        let mut c = cfg(layout, dec, true);
        c.classes = l
            .known_classes()
            .iter()
            .map(|&k| l.class_names[k].clone())
            .collect();
        c.classifier = Some(kind);
        let k = c.num_classes();
        assert!(k < l.num_classes());
        let default = Config {
            classifier: None,
            ..c.clone()
        };
        assert_ne!(kind, default.classifier_kind(), "not the decoder's own");
        let m = Model::init(&c, &Device::Cpu).unwrap();
        perturb(&m, 40 + i as u64);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(41 + i as u64);
        let v = l.num_nodes();
        // Running statistics from training-mode passes keep the eval-mode activations O(1)
        // (perturbed statistics alone let them grow to ~1e13, where a wrong classifier bias
        // would be lost in the relative error).
        for _ in 0..30 {
            let xt = randn(&mut rng, &[4, 3, 16, v], 1.0);
            m.net.forward_t(&xt, Mode::Train).unwrap();
        }
        let cls = names::cls();
        for leaf in [names::WEIGHT, names::BIAS] {
            let name = cls.leaf(leaf);
            let dims = m
                .named_vars()
                .into_iter()
                .find(|(n, _)| *n == name)
                .unwrap()
                .1
                .dims()
                .to_vec();
            m.set_var(&name, &randn(&mut rng, &dims, 0.5)).unwrap();
        }
        let x = randn(&mut rng, &[2, 3, 13, v], 1.0);
        let what = format!("{layout} {dec:?} {kind:?} K={k}");
        compare(&m, &x, 1e-5, &what);

        let path = dir.path().join(format!("{layout}.safetensors"));
        checkpoint::save(&path, &m, &ModelMeta::new(c.clone()), &[]).unwrap();
        let loaded = checkpoint::load(&path, &Device::Cpu).unwrap();
        assert_eq!(loaded.model.net.config().classifier_kind(), kind);
        let got = FastEpgcn::from_model(&loaded.model)
            .unwrap()
            .forward(&x)
            .unwrap();
        let want = m.net.forward_t(&x, Mode::Eval).unwrap();
        assert_eq!(got.logits.dims(), &[2, k, 13]);
        let e = rel_err(&got.logits, &want.logits);
        eprintln!("{what:<32} checkpoint rel err {e:.2e}");
        assert!(
            e <= 1e-5,
            "{what} after a checkpoint: relative error {e:.3e}"
        );
    }
}

#[test]
fn rejects_bad_input() {
    let m = Model::init(&cfg("bimacs", DecoderKind::Teu, true), &Device::Cpu).unwrap();
    let fast = FastEpgcn::from_model(&m).unwrap();
    let bad = Tensor::zeros((1, 3, 8, 50), candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(fast.forward(&bad).is_err());
    let empty = Tensor::zeros((1, 3, 0, 26), candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(fast.forward(&empty).is_err());
    // A parameter set with a missing or misshapen entry is refused, not guessed.
    let mut vars: HashMap<String, Tensor> = m
        .named_vars()
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect();
    let fuse = names::tpp()
        .pp(names::TPP_FUSE)
        .pp(names::SEQ_CONV)
        .leaf(names::WEIGHT);
    vars.insert(
        fuse.clone(),
        Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    assert!(FastEpgcn::from_named(m.net.config(), &vars).is_err());
    vars.remove(&fuse);
    assert!(FastEpgcn::from_named(m.net.config(), &vars).is_err());
}

fn golden_dir() -> Option<PathBuf> {
    if let Ok(d) = std::env::var("OWAS_GOLDEN_DIR") {
        return Some(PathBuf::from(d));
    }
    let here = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    [here.join("../shared/golden"), here.join("tests/golden")]
        .into_iter()
        .find(|c| c.join("teu_bimacs.safetensors").exists())
}

#[test]
fn golden_eval_outputs() {
    let dir = golden_dir()
        .expect("golden tensors not found: set OWAS_GOLDEN_DIR or place them in ../shared/golden");
    for name in ["teu_bimacs", "teu_h2o", "pgcn_bimacs", "pgcn_h2o"] {
        let t =
            candle_core::safetensors::load(dir.join(format!("{name}.safetensors")), &Device::Cpu)
                .unwrap();
        let side: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join(format!("{name}.json"))).unwrap(),
        )
        .unwrap();
        let layout = Layout::by_name(side["layout"].as_str().unwrap()).unwrap();
        let w: Vec<usize> = side["encoder_widths"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as usize)
            .collect();
        let cfg = Config {
            layout: layout.name.clone(),
            classes: layout.class_names.clone(),
            decoder: if side["decoder"] == "teu" {
                DecoderKind::Teu
            } else {
                DecoderKind::Pgcn
            },
            classifier: None,
            encoder_widths: [w[0], w[1], w[2]],
            jpu_width: side["jpu_width"].as_u64().unwrap() as usize,
            teu_width: side["teu_width"].as_u64().unwrap() as usize,
            in_channels: 3,
            encoder: Default::default(),
        };
        let vars: HashMap<String, Tensor> = t
            .iter()
            .filter_map(|(k, v)| {
                let n = k
                    .strip_prefix("param.")
                    .or_else(|| k.strip_prefix("buffer."))?;
                Some((n.to_string(), v.clone()))
            })
            .collect();
        let fast = FastEpgcn::from_named(&cfg, &vars).unwrap();
        let out = fast.forward(&t["input"]).unwrap();
        for (k, got) in [
            ("logits", &out.logits),
            ("feat", &out.feat),
            ("feat_head", &out.feat_head),
        ] {
            let e = rel_err(got, &t[&format!("eval.{k}")]);
            eprintln!("golden {name:<12} {k:<10} rel err {e:.2e}");
            assert!(e <= 1e-4, "golden {name} {k}: relative error {e:.3e}");
        }
    }
}
