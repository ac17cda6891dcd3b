//! The open world through the online pipeline: a node that never varied in training cannot
//! move the network (both engines, a freshly trained model and the shipped one), and the
//! feature-based novelty scores are measured, stored, calibrated and applied at the frame
//! positions the pipeline decides.

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use candle_core::Device;
use common::{tempdir, TestDir};
use owas::calibrate::calibrate_model_file;
use owas::checkpoint;
use owas::config::{Engine, RuntimeConfig};
use owas::data::synth;
use owas::layout::Layout;
use owas::model::input_norm::untrained_channels;
use owas::msg::Time;
use owas::novelty::CalibrationOptions;
use owas::openworld::ScoreKind;
use owas::replay::{replay_bags, ReplayOptions};
use owas::runtime::Runtime;
use owas::stream::{DecidedFrame, Frame};
use owas::train::{self, find_bags, load_sequences, RunOptions, Sequence};

/// The sponge: node 12 + 10 of the Bimacs layout, used only by the `wiping` task.
const SPONGE: usize = 22;

struct Trained {
    /// Kept for the whole test binary: a static is never dropped.
    dir: TestDir,
    model: PathBuf,
}

/// A tiny EPGCN trained (once per test binary) on cooking and pouring takes, which never
/// show the sponge, with feature statistics measured at the end of training.
fn trained() -> &'static Trained {
    static T: OnceLock<Trained> = OnceLock::new();
    T.get_or_init(|| {
        let dir = tempdir("robust-data");
        let cfg = common::cooking_and_pouring(5);
        common::write_split_bags(&dir, synth::generate(&cfg).unwrap());
        let mut tc = common::tiny_train_config(
            vec![dir.join("train")],
            vec![dir.join("val")],
            &dir.join("run"),
        );
        tc.seed = 2;
        tc.data.stride = 16;
        let s = train::run(&tc, &Device::Cpu, &RunOptions::default()).unwrap();
        Trained { dir, model: s.best }
    })
}

fn runtime(model: &Path, engine: Engine, score: Option<ScoreKind>) -> Runtime {
    let mut cfg = RuntimeConfig {
        engine,
        ..RuntimeConfig::default()
    };
    cfg.novelty.score = score;
    Runtime::load(&cfg, Some(model)).unwrap()
}

fn sequences(bags: &[PathBuf], model: &Path) -> Vec<Sequence> {
    let meta = checkpoint::read_meta(model).unwrap();
    let layout = Layout::bimacs();
    let known: Vec<usize> = meta
        .model
        .classes
        .iter()
        .map(|c| layout.class_id(c).unwrap())
        .collect();
    load_sequences(bags, &layout, &known, &Default::default()).unwrap()
}

/// The sponge's path: under the table (z ≈ −1300 mm, as a mis-registered detection gives),
/// moving as in wiping.
fn sponge_at(t: usize) -> [f32; 3] {
    let t = t as f32;
    [
        -240.0 + 60.0 * (t / 7.0).sin(),
        300.0 + 40.0 * (t / 5.0).cos(),
        -1300.0 + 25.0 * (t / 3.0).sin(),
    ]
}

/// Every frame of `seqs` decided by the runtime's pipeline, one stream per sequence;
/// `sponge` places the sponge in every frame, else it is missing (zeros).
fn decide(rt: &Runtime, seqs: &[Sequence], sponge: bool) -> Vec<DecidedFrame> {
    let v = rt.layout.num_nodes();
    let mut p = rt.pipeline().unwrap();
    let mut out = Vec::new();
    for s in seqs {
        for t in 0..s.len() {
            let mut nodes: Vec<[f32; 3]> = s.coords[t * v * 3..(t + 1) * v * 3]
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect();
            assert_eq!(nodes[SPONGE], [0.0; 3], "the data must not show the sponge");
            if sponge {
                nodes[SPONGE] = sponge_at(t);
            }
            let frame = Frame {
                stamp: Time::from_nanos(t as i64 * 66_666_667),
                nodes,
            };
            out.extend(p.push_frame(frame).unwrap());
        }
        out.extend(p.new_stream().unwrap());
    }
    out
}

fn norm(x: &[f32]) -> f32 {
    x.iter().map(|v| v * v).sum::<f32>().sqrt()
}

fn val_bags() -> Vec<PathBuf> {
    find_bags(&[trained().dir.join("val")]).unwrap()
}

#[test]
fn the_sponge_never_varied_in_training() {
    // The premise of the two tests below: the trained model's input BN has (almost) no
    // variance for the sponge and normal variance for every node the data shows.
    let l = checkpoint::load(&trained().model, &Device::Cpu).unwrap();
    let var = l
        .model
        .named_vars()
        .into_iter()
        .find(|(n, _)| n == "encoder.data_bn.running_var")
        .unwrap()
        .1
        .as_tensor()
        .to_vec1::<f32>()
        .unwrap();
    let pinned = untrained_channels(&var);
    for c in 0..3 {
        assert!(
            pinned[SPONGE * 3 + c],
            "sponge channel {c}: var {}",
            var[SPONGE * 3 + c]
        );
    }
    // The body joints all varied.
    assert!(pinned[..12 * 3].iter().all(|&p| !p));
}

