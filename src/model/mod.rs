//! EPGCN and its PGCN baseline, in candle.
//!
//! `x ∈ R^{N×3×T×V}` → encoder taps (G4, G7, G10) → decoder (TEU for EPGCN, JPU for PGCN) →
//! TPP → classifier, giving per-frame `logits [N, K, T]`, the decoder features `feat [N, Cd, T]`
//! (clustered for novel classes and used by the temporal clustering loss) and `feat_head`.
//! Parameter names follow the reference PyTorch implementation one to one ([`names`]).

pub mod decoder;
pub mod encoder;
pub mod fast;
pub mod gemm;
pub mod input_norm;
pub mod names;
pub mod nn;
pub mod ops;
pub mod runner;
pub mod tfgcn;

use candle_core::{DType, Device, Module, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::layout::Layout;
use decoder::{Jpu, Teu, Tpp};
use encoder::{Encoder, Taps};
pub use nn::Mode;

/// Which decoder sits on the encoder taps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DecoderKind {
    /// PGCN: JPU + pyramid pooling head + (1, V) conv classifier.
    Pgcn,
    /// EPGCN: TEU + TPP + node mean + 1×1 conv classifier.
    Teu,
    /// UQ-TFGCN's own head on G10 alone (linear bottlenecks, pyramid pooling, feature fusion,
    /// separable-conv classifier; [`tfgcn`]); only with `encoder: tfgcn`.
    Tfgcn,
}

impl DecoderKind {
    /// The name used in configs.
    pub fn name(self) -> &'static str {
        match self {
            DecoderKind::Pgcn => "pgcn",
            DecoderKind::Teu => "teu",
            DecoderKind::Tfgcn => "tfgcn",
        }
    }

    /// What the decoder is, in words (for `owas info`).
    pub fn describe(self) -> &'static str {
        match self {
            DecoderKind::Pgcn => "PGCN's JPU + pyramid pooling",
            DecoderKind::Teu => "EPGCN's TEU + temporal pyramid pooling",
            DecoderKind::Tfgcn => "UQ-TFGCN's head",
        }
    }
}

/// Which graph convolution network the encoder is (`model.encoder`). All of them keep the
/// ten-block layout of ST-GCN (widths `w0 ×4, w1 ×3` from a stride-2 block, `w2 ×3` from
/// another, 9×1 temporal convs) and tap G4, G7 and G10 for the decoder, so any of them sits
/// under either decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum EncoderKind {
    /// PGCN's attention graph conv: `A + PA + sigmoid(s · θᵀφ)` (EPGCN's encoder).
    #[default]
    Pgcn,
    /// ST-GCN (Yan et al. 2018): a 1×1 conv per subset, then the fixed partition scaled by a
    /// learned edge importance, `Σ_k (W_k x + b_k)(A_k ⊙ M_k)`.
    Stgcn,
    /// The joint stream of 2s-AGCN (Shi et al. 2019): `A + PA + softmax(θᵀφ)`, the softmax
    /// over each column's source nodes.
    Agcn,
    /// CTR-GCN (Chen et al. 2021): a learned topology per subset refined channel by channel,
    /// and multi-scale temporal convs (kernel 5, dilations 1 and 2, max pool, 1×1).
    Ctrgcn,
    /// UQ-TFGCN's encoder (Xing et al. 2024): CTR-GCN's graph conv, eight-branch temporal
    /// convs (dilations 1–9), spectral-normalised residual paths ([`tfgcn`]); only with
    /// `decoder: tfgcn`.
    Tfgcn,
}

impl EncoderKind {
    /// The name used in configs.
    pub fn name(self) -> &'static str {
        match self {
            EncoderKind::Pgcn => "pgcn",
            EncoderKind::Stgcn => "stgcn",
            EncoderKind::Agcn => "agcn",
            EncoderKind::Ctrgcn => "ctrgcn",
            EncoderKind::Tfgcn => "tfgcn",
        }
    }
}

/// The classifier on the TPP output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClassifierKind {
    /// A conv with a `(1, V)` kernel over all nodes (PGCN).
    Joint,
    /// Mean over nodes, then a 1×1 conv (EPGCN).
    Mean1x1,
}

impl ClassifierKind {
    /// What the classifier is, in words (for `owas info`).
    pub fn describe(self) -> &'static str {
        match self {
            ClassifierKind::Joint => "a (1, V) conv over all nodes",
            ClassifierKind::Mean1x1 => "node mean, then a 1x1 conv",
        }
    }
}

