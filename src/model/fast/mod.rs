//! A fast eval-mode execution strategy for [`Epgcn`](super::Epgcn) on the CPU.
//!
//! [`FastEpgcn`] computes the same function as `Epgcn::forward_t(x, Mode::Eval)` (logits, feat,
//! feat_head) from the same named parameters, but runs it as a sequence of GEMMs over raw
//! `[C, T, V]` buffers instead of candle tensor ops:
//! - every BatchNorm is folded into the weights and bias of the conv in front of it;
//! - a 1×1 conv is one GEMM `W [Cout, Cin] · X [Cin, T·V]`; a `k × 1` conv with padding
//!   `(k−1)/2` is `k` GEMMs over time-shifted views of `X` accumulating into one output (a time
//!   shift is an offset of `V` elements on the `[C, T, V]` layout, so nothing is copied). With a
//!   time stride `s` the input is split once into its `s` time phases, after which every tap is
//!   again a shifted contiguous view;
//! - the graph aggregation `x · adj_k` is a GEMM over `[C·T, V] · [V, V]` per subset, written
//!   straight into the subset-major layout that the following 1×1 conv reads;
//! - work that the model does on broadcast or nearest-upsampled maps is done before the
//!   broadcast: TEU's `conv_d` runs its G7 and G10 columns at their own frame rates, `conv_dt`
//!   takes the time mean of B as a per-node bias, and TPP's fusion conv applies the pooled
//!   branches over time only (they are constant over nodes);
//! - all buffers live in a workspace that is kept between calls.
//!
//! The GEMMs are the `gemm` crate's (the kernels candle's own CPU matmul uses), called with
//! explicit strides. This is a snapshot of the parameters: build it again after they change.

mod block;
mod decoder;
mod fold;
mod kernels;

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use gemm::Parallelism;

use super::gemm::{mm, rm, take, View};
use super::names::{self, Path};
use super::{ClassifierKind, Config, DecoderKind, Model};
use crate::error::Error;
use crate::layout::Layout;
use block::{Block, BlockWs};
use decoder::{DecWs, FastDec, FastJpu, FastTeu, FastTpp, TapsRef};
use fold::{Lin, Params};
use kernels::{fill_rows, node_mean_into};

/// The classifier on the TPP output.
#[derive(Debug, Clone)]
enum FastCls {
    /// `[K, C·V]` (index `c·V + v`) and bias.
    Joint(Lin),
    /// `[K, C]` and bias, on the node mean.
    Mean(Lin),
}

impl FastCls {
    /// Loads a `kind` classifier at `at` from `ch` channels over `v` nodes to `k` classes.
    fn load(
        p: &Params,
        at: &Path,
        kind: ClassifierKind,
        k: usize,
        ch: usize,
        v: usize,
    ) -> crate::Result<Self> {
        let weight = at.leaf(names::WEIGHT);
        let (w, cin) = match kind {
            ClassifierKind::Joint => (p.get(&weight, &[k, ch, 1, v])?, ch * v),
            ClassifierKind::Mean1x1 => (p.get(&weight, &[k, ch, 1])?, ch),
        };
        let lin = Lin {
            w,
            b: p.get(&at.leaf(names::BIAS), &[k])?,
            cin,
        };
        Ok(match kind {
            ClassifierKind::Joint => FastCls::Joint(lin),
            ClassifierKind::Mean1x1 => FastCls::Mean(lin),
        })
    }

    /// Logits `[K, T]` into `lg` from the TPP output `h [ch, T, V]` and its node mean
    /// `hm [ch, T]`.
    fn forward(&self, h: &[f32], hm: &[f32], ch: usize, t: usize, v: usize, lg: &mut [f32]) {
        let tv = t * v;
        match self {
            FastCls::Mean(l) => {
                let kc = l.b.len();
                fill_rows(lg, t, t, &l.b);
                mm(
                    Parallelism::None,
                    (kc, t, ch),
                    lg,
                    rm(0, t),
                    true,
                    &l.w,
                    rm(0, ch),
                    hm,
                    rm(0, t),
                );
            }
            FastCls::Joint(l) => {
                let kc = l.b.len();
                fill_rows(lg, t, t, &l.b);
                // One GEMM per channel over the nodes, reading `h` transposed in place.
                for ci in 0..ch {
                    mm(
                        Parallelism::None,
                        (kc, t, v),
                        lg,
                        rm(0, t),
                        true,
                        &l.w,
                        rm(ci * v, ch * v),
                        h,
                        View {
                            off: ci * tv,
                            rs: 1,
                            cs: v,
                        },
                    );
                }
            }
        }
    }
}

