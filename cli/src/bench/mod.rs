//! Benchmarks: forward latency of the candle model and of the fast eval path
//! ([`owas::model::fast`]), the training step, a reference SGEMM, and analytic FLOP counts.
//!
//! FLOPs are counted as the PyTorch reference's counter does: convolutions and matmuls only,
//! one multiply-add = 2 FLOP, every conv at the full size of its (concatenated, broadcast)
//! input. The fast path skips some of that work (it never materialises broadcast maps), so its
//! GFLOP/s figure is the model's nominal work over its wall time.
//!
//! [`node`] times the ROS 2 node end to end over DDS.

pub mod node;
pub mod replay;
pub mod soak;

use std::time::Instant;

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};

use rand_distr::Distribution;

use owas::layout::Layout;
use owas::loss::TcConfig;
use owas::model::encoder::block_spec;
use owas::model::fast::FastEpgcn;
use owas::model::gemm::{mm, rm as gemm_rm, Parallelism};
use owas::model::{ClassifierKind, Config, DecoderKind, Mode, Model};
use owas::train::{Batch, LossConfig, Mixup, SgdConfig, StepResult, TcOn, Trainer};

/// Frames per window in every benchmark.
pub const T: usize = 120;
/// Batch of the training-step benchmark.
pub const TRAIN_N: usize = 16;

/// FLOPs of one part of the forward pass.
#[derive(Debug, Clone, PartialEq)]
pub struct StageFlops {
    /// Stage name, as in the fast path's stage timings (`block0`…`block9`, `decoder`, `tpp`, `head`).
    pub stage: String,
    /// FLOPs (2 per multiply-add).
    pub flops: f64,
}

/// Analytic FLOPs of one eval forward of `cfg` on `[n, C, t, V]`, by stage.
pub fn forward_flops(cfg: &Config, n: usize, t: usize) -> owas::Result<Vec<StageFlops>> {
    let v = Layout::by_name(&cfg.layout)?.num_nodes();
    let tp = t.div_ceil(4) * 4;
    let k_sub = 3.0;
    let f = |x: usize| x as f64;
    let (vf, nf) = (f(v), f(n));
    let mut out = Vec::new();
    let mut tc = tp;
    let mut taps_t = Vec::new();
    for (i, (ci, co, s)) in block_spec(cfg.in_channels, cfg.encoder_widths)
        .into_iter()
        .enumerate()
    {
        let ce = f(co / 4);
        let (cif, cof, tf) = (f(ci), f(co), f(tc));
        let t_out = (tc - 1) / s + 1;
        let to = f(t_out);
        let mut fl = 2.0 * 2.0 * k_sub * ce * cif * tf * vf // theta, phi
            + 2.0 * k_sub * vf * vf * ce * tf // attention
            + 2.0 * cif * tf * vf * k_sub * vf // aggregation
            + 2.0 * cof * k_sub * cif * tf * vf // graph 1×1 conv
            + 2.0 * cof * cof * 9.0 * to * vf; // temporal conv
        if ci != co {
            fl += 2.0 * cof * cif * tf * vf; // gcn down
        }
        if i != 0 && (ci != co || s != 1) {
            fl += 2.0 * cof * cif * to * vf; // block residual conv
        }
        out.push(StageFlops {
            stage: format!("block{i}"),
            flops: nf * fl,
        });
        tc = t_out;
        if matches!(i, 3 | 6 | 9) {
            taps_t.push(tc);
        }
    }
    let w = cfg.encoder_widths.map(f);
    let tt = taps_t.iter().map(|&x| f(x)).collect::<Vec<_>>();
    let (tf, tq) = (f(tp), tt[2]);
    let dec = match cfg.decoder {
        DecoderKind::Teu => {
            let c = f(cfg.teu_width);
            let cin = w[0] + w[1] + w[2];
            2.0 * 2.0 * c * cin * tq * vf
                + 2.0 * c * cin * tf * vf
                + 2.0 * c * c * tf * vf
                + 2.0 * 2.0 * vf * tf * tq * c
        }
        DecoderKind::Tfgcn => {
            return Err(owas::Error::Config(
                "the FLOP count covers EPGCN and PGCN, not UQ-TFGCN".into(),
            ))
        }
        DecoderKind::Pgcn => {
            let jw = f(cfg.jpu_width);
            let proj: f64 = (0..3).map(|i| 2.0 * jw * w[i] * 3.0 * tt[i] * vf).sum();
            proj + 4.0 * (2.0 * 3.0 * jw * 3.0 * tf * vf + 2.0 * jw * 3.0 * jw * tf * vf)
        }
    };
    out.push(StageFlops {
        stage: "decoder".into(),
        flops: nf * dec,
    });
    let cd = f(cfg.feat_dim());
    let co = f(cfg.feat_dim() / 4);
    let tpp = 2.0 * co * cd * vf * 12.0 + 2.0 * co * (cd + 4.0 * co) * 3.0 * tf * vf;
    out.push(StageFlops {
        stage: "tpp".into(),
        flops: nf * tpp,
    });
    let k = f(cfg.num_classes());
    let head = match cfg.classifier_kind() {
        ClassifierKind::Joint => 2.0 * k * co * vf * tf,
        ClassifierKind::Mean1x1 => 2.0 * k * co * tf,
    };
    out.push(StageFlops {
        stage: "head".into(),
        flops: nf * head,
    });
    Ok(out)
}