/// Architecture of a model. Stored in every checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Layout name (`bimacs`, `h2o`); fixes V and the graph.
    pub layout: String,
    /// Output class names, in logit order.
    pub classes: Vec<String>,
    /// Encoder network; model files from before the choice existed hold PGCN's.
    #[serde(default)]
    pub encoder: EncoderKind,
    pub decoder: DecoderKind,
    /// Classifier; `None` picks the decoder's own (joint for PGCN, mean1x1 for TEU).
    #[serde(default)]
    pub classifier: Option<ClassifierKind>,
    /// Encoder stage widths (64, 128, 256 at full size).
    #[serde(default = "default_widths")]
    pub encoder_widths: [usize; 3],
    /// JPU projection width (64 at full size).
    #[serde(default = "default_jpu")]
    pub jpu_width: usize,
    /// TEU width c (134 at full size).
    #[serde(default = "default_teu")]
    pub teu_width: usize,
    /// Input channels per node (x, y, z).
    #[serde(default = "default_in")]
    pub in_channels: usize,
}

fn default_widths() -> [usize; 3] {
    [64, 128, 256]
}
fn default_jpu() -> usize {
    64
}
fn default_teu() -> usize {
    134
}
fn default_in() -> usize {
    3
}

impl Config {
    /// Full-size EPGCN (TEU width 134) on `layout`, with the given output classes.
    pub fn epgcn(layout: &str, classes: Vec<String>) -> Self {
        Self {
            layout: layout.into(),
            classes,
            encoder: EncoderKind::Pgcn,
            decoder: DecoderKind::Teu,
            classifier: None,
            encoder_widths: default_widths(),
            jpu_width: default_jpu(),
            teu_width: default_teu(),
            in_channels: 3,
        }
    }

    /// Full-size PGCN on `layout`.
    pub fn pgcn(layout: &str, classes: Vec<String>) -> Self {
        Self {
            decoder: DecoderKind::Pgcn,
            ..Self::epgcn(layout, classes)
        }
    }

    /// A comparison system of the paper's Table I: `encoder` under PGCN's decoder (JPU + TPP
    /// + joint classifier), "ST-GCN+TPP" and "AGCN+TPP".
    pub fn with_tpp(encoder: EncoderKind, layout: &str, classes: Vec<String>) -> Self {
        Self {
            encoder,
            ..Self::pgcn(layout, classes)
        }
    }

    /// UQ-TFGCN (the authors' TFGCN with spectral-normalised residual paths) at full size.
    pub fn uq_tfgcn(layout: &str, classes: Vec<String>) -> Self {
        Self {
            encoder: EncoderKind::Tfgcn,
            decoder: DecoderKind::Tfgcn,
            ..Self::epgcn(layout, classes)
        }
    }

    /// The classifier in effect on the TPP output (TFGCN's head has its own, see [`tfgcn`]).
    pub fn classifier_kind(&self) -> ClassifierKind {
        self.classifier.unwrap_or(match self.decoder {
            DecoderKind::Pgcn => ClassifierKind::Joint,
            DecoderKind::Teu | DecoderKind::Tfgcn => ClassifierKind::Mean1x1,
        })
    }

    /// Channels of the decoder features (`feat`).
    pub fn feat_dim(&self) -> usize {
        match self.decoder {
            DecoderKind::Pgcn => Jpu::out_channels(self.jpu_width),
            DecoderKind::Teu => Teu::out_channels(self.teu_width),
            DecoderKind::Tfgcn => tfgcn::decoder_widths(self.encoder_widths)[2],
        }
    }

    /// Number of output classes K.
    pub fn num_classes(&self) -> usize {
        self.classes.len()
    }