/// What [`FastEpgcn::forward`] returns (the eval-mode outputs of `Epgcn::forward_t`).
#[derive(Debug, Clone)]
pub struct FastOutput {
    /// `[N, K, T]` per-frame class scores.
    pub logits: Tensor,
    /// `[N, Cd, T]` decoder map averaged over nodes.
    pub feat: Tensor,
    /// `[N, Cd/4, T]` TPP output averaged over nodes.
    pub feat_head: Tensor,
}

/// Wall time of each stage of the last profiled forward, in milliseconds, in order.
pub type StageTimes = Vec<(String, f64)>;

/// All buffers of one forward pass, reused between calls.
#[derive(Default)]
struct Workspace {
    x: Vec<f32>,
    outs: Vec<Vec<f32>>,
    blk: BlockWs,
    dec: DecWs,
}

/// The eval-mode fast path of an [`Epgcn`](super::Epgcn) (see the module docs).
pub struct FastEpgcn {
    cfg: Config,
    v: usize,
    /// data_bn as per-(c, v) scale and shift, index `v·C + c`.
    data_bn: (Vec<f32>, Vec<f32>),
    blocks: Vec<Block>,
    dec: FastDec,
    tpp: FastTpp,
    cls: FastCls,
    threads: usize,
    ws: Mutex<Workspace>,
}

impl std::fmt::Debug for FastEpgcn {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FastEpgcn")
            .field("cfg", &self.cfg)
            .field("threads", &self.threads)
            .finish()
    }
}

/// Stage names, in execution order.
const BLOCK_NAMES: [&str; 10] = [
    "block0", "block1", "block2", "block3", "block4", "block5", "block6", "block7", "block8",
    "block9",
];

impl FastEpgcn {
    /// Whether the fast path implements this architecture: PGCN's, 2s-AGCN's and ST-GCN's
    /// encoders under either decoder. CTR-GCN runs on candle.
    pub fn covers(cfg: &Config) -> bool {
        !matches!(
            cfg.encoder,
            super::EncoderKind::Ctrgcn | super::EncoderKind::Tfgcn
        )
    }

    /// Builds the fast path from a model's current parameters.
    pub fn from_model(m: &Model) -> crate::Result<Self> {
        let vars: HashMap<String, Tensor> = m
            .named_vars()
            .into_iter()
            .map(|(k, v)| (k, v.as_tensor().clone()))
            .collect();
        Self::from_named(m.net.config(), &vars)
    }

    /// Builds the fast path from named parameters (the model's variable names, see
    /// [`names`], as in a checkpoint) and a configuration.
    pub fn from_named(cfg: &Config, vars: &HashMap<String, Tensor>) -> crate::Result<Self> {
        Self::from_params(cfg, &Params::new(vars))
    }