/// Summary of repeated timings, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stats {
    pub median: f64,
    pub min: f64,
    pub max: f64,
    pub n: usize,
}

impl Stats {
    /// Statistics of `xs` (must be non-empty to be meaningful; empty gives NaN).
    pub fn of(xs: &[f64]) -> Self {
        let mut v = xs.to_vec();
        v.sort_by(|a, b| a.total_cmp(b));
        let n = v.len();
        let median = if n == 0 {
            f64::NAN
        } else if n % 2 == 1 {
            v[n / 2]
        } else {
            0.5 * (v[n / 2 - 1] + v[n / 2])
        };
        Self {
            median,
            min: v.first().copied().unwrap_or(f64::NAN),
            max: v.last().copied().unwrap_or(f64::NAN),
            n,
        }
    }
}

/// Times `f` `runs` times after `warmup` calls; milliseconds per call.
pub fn time_ms<E>(
    warmup: usize,
    runs: usize,
    mut f: impl FnMut() -> Result<(), E>,
) -> Result<Vec<f64>, E> {
    for _ in 0..warmup {
        f()?;
    }
    let mut ts = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t0 = Instant::now();
        f()?;
        ts.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    Ok(ts)
}

/// GFLOP/s of an `n³` SGEMM through the `gemm` crate (the kernels of candle's CPU matmul and of
/// the fast path) on `threads` threads: `(best, median)` over `runs`.
pub fn sgemm_gflops(n: usize, threads: usize, runs: usize) -> (f64, f64) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let a: Vec<f32> = (0..n * n).map(|_| rng.random::<f32>() - 0.5).collect();
    let b: Vec<f32> = (0..n * n).map(|_| rng.random::<f32>() - 0.5).collect();
    let mut c = vec![0f32; n * n];
    let par = if threads > 1 {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    };
    let ts = time_ms::<()>(1, runs.max(1), || {
        let (ra, rb) = (gemm_rm(0, n), gemm_rm(0, n));
        mm(par, (n, n, n), &mut c, gemm_rm(0, n), false, &a, ra, &b, rb);
        Ok(())
    })
    .unwrap_or_default();
    let fl = 2.0 * (n as f64).powi(3);
    let st = Stats::of(&ts);
    (fl / st.min / 1e6, fl / st.median / 1e6)
}

/// A full-size model (random weights, BN statistics perturbed so that nothing folds to a
/// no-op) for `decoder` on the layout with `nodes` nodes.
pub fn bench_model(decoder: DecoderKind, nodes: usize) -> owas::Result<Model> {
    let layout = match nodes {
        26 => Layout::bimacs(),
        50 => Layout::h2o(),
        _ => {
            return Err(owas::Error::Config(format!(
                "no layout with {nodes} nodes (26: bimacs, 50: h2o)"
            )))
        }
    };
    let cfg = match decoder {
        DecoderKind::Teu => Config::epgcn(&layout.name, layout.class_names.clone()),
        DecoderKind::Pgcn => Config::pgcn(&layout.name, layout.class_names.clone()),
        DecoderKind::Tfgcn => Config::uq_tfgcn(&layout.name, layout.class_names.clone()),
    };
    let m = Model::init(&cfg, &Device::Cpu)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    for (name, var) in m.named_vars() {
        if name.ends_with(".running_var") || (name.ends_with(".weight") && var.rank() == 1) {
            let v: Vec<f32> = (0..var.elem_count())
                .map(|_| rng.random_range(0.5..1.5))
                .collect();
            m.set_var(&name, &Tensor::from_vec(v, var.dims(), &Device::Cpu)?)?;
        }
    }
    Ok(m)
}

/// A random input `[n, 3, t, v]`.
pub fn bench_input(n: usize, t: usize, v: usize) -> owas::Result<Tensor> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let x: Vec<f32> = (0..n * 3 * t * v)
        .map(|_| rand_distr::StandardNormal.sample(&mut rng))
        .collect();
    Ok(Tensor::from_vec(x, (n, 3, t, v), &Device::Cpu)?)
}