    /// Checks the configuration for consistency.
    pub fn validate(&self) -> crate::Result<()> {
        let bad = |m: String| Err(crate::Error::Config(m));
        Layout::by_name(&self.layout)?;
        if self.classes.is_empty() {
            return bad("model has no classes".into());
        }
        if self.encoder_widths.iter().any(|&w| w < 4 || w % 4 != 0) {
            return bad(format!(
                "encoder widths must be multiples of 4, got {:?}",
                self.encoder_widths
            ));
        }
        if !self.feat_dim().is_multiple_of(4) {
            return bad(format!(
                "decoder width {} must be a multiple of 4",
                self.feat_dim()
            ));
        }
        if self.teu_width == 0 || self.jpu_width == 0 || self.in_channels == 0 {
            return bad("widths must be positive".into());
        }
        let tf_enc = self.encoder == EncoderKind::Tfgcn;
        let tf_dec = self.decoder == DecoderKind::Tfgcn;
        if tf_enc != tf_dec {
            return bad(format!(
                "encoder {} with decoder {}: UQ-TFGCN's encoder and decoder (`tfgcn`) only go together",
                self.encoder.name(),
                self.decoder.name()
            ));
        }
        if tf_enc && self.encoder_widths.iter().any(|w| w % 8 != 0) {
            return bad(format!(
                "TFGCN's widths must be multiples of 8 (eight temporal branches), got {:?}",
                self.encoder_widths
            ));
        }
        Ok(())
    }
}

/// What one forward pass returns.
#[derive(Debug, Clone)]
pub struct Output {
    /// `[N, K, T]` per-frame class scores.
    pub logits: Tensor,
    /// `[N, Cd, T]` decoder map averaged over nodes.
    pub feat: Tensor,
    /// `[N, Cd/4, T]` TPP output averaged over nodes.
    pub feat_head: Tensor,
    /// Encoder taps (cropped to the input length only for G4 when padding was needed).
    pub taps: Taps,
    /// `[N, Cd, T, V]` decoder map.
    pub dec: Tensor,
}

#[derive(Debug, Clone)]
enum Dec {
    Jpu(Jpu),
    Teu(Teu),
    Tf(Box<tfgcn::TfHead>),
}

#[derive(Debug, Clone)]
enum Classifier {
    Joint(nn::NodeConv),
    Mean1x1 { weight: Tensor, bias: Tensor },
}

/// EPGCN (or PGCN, by `Config::decoder`).
#[derive(Debug, Clone)]
pub struct Epgcn {
    cfg: Config,
    v: usize,
    pub encoder: Encoder,
    decoder: Dec,
    /// The pyramid pooling head (none under TFGCN's head, which pools its own way).
    pub tpp: Option<Tpp>,
    cls: Option<Classifier>,
}

impl Epgcn {
    /// Builds the model; every variable comes from `vb` under the reference names.
    pub fn new(cfg: &Config, vb: VarBuilder) -> crate::Result<Self> {
        cfg.validate()?;
        let layout = Layout::by_name(&cfg.layout)?;
        let v = layout.num_nodes();
        let a =
            Tensor::from_vec(layout.partition(), (3, v, v), vb.device())?.to_dtype(vb.dtype())?;
        let w = cfg.encoder_widths;
        let encoder = Encoder::new(cfg.encoder, cfg.in_channels, w, &a, vb.pp(names::ENCODER))?;
        let k = cfg.num_classes();
        let (decoder, tpp, cls) = match cfg.decoder {
            DecoderKind::Tfgcn => {
                let head = tfgcn::TfHead::new(w, v, k, vb.pp(names::DECODER), vb.pp(names::CLS))?;
                (Dec::Tf(Box::new(head)), None, None)
            }
            kind => {
                let decoder = match kind {
                    DecoderKind::Pgcn => {
                        Dec::Jpu(Jpu::new(w, cfg.jpu_width, vb.pp(names::DECODER))?)
                    }
                    _ => Dec::Teu(Teu::new(w, cfg.teu_width, vb.pp(names::DECODER))?),
                };
                let cd = cfg.feat_dim();
                let tpp = Tpp::new(cd, v, vb.pp(names::TPP))?;
                let ch = tpp.c_out();
                let cls = match cfg.classifier_kind() {
                    ClassifierKind::Joint => {
                        Classifier::Joint(nn::NodeConv::new(ch, k, v, true, vb.pp(names::CLS))?)
                    }
                    ClassifierKind::Mean1x1 => {
                        let b = 1.0 / (ch as f64).sqrt();
                        let init = candle_nn::Init::Uniform { lo: -b, up: b };
                        let vb = vb.pp(names::CLS);
                        Classifier::Mean1x1 {
                            weight: vb.get_with_hints((k, ch, 1), names::WEIGHT, init)?,
                            bias: vb.get_with_hints(k, names::BIAS, init)?,
                        }
                    }
                };
                (decoder, Some(tpp), Some(cls))
            }
        };
        Ok(Self {
            cfg: cfg.clone(),
            v,
            encoder,
            decoder,
            tpp,
            cls,
        })
    }