    fn from_params(cfg: &Config, p: &Params) -> crate::Result<Self> {
        cfg.validate()?;
        if !Self::covers(cfg) {
            return Err(crate::Error::Config(format!(
                "the fast engine does not implement the {} encoder (use `engine: candle`)",
                cfg.encoder.name()
            )));
        }
        let layout = Layout::by_name(&cfg.layout)?;
        let v = layout.num_nodes();
        let a = layout.partition();
        let cin = cfg.in_channels;
        let data_bn_at = names::data_bn();
        let (mut sc, mut sh) = p.bn(&data_bn_at, cin * v)?;
        super::input_norm::pin_untrained(
            &mut sc,
            &mut sh,
            &p.get(&data_bn_at.leaf(names::RUNNING_VAR), &[cin * v])?,
            &p.get(&data_bn_at.leaf(names::BIAS), &[cin * v])?,
        );
        let data_bn = (
            sc.iter().map(|&x| x as f32).collect(),
            sh.iter().map(|&x| x as f32).collect(),
        );
        let blocks = super::encoder::block_spec(cin, cfg.encoder_widths)
            .into_iter()
            .enumerate()
            .map(|(i, spec)| {
                Block::load(
                    p,
                    &names::encoder_block(i),
                    spec,
                    i == 0,
                    &a,
                    v,
                    cfg.encoder,
                )
            })
            .collect::<crate::Result<Vec<_>>>()?;
        let w = cfg.encoder_widths;
        let dec_at = names::decoder();
        let dec = match cfg.decoder {
            DecoderKind::Teu => FastDec::Teu(FastTeu::load(p, &dec_at, w, cfg.teu_width)?),
            DecoderKind::Pgcn => FastDec::Jpu(FastJpu::load(p, &dec_at, w, cfg.jpu_width)?),
            DecoderKind::Tfgcn => {
                return Err(crate::Error::Config(
                    "the fast engine does not cover UQ-TFGCN (it runs on candle)".into(),
                ))
            }
        };
        let tpp = FastTpp::load(p, &names::tpp(), cfg.feat_dim(), v)?;
        let cls = FastCls::load(
            p,
            &names::cls(),
            cfg.classifier_kind(),
            cfg.num_classes(),
            tpp.c_out,
            v,
        )?;
        let threads = rayon::current_num_threads().max(1);
        Ok(Self {
            cfg: cfg.clone(),
            v,
            data_bn,
            blocks,
            dec,
            tpp,
            cls,
            threads,
            ws: Mutex::new(Workspace::default()),
        })
    }