/// One round of forward timings of one configuration.
#[derive(Debug, Clone)]
pub struct ForwardRound {
    /// Candle model, whole forward.
    pub candle: Stats,
    /// Candle model, encoder / TPP alone (medians), and decoder + head as the rest.
    pub candle_stages: Vec<(String, f64)>,
    /// Fast path, whole forward.
    pub fast: Stats,
    /// Fast path, per stage (medians).
    pub fast_stages: Vec<(String, f64)>,
    /// Largest relative difference of the fast logits from the candle logits.
    pub max_rel_diff: f64,
}

/// A model, its fast path and an input, ready to time.
pub struct ForwardCase {
    pub decoder: DecoderKind,
    pub nodes: usize,
    pub model: Model,
    pub fast: FastEpgcn,
    pub x: Tensor,
    pub flops: Vec<StageFlops>,
}

impl ForwardCase {
    /// Full-size model on `nodes` nodes, N = 1, T = 120.
    pub fn new(decoder: DecoderKind, nodes: usize, threads: usize) -> owas::Result<Self> {
        let model = bench_model(decoder, nodes)?;
        let fast = FastEpgcn::from_model(&model)?.with_threads(threads);
        let x = bench_input(1, T, nodes)?;
        let flops = forward_flops(model.net.config(), 1, T)?;
        Ok(Self {
            decoder,
            nodes,
            model,
            fast,
            x,
            flops,
        })
    }

    /// Total nominal FLOPs.
    pub fn total_flops(&self) -> f64 {
        self.flops.iter().map(|s| s.flops).sum()
    }

    /// One round: `runs` timed calls of each path after `warmup` (the candle model only when
    /// `with_candle`; its figures are NaN otherwise).
    pub fn round(
        &self,
        warmup: usize,
        runs: usize,
        with_candle: bool,
    ) -> owas::Result<ForwardRound> {
        let net = &self.model.net;
        let out = net.forward_t(&self.x, Mode::Eval)?;
        let (candle, candle_stages) = if with_candle {
            let candle = time_ms(warmup, runs, || {
                net.forward_t(&self.x, Mode::Eval).map(|_| ())
            })?;
            let mut enc_t = Vec::new();
            let mut tpp_t = Vec::new();
            for _ in 0..runs.div_ceil(2).max(1) {
                let t0 = Instant::now();
                net.encoder.forward_t(&self.x, Mode::Eval)?;
                enc_t.push(t0.elapsed().as_secs_f64() * 1e3);
                let t0 = Instant::now();
                if let Some(tpp) = &net.tpp {
                    tpp.forward_t(&out.dec, Mode::Eval)?;
                }
                tpp_t.push(t0.elapsed().as_secs_f64() * 1e3);
            }
            let candle = Stats::of(&candle);
            let (enc, tpp) = (Stats::of(&enc_t).median, Stats::of(&tpp_t).median);
            let stages = vec![
                ("encoder".to_string(), enc),
                (
                    "decoder+head".to_string(),
                    (candle.median - enc - tpp).max(0.0),
                ),
                ("tpp".to_string(), tpp),
            ];
            (candle, stages)
        } else {
            (Stats::of(&[]), Vec::new())
        };
        for _ in 0..warmup {
            self.fast.forward(&self.x)?;
        }
        let mut total = Vec::with_capacity(runs);
        let mut per: Vec<(String, Vec<f64>)> = Vec::new();
        let mut last = None;
        for _ in 0..runs {
            let t0 = Instant::now();
            let (o, st) = self.fast.forward_profiled(&self.x)?;
            total.push(t0.elapsed().as_secs_f64() * 1e3);
            for (k, ms) in st {
                match per.iter_mut().find(|(n, _)| *n == k) {
                    Some(e) => e.1.push(ms),
                    None => per.push((k, vec![ms])),
                }
            }
            last = Some(o);
        }
        let max_rel_diff = match last {
            Some(o) => rel_diff(&o.logits, &out.logits)?,
            None => f64::NAN,
        };
        Ok(ForwardRound {
            candle,
            candle_stages,
            fast: Stats::of(&total),
            fast_stages: per
                .into_iter()
                .map(|(k, v)| (k, Stats::of(&v).median))
                .collect(),
            max_rel_diff,
        })
    }
}

/// max |a − b| / max |b|.
pub fn rel_diff(a: &Tensor, b: &Tensor) -> owas::Result<f64> {
    let a: Vec<f32> = a.flatten_all()?.to_vec1()?;
    let b: Vec<f32> = b.flatten_all()?.to_vec1()?;
    let d = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs() as f64)
        .fold(0.0, f64::max);
    let s = b
        .iter()
        .map(|y| y.abs() as f64)
        .fold(0.0, f64::max)
        .max(1e-30);
    Ok(d / s)
}