    /// The model's configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Number of graph nodes the model expects.
    pub fn num_nodes(&self) -> usize {
        self.v
    }

    /// Forward pass on `x [N, C, T, V]`. T need not be divisible by 4: the input is padded at
    /// the end with zeros and the outputs are cropped back to T.
    pub fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Output> {
        let (_n, c, t, v) = x.dims4()?;
        if v != self.v || c != self.cfg.in_channels {
            candle_core::bail!(
                "model expects [N, {}, T, {}] input, got {:?}",
                self.cfg.in_channels,
                self.v,
                x.dims()
            )
        }
        if t == 0 {
            candle_core::bail!("empty input (T = 0)")
        }
        let tp = t.div_ceil(4) * 4;
        let xp = if tp != t {
            x.pad_with_zeros(2, 0, tp - t)?
        } else {
            x.clone()
        };
        let taps = self.encoder.forward_t(&xp, mode)?;
        let crop = |x: Tensor| if tp != t { x.narrow(2, 0, t) } else { Ok(x) };
        let dec = match &self.decoder {
            Dec::Jpu(j) => j.forward_t(&taps, mode)?,
            Dec::Teu(d) => d.forward_t(&taps, mode)?,
            Dec::Tf(head) => {
                let o = head.forward_t(&taps.g10, tp, mode)?;
                let feat = crop(o.feat)?;
                return Ok(Output {
                    logits: crop(o.logits)?,
                    feat_head: feat.clone(),
                    feat,
                    dec: crop(o.dec)?,
                    taps,
                });
            }
        };
        let (Some(tpp), Some(cls)) = (&self.tpp, &self.cls) else {
            candle_core::bail!("model without its pyramid pooling head")
        };
        let h = tpp.forward_t(&dec, mode)?;
        let logits = match cls {
            Classifier::Joint(conv) => conv.forward(&h)?,
            Classifier::Mean1x1 { weight, bias } => {
                let k = self.cfg.num_classes();
                let w = weight.reshape((k, weight.dim(1)?))?;
                w.broadcast_matmul(&nn::node_mean(&h)?)?
                    .broadcast_add(&bias.reshape((1, k, 1))?)?
            }
        };
        let feat = nn::node_mean(&dec)?;
        let feat_head = nn::node_mean(&h)?;
        Ok(Output {
            logits: crop(logits)?,
            feat: crop(feat)?,
            feat_head: crop(feat_head)?,
            dec: crop(dec)?,
            taps,
        })
    }
}

impl Module for Epgcn {
    /// Eval-mode logits.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.forward_t(x, Mode::Eval)?.logits)
    }
}

/// Creates every variable of a new model inside a [`VarMap`], drawing initial values from a
/// generator seeded by `(seed, variable name)`. candle's CPU generator cannot be seeded, and
/// reproducible runs need reproducible initial weights; keying on the name also makes the
/// values independent of construction order.
struct SeededInit {
    varmap: VarMap,
    seed: u64,
}

impl SeededInit {
    fn draw(
        &self,
        shape: &candle_core::Shape,
        name: &str,
        init: candle_nn::Init,
    ) -> Result<Vec<f32>> {
        use rand::{Rng, SeedableRng};
        use rand_distr::{Distribution, Normal};
        let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ self.seed;
        for b in name.bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(h);
        let n = shape.elem_count();
        Ok(match init {
            candle_nn::Init::Const(c) => vec![c as f32; n],
            candle_nn::Init::Randn { mean, stdev } => {
                let d = Normal::new(mean, stdev.max(0.0))
                    .map_err(|e| candle_core::Error::Msg(format!("init of {name}: {e}")))?;
                (0..n).map(|_| d.sample(&mut rng) as f32).collect()
            }
            candle_nn::Init::Uniform { lo, up } => {
                (0..n).map(|_| rng.random_range(lo..=up) as f32).collect()
            }
            candle_nn::Init::Kaiming { .. } => {
                candle_core::bail!("variable {name}: Kaiming hints are not used by this model")
            }
        })
    }
}