    /// Sets how many threads the GEMMs use (default: rayon's pool size).
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.max(1);
        self
    }

    /// A copy of the same weights with a workspace of its own and `threads` GEMM threads, so
    /// that it runs beside this one instead of waiting for its workspace (parallel replay's
    /// workers).
    pub fn fork(&self, threads: usize) -> Self {
        Self {
            cfg: self.cfg.clone(),
            v: self.v,
            data_bn: self.data_bn.clone(),
            blocks: self.blocks.clone(),
            dec: self.dec.clone(),
            tpp: self.tpp.clone(),
            cls: self.cls.clone(),
            threads: threads.max(1),
            ws: Mutex::new(Workspace::default()),
        }
    }

    /// The model's configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Eval-mode forward on `x [N, C, T, V]`; T need not be divisible by 4 (padded and
    /// cropped as the candle model does).
    pub fn forward(&self, x: &Tensor) -> crate::Result<FastOutput> {
        self.run(x, None)
    }

    /// [`forward`](Self::forward) that also returns the time of each stage (summed over the
    /// batch).
    pub fn forward_profiled(&self, x: &Tensor) -> crate::Result<(FastOutput, StageTimes)> {
        let mut prof = Vec::new();
        let out = self.run(x, Some(&mut prof))?;
        Ok((out, prof))
    }

    /// Eval-mode forward on one window as the stream holds it, `coords [t, V, 3]` row-major,
    /// with no tensor on the way: logits `[K, t]` and features `[Cd, t]`, row-major.
    pub fn forward_window(&self, coords: &[f32], t: usize) -> crate::Result<(Vec<f32>, Vec<f32>)> {
        let c = self.cfg.in_channels;
        if t == 0 || coords.len() != t * self.v * c {
            return Err(Error::Input(format!(
                "window of {} values, expected {t}×{}×{c}",
                coords.len(),
                self.v
            )));
        }
        let (logits, feat, _) = self.run_on(coords, InputOrder::Tvc, 1, t, None)?;
        Ok((logits, feat))
    }

    fn run(&self, x: &Tensor, prof: Option<&mut StageTimes>) -> crate::Result<FastOutput> {
        let (n, c, t, v) = x.dims4()?;
        if v != self.v || c != self.cfg.in_channels {
            return Err(Error::Input(format!(
                "model expects [N, {}, T, {}] input, got {:?}",
                self.cfg.in_channels,
                self.v,
                x.dims()
            )));
        }
        if t == 0 {
            return Err(Error::Input("empty input (T = 0)".into()));
        }
        let input: Vec<f32> = x.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let (logits, feat, feat_head) = self.run_on(&input, InputOrder::Nctv, n, t, prof)?;
        let dev = Device::Cpu;
        let (kc, cd, ch) = (self.cfg.num_classes(), self.cfg.feat_dim(), self.tpp.c_out);
        Ok(FastOutput {
            logits: Tensor::from_vec(logits, (n, kc, t), &dev)?,
            feat: Tensor::from_vec(feat, (n, cd, t), &dev)?,
            feat_head: Tensor::from_vec(feat_head, (n, ch, t), &dev)?,
        })
    }

    /// The forward pass on `n` inputs of `t` frames laid out as `order` says: logits
    /// `[N, K, t]`, features `[N, Cd, t]` and head features `[N, C_h, t]`, row-major.
    #[allow(clippy::type_complexity)]
    fn run_on(
        &self,
        input: &[f32],
        order: InputOrder,
        n: usize,
        t: usize,
        mut prof: Option<&mut StageTimes>,
    ) -> crate::Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        let (c, v) = (self.cfg.in_channels, self.v);
        let tp = t.div_ceil(4) * 4;
        let kc = self.cfg.num_classes();
        let cd = self.cfg.feat_dim();
        let ch = self.tpp.c_out;
        let mut logits = vec![0f32; n * kc * t];
        let mut feat = vec![0f32; n * cd * t];
        let mut feat_head = vec![0f32; n * ch * t];
        let par = if self.threads > 1 {
            Parallelism::Rayon(self.threads)
        } else {
            Parallelism::None
        };
        let mut guard = self.ws.lock().unwrap_or_else(|e| e.into_inner());
        let ws = &mut *guard;
        if ws.outs.len() < self.blocks.len() {
            ws.outs.resize_with(self.blocks.len(), Vec::new);
        }
        let mut lap = |name: &str, t0: &mut Instant| {
            if let Some(p) = prof.as_deref_mut() {
                let ms = t0.elapsed().as_secs_f64() * 1e3;
                match p.iter_mut().find(|(k, _)| k == name) {
                    Some(e) => e.1 += ms,
                    None => p.push((name.to_string(), ms)),
                }
                *t0 = Instant::now();
            }
        };
        for s in 0..n {
            let mut t0 = Instant::now();
            // Zero padding to tp frames, then the input BN (channel index v·C + c), which
            // maps the padded zeros to its shift as in the candle model.
            let xs = &input[s * c * t * v..(s + 1) * c * t * v];
            let xb = take(&mut ws.x, c * tp * v);
            for ci in 0..c {
                for tt in 0..tp {
                    for nd in 0..v {
                        let j = nd * c + ci;
                        let raw = if tt < t {
                            match order {
                                InputOrder::Nctv => xs[(ci * t + tt) * v + nd],
                                InputOrder::Tvc => xs[(tt * v + nd) * c + ci],
                            }
                        } else {
                            0.0
                        };
                        xb[(ci * tp + tt) * v + nd] = raw * self.data_bn.0[j] + self.data_bn.1[j];
                    }
                }
            }
            lap("data_bn", &mut t0);
            let mut tcur = tp;
            let mut tlen = [0usize; 10];
            for (i, blk) in self.blocks.iter().enumerate() {
                let (before, after) = ws.outs.split_at_mut(i);
                let src: &[f32] = if i == 0 { &ws.x } else { &before[i - 1] };
                tcur = blk.forward(par, src, tcur, v, &mut ws.blk, &mut after[0]);
                tlen[i] = tcur;
                lap(BLOCK_NAMES[i], &mut t0);
            }
            let w = self.cfg.encoder_widths;
            let taps = TapsRef {
                g4: (&ws.outs[3][..w[0] * tlen[3] * v], w[0], tlen[3]),
                g7: (&ws.outs[6][..w[1] * tlen[6] * v], w[1], tlen[6]),
                g10: (&ws.outs[9][..w[2] * tlen[9] * v], w[2], tlen[9]),
            };
            match &self.dec {
                FastDec::Teu(d) => d.forward(par, self.threads, &taps, v, &mut ws.dec),
                FastDec::Jpu(d) => d.forward(par, &taps, v, &mut ws.dec),
            }
            lap("decoder", &mut t0);
            self.tpp.forward(par, tp, v, &mut ws.dec);
            lap("tpp", &mut t0);
            let dws = &mut ws.dec;
            let tv = tp * v;
            let h = &dws.h[..ch * tv];
            let hm = take(&mut dws.hm, ch * tp);
            node_mean_into(h, ch, tp, v, hm, tp);
            let mut lg = vec![0f32; kc * tp];
            self.cls.forward(h, hm, ch, tp, v, &mut lg);
            // Outputs, cropped to t frames.
            let crop = |src: &[f32], rows: usize, dst: &mut [f32]| {
                for r in 0..rows {
                    dst[r * t..(r + 1) * t].copy_from_slice(&src[r * tp..r * tp + t]);
                }
            };
            crop(&lg, kc, &mut logits[s * kc * t..(s + 1) * kc * t]);
            crop(hm, ch, &mut feat_head[s * ch * t..(s + 1) * ch * t]);
            let mut em = vec![0f32; cd * tp];
            node_mean_into(&dws.e[..cd * tv], cd, tp, v, &mut em, tp);
            crop(&em, cd, &mut feat[s * cd * t..(s + 1) * cd * t]);
            lap("head", &mut t0);
        }
        drop(guard);
        Ok((logits, feat, feat_head))
    }
}