#[test]
fn unseen_object_keeps_feature_norms_in_the_validation_range() {
    let tr = trained();
    let val = sequences(&val_bags(), &tr.model);
    for engine in [Engine::Fast, Engine::Candle] {
        let rt = runtime(&tr.model, engine, None);
        let base = decide(&rt, &val, false);
        let (lo, hi) = base
            .iter()
            .map(|d| norm(&d.feat))
            .fold((f32::INFINITY, 0f32), |(lo, hi), n| (lo.min(n), hi.max(n)));
        assert!(hi > 0.0 && lo.is_finite());
        let with = decide(&rt, &val, true);
        assert_eq!(with.len(), base.len());
        for d in &with {
            let n = norm(&d.feat);
            assert!(
                n.is_finite() && n >= lo * (1.0 - 1e-3) && n <= hi * (1.0 + 1e-3),
                "{engine:?}: frame {} has feature norm {n}, validation range [{lo}, {hi}]",
                d.index
            );
            assert!(d.logits.iter().all(|z| z.is_finite() && z.abs() < 1e3));
        }
    }
}

#[test]
fn never_seen_node_present_or_missing_gives_the_same_decisions() {
    // Missing is zeros (the spec). For a node the model never saw vary, what it shows carries
    // nothing the network was trained to read: present anywhere, or missing, every decision
    // (label, novelty flag and score, confidence, pseudo-class) and every output is the same.
    let tr = trained();
    let val = sequences(&val_bags(), &tr.model);
    for engine in [Engine::Fast, Engine::Candle] {
        let rt = runtime(&tr.model, engine, None);
        let missing = decide(&rt, &val, false);
        let present = decide(&rt, &val, true);
        assert!(!missing.is_empty());
        assert_eq!(missing, present, "{engine:?}");
    }
}

#[test]
fn shipped_model_is_not_moved_by_the_sponge() {
    // The shipped file's input BN holds running variance ~5e-30 for the sponge: without the
    // pinning, a sponge at z ≈ −1300 mm normalises to ~−4e5 and saturates the outputs.
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/epgcn_bimacs_small.safetensors");
    let bags =
        find_bags(&[Path::new(env!("CARGO_MANIFEST_DIR")).join("bags/bimacs/test")]).unwrap();
    let seqs = sequences(&bags[..1], &model);
    for engine in [Engine::Fast, Engine::Candle] {
        let rt = runtime(&model, engine, None);
        let missing = decide(&rt, &seqs, false);
        let present = decide(&rt, &seqs, true);
        assert_eq!(missing, present, "{engine:?}");
    }
}

#[test]
fn model_carries_feature_statistics_and_a_default_chosen_on_validation() {
    let tr = trained();
    let l = checkpoint::load(&tr.model, &Device::Cpu).unwrap();
    let meta = &l.meta;
    let info = meta.feature_stats.as_ref().expect("feature statistics");
    let stats = l.stats.as_ref().expect("statistics tensors");
    assert_eq!(stats.dim(), meta.model.feat_dim());
    assert_eq!(info.frames_per_class.len(), meta.model.num_classes());
    assert!(stats.bank_len() > 0 && stats.bank_len() <= owas::novelty::DEFAULT_BANK_SIZE);
    // Measured at the pipeline's decision positions.
    let rc = RuntimeConfig::default();
    assert_eq!(
        (info.window, info.hop, info.lookahead),
        (rc.pipeline.window, rc.pipeline.hop, rc.pipeline.lookahead)
    );
    for kind in ScoreKind::ALL {
        assert!(
            meta.detector_for(kind).is_some(),
            "no threshold for {kind:?}"
        );
    }
    let sel = meta.score_selection.as_ref().expect("score selection");
    assert!(!sel.held_out.is_empty());
    assert!(sel.aurocs.iter().all(|a| a.auroc.is_finite()));
    assert_eq!(meta.novelty.as_ref().unwrap().kind, sel.chosen);
    // The rule: the fallback stays unless the chosen score beats it by the margin.
    let of = |k: ScoreKind| sel.aurocs.iter().find(|a| a.score == k).unwrap().auroc;
    if sel.chosen != sel.fallback {
        assert!(of(sel.chosen) >= of(sel.fallback) + sel.margin);
    }
}

/// The share of the known-class frames of `bags` that the runtime's pipeline keeps known.
fn known_share(rt: &Runtime, bags: &[PathBuf]) -> f64 {
    let res = replay_bags(rt, bags, &ReplayOptions::default()).unwrap();
    let frames: Vec<_> = res
        .iter()
        .flat_map(|r| r.frames.iter())
        .filter(|f| f.truth >= 0 && rt.classes.known.contains(&(f.truth as usize)))
        .collect();
    frames.iter().filter(|f| !f.novel).count() as f64 / frames.len() as f64
}