impl candle_nn::var_builder::SimpleBackend for SeededInit {
    fn get(
        &self,
        s: candle_core::Shape,
        name: &str,
        h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> Result<Tensor> {
        let mut data = self.varmap.data().lock().unwrap_or_else(|e| e.into_inner());
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!(
                    "variable {name} requested as {s:?}, exists as {:?}",
                    v.shape()
                )
            }
            return Ok(v.as_tensor().clone());
        }
        let t = Tensor::from_vec(self.draw(&s, name, h)?, s, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        let data = self.varmap.data().lock().unwrap_or_else(|e| e.into_inner());
        match data.get(name) {
            Some(v) => Ok(v.as_tensor().clone()),
            None => candle_core::bail!("no variable {name}"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .map(|d| d.contains_key(name))
            .unwrap_or(false)
    }
}

/// True for variables that are statistics, not trained parameters.
pub fn is_buffer(name: &str) -> bool {
    names::is_statistic(name)
}

/// A model with its variables, ready to train or run.
pub struct Model {
    pub net: Epgcn,
    pub varmap: VarMap,
    pub device: Device,
}

impl Model {
    /// A freshly initialised model (seed 0).
    pub fn init(cfg: &Config, device: &Device) -> crate::Result<Self> {
        Self::init_seeded(cfg, device, 0)
    }

    /// A freshly initialised model whose weights are a function of `seed` alone.
    pub fn init_seeded(cfg: &Config, device: &Device, seed: u64) -> crate::Result<Self> {
        let varmap = VarMap::new();
        let backend = SeededInit {
            varmap: varmap.clone(),
            seed,
        };
        let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone());
        let net = Epgcn::new(cfg, vb)?;
        let model = Self {
            net,
            varmap,
            device: device.clone(),
        };
        if matches!(cfg.encoder, EncoderKind::Ctrgcn | EncoderKind::Tfgcn) {
            let layout = Layout::by_name(&cfg.layout)?;
            let v = layout.num_nodes();
            let a = Tensor::from_vec(layout.partition(), (3, v, v), device)?;
            let pa = encoder::ctr_topology(&a)?;
            for i in 0..encoder::block_spec(cfg.in_channels, cfg.encoder_widths).len() {
                let name = format!(
                    "{}.{}.{}.{}",
                    names::ENCODER,
                    names::block(i),
                    names::GCN,
                    names::PA
                );
                model.set_var(&name, &pa)?;
            }
        }
        Ok(model)
    }

    /// Trainable variables (not BN statistics), sorted by name for determinism.
    pub fn trainable(&self) -> Vec<(String, Var)> {
        self.named_vars()
            .into_iter()
            .filter(|(n, _)| !is_buffer(n))
            .collect()
    }

    /// All variables by name, sorted.
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        let data = self.varmap.data().lock().unwrap_or_else(|e| e.into_inner());
        let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Number of trainable scalars.
    pub fn num_params(&self) -> usize {
        self.trainable().iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// Overwrites variable `name` with `value` (shape must match).
    pub fn set_var(&self, name: &str, value: &Tensor) -> crate::Result<()> {
        let data = self.varmap.data().lock().unwrap_or_else(|e| e.into_inner());
        let var = data
            .get(name)
            .ok_or_else(|| crate::Error::Other(format!("model has no variable `{name}`")))?;
        if var.dims() != value.dims() {
            return Err(crate::Error::Other(format!(
                "variable `{name}` has shape {:?}, the value has {:?}",
                var.dims(),
                value.dims()
            )));
        }
        var.set(&value.to_dtype(DType::F32)?.to_device(&self.device)?)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(l: &Layout) -> Vec<String> {
        l.class_names.clone()
    }

    #[test]
    fn param_counts_full_size() {
        let l = Layout::bimacs();
        let dev = Device::Cpu;
        let p = Model::init(&Config::pgcn("bimacs", names(&l)), &dev).unwrap();
        assert_eq!(p.num_params(), 5_421_600);
        let e = Model::init(&Config::epgcn("bimacs", names(&l)), &dev).unwrap();
        assert_eq!(e.num_params(), 5_631_412);
    }

    /// The paper prints 5.05 M for ST-GCN+TPP and 5.42 M for AGCN+TPP (Table I, K = 14,
    /// V = 26). PGCN's count less its attention embeddings (θ, φ: 328,032), scales s (30) and
    /// the graph convs' down paths (42,496) is ST-GCN+TPP's, whose edge importances have the
    /// size of PA; AGCN+TPP is PGCN without the scales.
    #[test]
    fn param_counts_of_the_comparison_systems() {
        let l = Layout::bimacs();
        let dev = Device::Cpu;
        let count = |e: EncoderKind| {
            Model::init(&Config::with_tpp(e, "bimacs", names(&l)), &dev)
                .unwrap()
                .num_params()
        };
        assert_eq!(l.class_names.len(), 14);
        assert_eq!(count(EncoderKind::Pgcn), 5_421_600);
        assert_eq!(count(EncoderKind::Stgcn), 5_421_600 - 328_032 - 30 - 42_496);
        assert_eq!(count(EncoderKind::Agcn), 5_421_600 - 30);
        // CTR-GCN's encoder is counted from its reference (three CTRGC per block, the
        // four-branch temporal conv); 1.2 % above the printed 3.36 M.
        assert_eq!(count(EncoderKind::Ctrgcn), 3_398_732);
        // UQ-TFGCN, counted from the authors' spectral-normalised TFGCN: the paper's 20.13 M.
        let tf = Model::init(&Config::uq_tfgcn("bimacs", names(&l)), &dev).unwrap();
        assert_eq!(tf.num_params(), 20_129_698);
        // Within 2 % of the printed figures.
        for (e, paper) in [
            (EncoderKind::Stgcn, 5.05e6),
            (EncoderKind::Agcn, 5.42e6),
            (EncoderKind::Ctrgcn, 3.36e6),
        ] {
            let ours = count(e) as f64;
            assert!(
                (ours - paper).abs() / paper < 0.02,
                "{e:?}: {ours} vs {paper}"
            );
        }
    }

    /// Train-mode gradients of every encoder (under PGCN's decoder, and PGCN's under TEU)
    /// against central finite differences, in f64 at tiny width: one random entry of each
    /// tensor checked.
    #[test]
    fn train_gradients_match_finite_differences() {
        use candle_core::Var;
        use rand::{Rng, SeedableRng};
        let l = Layout::bimacs();
        let dev = Device::Cpu;
        let systems = [
            (EncoderKind::Stgcn, DecoderKind::Pgcn),
            (EncoderKind::Agcn, DecoderKind::Pgcn),
            (EncoderKind::Ctrgcn, DecoderKind::Pgcn),
            (EncoderKind::Pgcn, DecoderKind::Pgcn),
            (EncoderKind::Pgcn, DecoderKind::Teu),
            (EncoderKind::Tfgcn, DecoderKind::Tfgcn),
        ];
        for (enc, dec) in systems {
            let mut cfg = Config::with_tpp(enc, "bimacs", names(&l));
            cfg.decoder = dec;
            // TFGCN's eight temporal branches need widths of 8.
            cfg.encoder_widths = if enc == EncoderKind::Tfgcn {
                [8, 8, 8]
            } else {
                [4, 4, 8]
            };
            cfg.jpu_width = 4;
            cfg.teu_width = 4;
            let vm = VarMap::new();
            let net = Epgcn::new(&cfg, VarBuilder::from_varmap(&vm, DType::F64, &dev)).unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
            let mut vars: Vec<(String, Var)> = vm
                .data()
                .lock()
                .unwrap()
                .iter()
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect();
            vars.sort_by(|a, b| a.0.cmp(&b.0));
            // Random values, BN scales and variances near 1, so that no gradient is trivially
            // small (the graph convs' BN scales start at 1e-6).
            for (k, v) in &vars {
                let bn_scale =
                    k.ends_with("running_var") || (k.ends_with("weight") && v.dims().len() == 1);
                let vals: Vec<f64> = (0..v.elem_count())
                    .map(|_| {
                        let z: f64 = rng.random_range(-0.5..0.5);
                        if bn_scale {
                            1.0 + z
                        } else {
                            z
                        }
                    })
                    .collect();
                v.set(&Tensor::from_vec(vals, v.dims(), &dev).unwrap())
                    .unwrap();
            }
            let rand_t = |shape: &[usize], rng: &mut rand_chacha::ChaCha8Rng| {
                let n: usize = shape.iter().product();
                let v: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
                Tensor::from_vec(v, shape, &dev).unwrap()
            };
            // TFGCN's pyramid pooling normalises one value per sequence for its one-bin
            // branch: over two sequences the BN output is ±1 whatever the input, a step the
            // finite differences cannot cross. Six sequences keep it smooth.
            let nb = if enc == EncoderKind::Tfgcn { 6 } else { 2 };
            let x = rand_t(&[nb, 3, 8, 26], &mut rng);
            let r1 = rand_t(&[nb, cfg.num_classes(), 8], &mut rng);
            let r2 = rand_t(&[nb, cfg.feat_dim(), 8], &mut rng);
            let loss = |net: &Epgcn| -> Tensor {
                let o = net.forward_t(&x, Mode::Train).unwrap();
                ((&o.logits * &r1).unwrap().sum_all().unwrap()
                    + (&o.feat * &r2).unwrap().sum_all().unwrap())
                .unwrap()
            };
            // Spectrally normalised weights are scaled below their bound: above it, each
            // training pass moves the power-iteration vectors, and the finite differences
            // would see that drift. The gradient through σ is checked on its own
            // (`tfgcn::tests::spectral_norm_gradient_matches_finite_differences`).
            for (k, v) in &vars {
                let Some(stem) = k.strip_suffix(".weight") else {
                    continue;
                };
                if vars
                    .iter()
                    .any(|(n, _)| n == &format!("{stem}.{}", tfgcn::SN_U))
                {
                    v.set(&(v.as_tensor() * 0.5).unwrap()).unwrap();
                }
            }
            let grads = loss(&net).backward().unwrap();
            let mut checked = 0;
            // Every tensor of the first block (no residual) and of block 4 (stride 2, a
            // residual conv), and every third of the rest: the cost is two passes each.
            let picked = vars
                .iter()
                .filter(|(k, _)| !is_buffer(k))
                .enumerate()
                .filter(|(i, (k, _))| {
                    k.starts_with("encoder.blocks.0.")
                        || k.starts_with("encoder.blocks.4.")
                        || i % 3 == 0
                })
                .map(|(_, kv)| kv);
            for (k, v) in picked {
                let g: Vec<f64> = grads
                    .get(v.as_tensor())
                    .unwrap_or_else(|| panic!("{enc:?}/{dec:?}: no gradient for {k}"))
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap();
                let base: Vec<f64> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
                {
                    let i = rng.random_range(0..base.len());
                    // TFGCN has some 10⁵ ReLUs and max pools at this width: a step of 1e-6
                    // carries a few of them across their kink, a step of 1e-7 rarely one.
                    let eps = if enc == EncoderKind::Tfgcn {
                        1e-7
                    } else {
                        1e-6
                    };
                    let at = |d: f64| -> f64 {
                        let mut p = base.clone();
                        p[i] += d;
                        v.set(&Tensor::from_vec(p, v.dims(), &dev).unwrap())
                            .unwrap();
                        loss(&net).to_scalar::<f64>().unwrap()
                    };
                    let fd = (at(eps) - at(-eps)) / (2.0 * eps);
                    v.set(&Tensor::from_vec(base.clone(), v.dims(), &dev).unwrap())
                        .unwrap();
                    let err = (fd - g[i]).abs() / g[i].abs().max(1.0);
                    // TFGCN's loss is some 10⁴ at these random weights: rounding and the odd kink
                    // leave ~1e-5 of noise; a wrong gradient misses by far more.
                    let tol = if enc == EncoderKind::Tfgcn {
                        1e-4
                    } else {
                        1e-5
                    };
                    assert!(
                        err < tol,
                        "{enc:?}/{dec:?}: d loss / d {k}[{i}]: autograd {} vs finite difference {fd}",
                        g[i]
                    );
                    checked += 1;
                }
            }
            assert!(
                checked > 20,
                "{enc:?}/{dec:?}: only {checked} entries checked"
            );
        }
    }

    #[test]
    fn odd_lengths_are_padded_and_cropped() {
        let l = Layout::h2o();
        let mut cfg = Config::epgcn("h2o", names(&l));
        cfg.encoder_widths = [8, 8, 16];
        cfg.teu_width = 8;
        let m = Model::init(&cfg, &Device::Cpu).unwrap();
        let x = Tensor::randn(0f32, 1.0, (1, 3, 13, 50), &Device::Cpu).unwrap();
        let out = m.net.forward_t(&x, Mode::Eval).unwrap();
        assert_eq!(out.logits.dims(), &[1, 37, 13]);
        assert_eq!(out.feat.dims(), &[1, 16, 13]);
        assert_eq!(out.feat_head.dims(), &[1, 4, 13]);
        let bad = Tensor::zeros((1, 3, 8, 26), DType::F32, &Device::Cpu).unwrap();
        assert!(m.net.forward_t(&bad, Mode::Eval).is_err());
    }
}