/// The training step of the benchmark: the trainer's own [`Trainer::step`] (forward in
/// training mode, Mixup cross-entropy + temporal clustering loss, backward, and the trainer's
/// Nesterov SGD with weight decay 1e-3, as the reference benchmark's
/// `torch.optim.SGD(..., momentum=0.9, nesterov=True, weight_decay=1e-3)`) on a fixed random
/// batch, mixed afresh before every step by the trainer's [`Mixup`] (λ ~ Beta(0.2, 0.2),
/// random pairing).
pub struct TrainCase {
    trainer: Trainer,
    x: Tensor,
    y: Vec<i64>,
    mixup: Mixup,
    rng: rand_chacha::ChaCha8Rng,
    n: usize,
}

impl TrainCase {
    /// EPGCN on Bimacs at the given widths (full size: [`bench_model`]), batch `n`, T = 120.
    pub fn new(n: usize) -> owas::Result<Self> {
        Self::with_model(bench_model(DecoderKind::Teu, 26)?, n)
    }

    /// The step on `model`, batch `n`, T = 120.
    pub fn with_model(model: Model, n: usize) -> owas::Result<Self> {
        let cfg = model.net.config().clone();
        let v = model.net.num_nodes();
        let x = bench_input(n, T, v)?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let k = cfg.num_classes();
        let y: Vec<i64> = (0..n * T).map(|_| rng.random_range(0..k as i64)).collect();
        let optim = SgdConfig {
            lr: 0.1,
            lr_decay: 1.0,
            momentum: 0.9,
            weight_decay: 1e-3,
            nesterov: true,
        };
        let loss = LossConfig {
            mixup: true,
            mixup_alpha: 0.2,
            temporal_clustering: true,
            tc_on: TcOn::Decoder,
            tc: TcConfig::default(),
        };
        let mixup = Mixup::new(loss.mixup_alpha)?;
        Ok(Self {
            trainer: Trainer::new(model, optim, loss)?,
            x,
            y,
            mixup,
            rng,
            n,
        })
    }

    /// The model being trained.
    pub fn model(&self) -> &Model {
        self.trainer.model()
    }

    /// Nominal FLOPs of one step: forward + backward ≈ 3 × the forward's conv/matmul work.
    pub fn flops(&self) -> owas::Result<f64> {
        Ok(3.0
            * forward_flops(self.model().net.config(), self.n, T)?
                .iter()
                .map(|s| s.flops)
                .sum::<f64>())
    }

    /// Mixup of the batch and one training step (lr 0.1); returns the trainer's figures,
    /// phase timings included.
    pub fn step(&mut self) -> owas::Result<StepResult> {
        let batch = Batch::new(self.x.clone(), self.y.clone())?;
        let batch = self.mixup.apply(batch, &mut self.rng)?;
        self.trainer.step(&batch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gflop(cfg: &Config) -> f64 {
        forward_flops(cfg, 1, T)
            .unwrap()
            .iter()
            .map(|s| s.flops)
            .sum::<f64>()
            / 1e9
    }

    /// The reference's FLOP counter (torch.utils.flop_counter on the PyTorch model) gives
    /// 9.50, 18.93 and 9.27 GFLOP for these three models.
    #[test]
    fn flops_match_the_reference_counter() {
        let b = Layout::bimacs();
        let h = Layout::h2o();
        let e26 = gflop(&Config::epgcn("bimacs", b.class_names.clone()));
        let e50 = gflop(&Config::epgcn("h2o", h.class_names.clone()));
        let p26 = gflop(&Config::pgcn("bimacs", b.class_names.clone()));
        assert!((e26 - 9.50).abs() < 0.006, "EPGCN V=26: {e26}");
        assert!((e50 - 18.93).abs() < 0.006, "EPGCN V=50: {e50}");
        assert!((p26 - 9.27).abs() < 0.006, "PGCN V=26: {p26}");
        // Linear in the batch.
        let c = Config::epgcn("bimacs", b.class_names.clone());
        let f16: f64 = forward_flops(&c, 16, T)
            .unwrap()
            .iter()
            .map(|s| s.flops)
            .sum();
        assert!((f16 / 1e9 - 16.0 * e26).abs() < 1e-6);
    }

    #[test]
    fn stats_median() {
        let s = Stats::of(&[3.0, 1.0, 2.0, 10.0]);
        assert_eq!((s.median, s.min, s.max, s.n), (2.5, 1.0, 10.0, 4));
        assert_eq!(Stats::of(&[5.0, 1.0, 2.0]).median, 2.0);
    }
}