#[test]
fn every_score_keeps_its_target_share_of_validation_frames_known_in_the_pipeline() {
    // Thresholds were calibrated on the frames the pipeline decides: replaying the validation
    // bags through the same pipeline must keep the target share known, score by score.
    let tr = trained();
    let bags = val_bags();
    let meta = checkpoint::read_meta(&tr.model).unwrap();
    let target = meta.calibration_recall.unwrap();
    for kind in ScoreKind::ALL {
        let rt = runtime(&tr.model, Engine::Fast, Some(kind));
        assert_eq!(rt.detector.kind, kind);
        let known = known_share(&rt, &bags);
        assert!(
            known >= target && known <= target + 0.01,
            "{kind:?}: {known:.4} of validation frames known, target {target}"
        );
    }
}

#[test]
fn calibrate_adds_the_statistics_to_a_file_without_them() {
    let tr = trained();
    let l = checkpoint::load(&tr.model, &Device::Cpu).unwrap();
    let mut bare = l.meta.clone();
    bare.feature_stats = None;
    bare.thresholds.clear();
    bare.score_selection = None;
    bare.novelty = None;
    let dir = tempdir("robust-calibrate");
    let plain = dir.join("plain.safetensors");
    checkpoint::save(&plain, &l.model, &bare, &[]).unwrap();
    // Without statistics a feature score is refused, with a clear message.
    let mut cfg = RuntimeConfig::default();
    cfg.novelty.score = Some(ScoreKind::Mahalanobis);
    cfg.novelty.threshold = Some(1.0);
    let e = Runtime::load(&cfg, Some(&plain)).err().unwrap().to_string();
    assert!(e.contains("feature statistics"), "{e}");

    let out = dir.join("calibrated.safetensors");
    let train_bags = find_bags(&[tr.dir.join("train")]).unwrap();
    calibrate_model_file(
        &plain,
        &out,
        &train_bags,
        &val_bags(),
        &RuntimeConfig::default(),
        &CalibrationOptions::default(),
    )
    .unwrap();
    let c = checkpoint::load(&out, &Device::Cpu).unwrap();
    // Weights untouched; statistics as the training-time step measured them.
    for ((na, a), (nb, b)) in l.model.named_vars().iter().zip(c.model.named_vars().iter()) {
        assert_eq!(na, nb);
        let d = common::max_abs_diff(a.as_tensor(), b.as_tensor());
        assert_eq!(d, 0.0, "{na} changed");
    }
    assert_eq!(c.stats, l.stats);
    assert_eq!(c.meta.novelty, l.meta.novelty);
    assert_eq!(c.meta.thresholds, l.meta.thresholds);
}

#[test]
fn pooled_thresholds_keep_the_target_share_known_under_the_pooling_pipeline() {
    // With `novelty_pool` the published score is a mean over the class run, whose spread is
    // not the frames' own: calibration measures the thresholds on the pooled scores of the
    // validation bags replayed through that pipeline.
    let tr = trained();
    let mut cfg = RuntimeConfig::default();
    cfg.pipeline.lookahead = 8;
    cfg.pipeline.novelty_pool = 20;
    let dir = tempdir("robust-pooled");
    let out = dir.join("pooled.safetensors");
    let train_bags = find_bags(&[tr.dir.join("train")]).unwrap();
    calibrate_model_file(
        &tr.model,
        &out,
        &train_bags,
        &val_bags(),
        &cfg,
        &CalibrationOptions::default(),
    )
    .unwrap();
    let meta = checkpoint::read_meta(&out).unwrap();
    let info = meta.feature_stats.as_ref().unwrap();
    assert_eq!((info.lookahead, info.novelty_pool), (8, 20));
    let target = meta.calibration_recall.unwrap();
    let frame_meta = checkpoint::read_meta(&tr.model).unwrap();
    let mut moved = 0;
    for kind in ScoreKind::ALL {
        let mut c = cfg.clone();
        c.novelty.score = Some(kind);
        let rt = Runtime::load(&c, Some(&out)).unwrap();
        let known = known_share(&rt, &val_bags());
        // Frames of one run share a pooled score, so the quantile steps are coarser.
        assert!(
            known >= target && known <= target + 0.03,
            "{kind:?}: {known:.4} of validation frames known, target {target}"
        );
        let pooled = meta.detector_for(kind).unwrap().threshold;
        let framewise = frame_meta.detector_for(kind).unwrap().threshold;
        if (pooled - framewise).abs() > 1e-4 * framewise.abs().max(1.0) {
            moved += 1;
        }
    }
    // The pooled thresholds are not the frame thresholds (a mean over a run has less spread).
    assert!(moved >= 4, "only {moved} thresholds moved");
}