/// How the values of an input are laid out.
#[derive(Clone, Copy)]
enum InputOrder {
    /// `[N, C, T, V]`, the network's tensor layout.
    Nctv,
    /// `[T, V, C]`, a window as the stream holds it.
    Tvc,
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    use super::*;

    /// A model whose encoder the fast path does not implement (CTR-GCN) is refused with the
    /// encoder named (the runtime then runs it on candle).
    #[test]
    fn other_encoders_are_refused_by_name() {
        let l = Layout::bimacs();
        {
            let enc = crate::model::EncoderKind::Ctrgcn;
            let mut cfg = Config::with_tpp(enc, "bimacs", l.class_names.clone());
            cfg.encoder_widths = [4, 4, 8];
            cfg.jpu_width = 4;
            let m = Model::init(&cfg, &candle_core::Device::Cpu).unwrap();
            assert!(!FastEpgcn::covers(&cfg));
            let e = FastEpgcn::from_model(&m).err().map(|e| e.to_string());
            assert!(
                e.as_deref().is_some_and(|e| e.contains(enc.name())),
                "{e:?}"
            );
        }
    }

    /// The loader and the candle constructors spell the same parameter set: every variable of
    /// the candle model is read, and nothing else is, for each decoder and classifier.
    #[test]
    fn loader_reads_exactly_the_model_variables() {
        let layout = Layout::bimacs();
        use crate::model::EncoderKind;
        let systems = [
            (EncoderKind::Pgcn, DecoderKind::Teu),
            (EncoderKind::Pgcn, DecoderKind::Pgcn),
            (EncoderKind::Agcn, DecoderKind::Pgcn),
            (EncoderKind::Stgcn, DecoderKind::Pgcn),
        ];
        for (encoder, decoder) in systems {
            for kind in [ClassifierKind::Joint, ClassifierKind::Mean1x1] {
                let mut cfg = Config::epgcn("bimacs", layout.class_names[..5].to_vec());
                cfg.encoder = encoder;
                cfg.decoder = decoder;
                cfg.classifier = Some(kind);
                cfg.encoder_widths = [8, 8, 16];
                cfg.teu_width = 8;
                cfg.jpu_width = 8;
                let m = Model::init(&cfg, &Device::Cpu).unwrap();
                let vars: HashMap<String, Tensor> = m
                    .named_vars()
                    .into_iter()
                    .map(|(k, v)| (k, v.as_tensor().clone()))
                    .collect();
                let p = Params::new(&vars);
                FastEpgcn::from_params(&cfg, &p).unwrap();
                let want: BTreeSet<String> = vars.keys().cloned().collect();
                assert_eq!(p.read_names(), want, "{encoder:?} {decoder:?} {kind:?}");
            }
        }
    }
}
