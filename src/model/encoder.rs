//! The encoders: input BatchNorm, then ten graph-conv + temporal-conv blocks with taps G4, G7
//! and G10. The graph conv is PGCN's attention conv, 2s-AGCN's (the same with a softmax in
//! place of the scaled sigmoid) or ST-GCN's (fixed partition times a learned edge importance);
//! see [`EncoderKind`].

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::names;
use super::nn::{BatchNorm, ConvInit, Mode, TimeConv};
use super::EncoderKind;

/// How the data-dependent attention `θᵀφ / (C'·T)` becomes adjacency.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttentionNorm {
    /// `sigmoid(s_k · att)` with a learned scale per subset (PGCN).
    ScaledSigmoid,
    /// `softmax(att)` over the source node, so each target's column sums to one (2s-AGCN's
    /// `Softmax(-2)`).
    Softmax,
}

/// Adaptive graph convolution with `K = 3` partition subsets (the authors' `unit_gcn`).
#[derive(Debug, Clone)]
pub struct AdaptiveGraphConv {
    norm: AttentionNorm,
    /// Fixed partition `[K, V, V]`.
    a: Tensor,
    /// Learned additive adjacency `[K, V, V]` (`PA`).
    pa: Tensor,
    theta: TimeConv,
    phi: TimeConv,
    /// Per-subset attention scale `[K]` (PGCN only).
    s: Option<Tensor>,
    /// `[Cout, K·Cin, 1, 1]`, one 1×1 conv over the stacked subsets.
    w: Tensor,
    /// `[K, Cout]`; summed into one bias because aggregation precedes the conv.
    b: Tensor,
    bn: BatchNorm,
    down: Option<(TimeConv, BatchNorm)>,
    c_in: usize,
    c_out: usize,
    ce: usize,
}

impl AdaptiveGraphConv {
    /// `a` is the layout's partition `[3, V, V]`.
    pub fn new(
        c_in: usize,
        c_out: usize,
        a: &Tensor,
        norm: AttentionNorm,
        vb: VarBuilder,
    ) -> Result<Self> {
        let (k, v, _) = a.dims3()?;
        let ce = c_out / 4;
        let pa = vb.get_with_hints((k, v, v), names::PA, Init::Const(1e-6))?;
        let theta = TimeConv::new(
            c_in,
            k * ce,
            1,
            1,
            true,
            ConvInit::KaimingFanOut,
            vb.pp(names::THETA),
        )?;
        let phi = TimeConv::new(
            c_in,
            k * ce,
            1,
            1,
            true,
            ConvInit::KaimingFanOut,
            vb.pp(names::PHI),
        )?;
        let s = match norm {
            AttentionNorm::ScaledSigmoid => {
                Some(vb.get_with_hints(k, names::ATT_SCALE, Init::Const(1.0))?)
            }
            AttentionNorm::Softmax => None,
        };
        let wstd = (2.0 / (c_out * c_in * k) as f64).sqrt();
        let w = vb.get_with_hints(
            (c_out, k * c_in, 1, 1),
            names::GCN_WEIGHT,
            Init::Randn {
                mean: 0.0,
                stdev: wstd,
            },
        )?;
        let b = vb.get_with_hints((k, c_out), names::GCN_BIAS, Init::Const(0.0))?;
        let bn = BatchNorm::new(c_out, 1e-6, vb.pp(names::BN))?;
        let down = down_path(c_in, c_out, &vb)?;
        Ok(Self {
            norm,
            a: a.clone(),
            pa,
            theta,
            phi,
            s,
            w,
            b,
            bn,
            down,
            c_in,
            c_out,
            ce,
        })
    }

    /// `[N, Cin, T, V] → [N, Cout, T, V]`.
    pub fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let (n, _, t, v) = x.dims4()?;
        let k = self.a.dim(0)?;
        let ce = self.ce;
        // att_k = θ_kᵀ φ_k contracting channels and time: a matmul with a transposed view of
        // θ_k as [C'·T, V], so that θ is never permuted into a copy.
        let th = self.theta.forward(x)?;
        let ph = self.phi.forward(x)?;
        let scale = 1.0 / (ce * t) as f64;
        let att = if super::ops::available(x) {
            super::ops::graph_attention(&th, &ph, k, scale)?
        } else {
            let th = th.reshape((n, k, ce * t, v))?;
            let ph = ph.reshape((n, k, ce * t, v))?;
            (th.transpose(2, 3)?.matmul(&ph)? * scale)?
        };
        let att = match (&self.s, self.norm) {
            (Some(s), _) => super::nn::sigmoid(&att.broadcast_mul(&s.reshape((1, k, 1, 1))?)?)?,
            (None, _) => candle_nn::ops::softmax(&att, 2)?,
        };
        let adj = att.broadcast_add(&(&self.a + &self.pa)?.unsqueeze(0)?)?; // [N, K, V, V]
        let w = self.w.reshape((self.c_out, k * self.c_in))?;
        let bias = self.b.sum(0)?;
        let y = graph_conv(x, &adj, &w, &bias)?;
        let res = match &self.down {
            Some((conv, bn)) => bn.forward_t(&conv.forward(x)?, mode)?,
            None => x.clone(),
        };
        self.bn.forward_act(&y, Some(&res), true, mode)
    }
}

/// ST-GCN's graph convolution (`ConvTemporalGraphical` with the model's edge importance),
/// followed by the BatchNorm and ReLU that open ST-GCN's `tcn`:
/// `relu(BN(Σ_k (W_k x + b_k)(A_k ⊙ M_k)))`.
///
/// The 1×1 conv commutes with the aggregation, so it runs as one graph conv over the stacked
/// subsets (the same GEMM op as the other encoders); its bias does not commute, because
/// ST-GCN adds it before the aggregation: it reaches node `w` as `Σ_k b_k Σ_u (A_k ⊙ M_k)[u, w]`.
#[derive(Debug, Clone)]
pub struct StGraphConv {
    /// Fixed partition `[K, V, V]`.
    a: Tensor,
    /// Learned edge importance `[K, V, V]`, initialised to ones.
    m: Tensor,
    /// `[K·Cout, Cin, 1, 1]`, subset-major output channels.
    w: Tensor,
    /// `[K·Cout]`.
    b: Tensor,
    bn: BatchNorm,
    c_in: usize,
    c_out: usize,
}

impl StGraphConv {
    /// `a` is the layout's partition `[3, V, V]`.
    pub fn new(c_in: usize, c_out: usize, a: &Tensor, vb: VarBuilder) -> Result<Self> {
        let (k, v, _) = a.dims3()?;
        let m = vb.get_with_hints((k, v, v), names::EDGE_IMPORTANCE, Init::Const(1.0))?;
        // PyTorch's default conv initialisation, as ST-GCN leaves it.
        let bound = 1.0 / (c_in as f64).sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let cv = vb.pp(names::CONV);
        let w = cv.get_with_hints((k * c_out, c_in, 1, 1), names::WEIGHT, init)?;
        let b = cv.get_with_hints(k * c_out, names::BIAS, init)?;
        let bn = BatchNorm::new(c_out, 1.0, vb.pp(names::BN))?;
        Ok(Self {
            a: a.clone(),
            m,
            w,
            b,
            bn,
            c_in,
            c_out,
        })
    }

    /// `[N, Cin, T, V] → [N, Cout, T, V]`.
    pub fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let (n, _, _, v) = x.dims4()?;
        let k = self.a.dim(0)?;
        // [K, V, V]; W'[o, k·Cin + c] = W[k·Cout + o, c] is the subset-stacked weight.
        let adj = (&self.a * &self.m)?;
        let w = self
            .w
            .reshape((k, self.c_out, self.c_in))?
            .transpose(0, 1)?
            .reshape((self.c_out, k * self.c_in))?;
        let zero = Tensor::zeros(self.c_out, x.dtype(), x.device())?;
        let adjn = adj.unsqueeze(0)?.broadcast_as((n, k, v, v))?;
        let y = graph_conv(x, &adjn, &w, &zero)?;
        // Σ_k b_k[o] · colsum(A_k ⊙ M_k)[w], as a [Cout, V] map.
        let colsum = adj.sum(1)?; // [K, V]
        let bias = self
            .b
            .reshape((k, self.c_out))?
            .t()?
            .matmul(&colsum)?
            .reshape((1, self.c_out, 1, v))?;
        let y = y.broadcast_add(&bias)?;
        self.bn.forward_act(&y, None, true, mode)
    }
}

/// `y[o, t, w] = b[o] + Σ_k Σ_c W[o, k·Cin + c] Σ_u x[c, t, u] adj_k[u, w]` for
/// `adj [N, K, V, V]`: the GEMM op where it applies, else the same in candle ops (f64 tests).
fn graph_conv(x: &Tensor, adj: &Tensor, w: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if super::ops::available(x) {
        return super::ops::graph_conv(x, adj, w, bias);
    }
    let (n, c, t, v) = x.dims4()?;
    let k = adj.dim(1)?;
    let c_out = w.dim(0)?;
    let adj2 = adj.permute((0, 2, 1, 3))?.reshape((n, v, k * v))?;
    let xa = x.reshape((n, c * t, v))?.matmul(&adj2)?; // [N, C·T, K·V]
    let xa = xa
        .reshape((n, c, t, k, v))?
        .permute((0, 3, 1, 2, 4))?
        .reshape((n, k * c, t * v))?;
    w.broadcast_matmul(&xa)?
        .reshape((n, c_out, t, v))?
        .broadcast_add(&bias.reshape((1, c_out, 1, 1))?)
}

/// A block's graph convolution.
#[derive(Debug, Clone)]
enum GraphConv {
    Adaptive(Box<AdaptiveGraphConv>),
    St(StGraphConv),
}

impl GraphConv {
    fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        match self {
            GraphConv::Adaptive(g) => g.forward_t(x, mode),
            GraphConv::St(g) => g.forward_t(x, mode),
        }
    }
}

/// A conv + BN over time (the authors' `unit_tcn`), names `conv` and `bn`.
#[derive(Debug, Clone)]
pub struct TemporalConv {
    conv: TimeConv,
    bn: BatchNorm,
}

impl TemporalConv {
    /// A `k × 1` conv with the given time stride.
    pub fn new(c_in: usize, c_out: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let conv = TimeConv::new(
            c_in,
            c_out,
            k,
            stride,
            true,
            ConvInit::KaimingFanOut,
            vb.pp(names::CONV),
        )?;
        let bn = BatchNorm::new(c_out, 1.0, vb.pp(names::BN))?;
        Ok(Self { conv, bn })
    }

    /// Forward in the given mode.
    pub fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        self.bn.forward_t(&self.conv.forward(x)?, mode)
    }

    /// `act(BN(conv(x)) + residual)`, fused where the BatchNorm can be.
    pub fn forward_act(
        &self,
        x: &Tensor,
        residual: Option<&Tensor>,
        relu: bool,
        mode: Mode,
    ) -> Result<Tensor> {
        self.bn
            .forward_act(&self.conv.forward(x)?, residual, relu, mode)
    }
}

/// How a block's input reaches its output.
#[derive(Debug, Clone)]
enum Residual {
    None,
    Identity,
    Conv(TemporalConv),
}

impl Residual {
    /// None for the first block (`residual = false`), the identity where shape and stride
    /// stay, else a strided 1×1 `unit_tcn` named `res`.
    fn new(
        c_in: usize,
        c_out: usize,
        stride: usize,
        residual: bool,
        vb: &VarBuilder,
    ) -> Result<Self> {
        Ok(if !residual {
            Residual::None
        } else if c_in == c_out && stride == 1 {
            Residual::Identity
        } else {
            Residual::Conv(TemporalConv::new(
                c_in,
                c_out,
                1,
                stride,
                vb.pp(names::RES),
            )?)
        })
    }
}

/// A graph conv's down path where the width changes: a 1×1 conv and its BatchNorm.
fn down_path(c_in: usize, c_out: usize, vb: &VarBuilder) -> Result<Option<(TimeConv, BatchNorm)>> {
    if c_in == c_out {
        return Ok(None);
    }
    let conv = TimeConv::new(
        c_in,
        c_out,
        1,
        1,
        true,
        ConvInit::KaimingFanOut,
        vb.pp(names::DOWN_CONV),
    )?;
    Ok(Some((
        conv,
        BatchNorm::new(c_out, 1.0, vb.pp(names::DOWN_BN))?,
    )))
}

/// One encoder block: graph conv, temporal conv, residual, ReLU.
#[derive(Debug, Clone)]
pub struct GcnBlock {
    gcn: GraphConv,
    tcn: TemporalConv,
    res: Residual,
}

impl GcnBlock {
    /// `residual = false` only for the first block.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        kind: EncoderKind,
        c_in: usize,
        c_out: usize,
        a: &Tensor,
        stride: usize,
        residual: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let vg = vb.pp(names::GCN);
        let gcn = match kind {
            EncoderKind::Pgcn => GraphConv::Adaptive(Box::new(AdaptiveGraphConv::new(
                c_in,
                c_out,
                a,
                AttentionNorm::ScaledSigmoid,
                vg,
            )?)),
            EncoderKind::Agcn => GraphConv::Adaptive(Box::new(AdaptiveGraphConv::new(
                c_in,
                c_out,
                a,
                AttentionNorm::Softmax,
                vg,
            )?)),
            EncoderKind::Stgcn => GraphConv::St(StGraphConv::new(c_in, c_out, a, vg)?),
            EncoderKind::Ctrgcn => candle_core::bail!("CTR-GCN's blocks are CtrBlocks"),
            EncoderKind::Tfgcn => candle_core::bail!("TFGCN's blocks are TfBlocks"),
        };
        let tcn = TemporalConv::new(c_out, c_out, 9, stride, vb.pp(names::TCN))?;
        let res = Residual::new(c_in, c_out, stride, residual, &vb)?;
        Ok(Self { gcn, tcn, res })
    }

    /// Forward in the given mode.
    pub fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let g = self.gcn.forward_t(x, mode)?;
        let res = match &self.res {
            Residual::None => None,
            Residual::Identity => Some(x.clone()),
            Residual::Conv(r) => Some(r.forward_t(x, mode)?),
        };
        self.tcn.forward_act(&g, res.as_ref(), true, mode)
    }
}

/// One conv + BN of CTR-GCN (`nn.Sequential(conv, bn)` inside its modules).
#[derive(Debug, Clone)]
struct ConvBnT {
    conv: TimeConv,
    bn: BatchNorm,
}

impl ConvBnT {
    fn new(conv: TimeConv, c: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            conv,
            bn: BatchNorm::new(c, 1.0, vb)?,
        })
    }

    fn forward_act(&self, x: &Tensor, relu: bool, mode: Mode) -> Result<Tensor> {
        self.bn
            .forward_act(&self.conv.forward(x)?, None, relu, mode)
    }
}

/// CTR-GCN's channel-wise topology refinement for one subset (`CTRGC`): a shared topology
/// `PA_k` refined per channel by `α · conv4(tanh(x̄1_u − x̄2_v))`, where `x̄1`, `x̄2` are 1×1
/// embeddings averaged over time, and applied channel by channel to `conv3(x)`.
#[derive(Debug, Clone)]
pub(super) struct Ctrgc {
    conv1: TimeConv,
    conv2: TimeConv,
    conv3: TimeConv,
    conv4: TimeConv,
}

impl Ctrgc {
    pub(super) fn new(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Self> {
        // CTR-GCN's widths: 8 relation channels on the raw input, Cin / 8 elsewhere.
        let rel = if c_in <= 9 { 8 } else { c_in / 8 };
        let conv = |ci, co, name: &str| {
            TimeConv::new(ci, co, 1, 1, true, ConvInit::KaimingFanOut, vb.pp(name))
        };
        Ok(Self {
            conv1: conv(c_in, rel, "conv1")?,
            conv2: conv(c_in, rel, "conv2")?,
            conv3: conv(c_in, c_out, "conv3")?,
            conv4: conv(rel, c_out, "conv4")?,
        })
    }

    /// `x [N, Cin, T, V]`, `a` the subset's shared topology `[V, V]` indexed (target,
    /// source) as in CTR-GCN → `[N, Cout, T, V]`.
    pub(super) fn forward(&self, x: &Tensor, a: &Tensor, alpha: &Tensor) -> Result<Tensor> {
        let x1 = self.conv1.forward(x)?.mean(2)?; // [N, R, V]
        let x2 = self.conv2.forward(x)?.mean(2)?;
        let x3 = self.conv3.forward(x)?; // [N, Cout, T, V]
        let v = x1.dim(2)?;
        let rel = x1.unsqueeze(3)?.broadcast_sub(&x2.unsqueeze(2)?)?.tanh()?; // [N, R, V(target), V(source)]
        let topo = self
            .conv4
            .forward(&rel)?
            .broadcast_mul(alpha)?
            .broadcast_add(&a.reshape((1, 1, v, v))?)?; // [N, Cout, V, V]
                                                        // y[n, c, t, u] = Σ_v topo[n, c, u, v] x3[n, c, t, v]
        x3.contiguous()?
            .matmul(&topo.transpose(2, 3)?.contiguous()?)
    }
}

/// CTR-GCN's graph conv (`unit_gcn`): the sum of one [`Ctrgc`] per subset, BN (scale starting
/// at 1e-6), the down path and a ReLU.
#[derive(Debug, Clone)]
struct CtrGraphConv {
    convs: Vec<Ctrgc>,
    /// Learned shared topology `[K, V, V]`, (target, source), initialised to the partition.
    pa: Tensor,
    /// Refinement weight `[1]`, initialised to 0.
    alpha: Tensor,
    bn: BatchNorm,
    down: Option<(TimeConv, BatchNorm)>,
}

impl CtrGraphConv {
    /// `a` is the layout's partition `[3, V, V]`. CTR-GCN's `PA` starts as the partition,
    /// indexed (target, source): [`Model::init_seeded`](super::Model::init_seeded) sets it
    /// from [`ctr_topology`], as no candle initialiser expresses a given tensor.
    fn new(c_in: usize, c_out: usize, a: &Tensor, vb: VarBuilder) -> Result<Self> {
        let (k, v, _) = a.dims3()?;
        let pa = vb.get_with_hints((k, v, v), names::PA, Init::Const(0.0))?;
        let convs = (0..k)
            .map(|i| Ctrgc::new(c_in, c_out, vb.pp(format!("convs.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        let alpha = vb.get_with_hints(1, names::CTR_ALPHA, Init::Const(0.0))?;
        let bn = BatchNorm::new(c_out, 1e-6, vb.pp(names::BN))?;
        let down = down_path(c_in, c_out, &vb)?;
        Ok(Self {
            convs,
            pa,
            alpha,
            bn,
            down,
        })
    }

    fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let y = ctrgc_sum(&self.convs, x, &self.pa, |_| Ok(self.alpha.clone()))?;
        let res = match &self.down {
            Some((conv, bn)) => bn.forward_t(&conv.forward(x)?, mode)?,
            None => x.clone(),
        };
        self.bn.forward_act(&y, Some(&res), true, mode)
    }
}

/// The sum over subsets of one [`Ctrgc`] each, on the learned topology `pa[k]`, with the refinement weight
/// `alpha(k)` (shared in CTR-GCN, one per subset in TFGCN).
pub(super) fn ctrgc_sum(
    convs: &[Ctrgc],
    x: &Tensor,
    pa: &Tensor,
    alpha: impl Fn(usize) -> Result<Tensor>,
) -> Result<Tensor> {
    super::nn::sum_terms(
        convs
            .iter()
            .enumerate()
            .map(|(i, c)| c.forward(x, &pa.get(i)?, &alpha(i)?)),
        "graph conv without subsets",
    )
}

/// CTR-GCN's multi-scale temporal conv (`MultiScale_TemporalConv`, kernel 5, dilations 1 and
/// 2, no inner residual): four branches of `Cout / 4` channels, each opened by a 1×1 conv +
/// BN (+ ReLU): two dilated 5×1 convs + BN, a 3×1 max pool + BN, and the 1×1 conv alone
/// (strided), concatenated.
#[derive(Debug, Clone)]
struct MultiScaleTcn {
    /// The dilated branches: (1×1 conv + BN, 5×1 conv + BN).
    dilated: Vec<(ConvBnT, ConvBnT)>,
    pool: (ConvBnT, BatchNorm),
    point: ConvBnT,
    stride: usize,
}

impl MultiScaleTcn {
    fn new(c: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let bc = c / 4;
        let open = |vb: VarBuilder, stride| {
            ConvBnT::new(
                TimeConv::new(c, bc, 1, stride, true, ConvInit::KaimingFanOut, vb.pp("0"))?,
                bc,
                vb.pp("1"),
            )
        };
        let dilated = [1usize, 2]
            .iter()
            .enumerate()
            .map(|(b, &d)| {
                let vb = vb.pp(format!("branches.{b}"));
                let tc = vb.pp("3");
                let conv = TimeConv::dilated(
                    bc,
                    bc,
                    5,
                    stride,
                    d,
                    ConvInit::KaimingFanOut,
                    tc.pp(names::CONV),
                )?;
                Ok((
                    open(vb.clone(), 1)?,
                    ConvBnT::new(conv, bc, tc.pp(names::BN))?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        let vp = vb.pp("branches.2");
        let pool = (open(vp.clone(), 1)?, BatchNorm::new(bc, 1.0, vp.pp("4"))?);
        let point = open(vb.pp("branches.3"), stride)?;
        Ok(Self {
            dilated,
            pool,
            point,
            stride,
        })
    }

    fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let mut outs = Vec::with_capacity(4);
        for (open, conv) in &self.dilated {
            let h = open.forward_act(x, true, mode)?;
            outs.push(conv.forward_act(&h, false, mode)?);
        }
        let h = self.pool.0.forward_act(x, true, mode)?;
        outs.push(self.pool.1.forward_t(&max_pool3(&h, self.stride)?, mode)?);
        outs.push(self.point.forward_act(x, false, mode)?);
        Tensor::cat(&outs, 1)
    }
}

/// `MaxPool2d((3, 1), (stride, 1), padding (1, 0))` over time, for inputs `≥ 0` (it follows a
/// ReLU), where zero padding equals PyTorch's `−∞` padding. Written as elementwise maxima of
/// shifted views because candle's max-pool has no backward for a kernel wider than its stride.
pub(super) fn max_pool3(x: &Tensor, stride: usize) -> Result<Tensor> {
    let (n, c, t, v) = x.dims4()?;
    let xp = x.pad_with_zeros(2, 1, 1)?;
    let m = xp
        .narrow(2, 0, t)?
        .maximum(&xp.narrow(2, 1, t)?)?
        .maximum(&xp.narrow(2, 2, t)?)?;
    if stride == 1 {
        return Ok(m);
    }
    let t_out = t.div_ceil(stride);
    m.pad_with_zeros(2, 0, t_out * stride - t)?
        .reshape((n, c, t_out, stride, v))?
        .narrow(3, 0, 1)?
        .reshape((n, c, t_out, v))
}

/// CTR-GCN's initial shared topology: the layout's partition `[K, V, V]` (source, target)
/// transposed to CTR-GCN's (target, source).
pub fn ctr_topology(a: &Tensor) -> Result<Tensor> {
    a.transpose(1, 2)?.contiguous()
}

/// One CTR-GCN block (`TCN_GCN_unit`): `relu(tcn(gcn(x)) + residual(x))`.
#[derive(Debug, Clone)]
pub struct CtrBlock {
    gcn: CtrGraphConv,
    tcn: MultiScaleTcn,
    res: Residual,
}

impl CtrBlock {
    /// `residual = false` only for the first block.
    pub fn new(
        c_in: usize,
        c_out: usize,
        a: &Tensor,
        stride: usize,
        residual: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let gcn = CtrGraphConv::new(c_in, c_out, a, vb.pp(names::GCN))?;
        let tcn = MultiScaleTcn::new(c_out, stride, vb.pp(names::TCN))?;
        let res = Residual::new(c_in, c_out, stride, residual, &vb)?;
        Ok(Self { gcn, tcn, res })
    }

    /// Forward in the given mode.
    pub fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let g = self.gcn.forward_t(x, mode)?;
        let y = self.tcn.forward_t(&g, mode)?;
        let y = match &self.res {
            Residual::None => y,
            Residual::Identity => (y + x)?,
            Residual::Conv(r) => (y + r.forward_t(x, mode)?)?,
        };
        y.relu()
    }
}

/// An encoder block of any of the encoders.
#[derive(Debug, Clone)]
enum EncoderBlock {
    Gcn(Box<GcnBlock>),
    Ctr(Box<CtrBlock>),
    Tf(Box<super::tfgcn::TfBlock>),
}

impl EncoderBlock {
    fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        match self {
            EncoderBlock::Gcn(b) => b.forward_t(x, mode),
            EncoderBlock::Ctr(b) => b.forward_t(x, mode),
            EncoderBlock::Tf(b) => b.forward_t(x, mode),
        }
    }
}

/// Encoder outputs after blocks 4, 7 and 10.
#[derive(Debug, Clone)]
pub struct Taps {
    pub g4: Tensor,
    pub g7: Tensor,
    pub g10: Tensor,
}

/// Input BatchNorm plus the ten blocks.
#[derive(Debug, Clone)]
pub struct Encoder {
    data_bn: BatchNorm,
    blocks: Vec<EncoderBlock>,
}

/// `(c_in, c_out, stride)` of the ten blocks for stage widths `w`.
pub fn block_spec(in_channels: usize, w: [usize; 3]) -> Vec<(usize, usize, usize)> {
    vec![
        (in_channels, w[0], 1),
        (w[0], w[0], 1),
        (w[0], w[0], 1),
        (w[0], w[0], 1),
        (w[0], w[1], 2),
        (w[1], w[1], 1),
        (w[1], w[1], 1),
        (w[1], w[2], 2),
        (w[2], w[2], 1),
        (w[2], w[2], 1),
    ]
}

impl Encoder {
    /// `a` is the partition `[3, V, V]`; `widths` the three stage widths (64, 128, 256 at full size).
    pub fn new(
        kind: EncoderKind,
        in_channels: usize,
        widths: [usize; 3],
        a: &Tensor,
        vb: VarBuilder,
    ) -> Result<Self> {
        let v = a.dim(1)?;
        let data_bn =
            BatchNorm::new(in_channels * v, 1.0, vb.pp(names::DATA_BN))?.pinning_untrained();
        let blocks = block_spec(in_channels, widths)
            .into_iter()
            .enumerate()
            .map(|(i, (ci, co, s))| {
                let vb = vb.pp(names::block(i));
                Ok(match kind {
                    EncoderKind::Ctrgcn => {
                        EncoderBlock::Ctr(Box::new(CtrBlock::new(ci, co, a, s, i != 0, vb)?))
                    }
                    EncoderKind::Tfgcn => EncoderBlock::Tf(Box::new(super::tfgcn::TfBlock::new(
                        ci,
                        co,
                        a,
                        s,
                        i != 0,
                        vb,
                    )?)),
                    _ => {
                        EncoderBlock::Gcn(Box::new(GcnBlock::new(kind, ci, co, a, s, i != 0, vb)?))
                    }
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { data_bn, blocks })
    }

    /// `[N, C, T, V]` → taps.
    pub fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Taps> {
        let (n, c, t, v) = x.dims4()?;
        // The input BN runs over V·C channels with index v·C + c.
        let xb = x.permute((0, 3, 1, 2))?.reshape((n, v * c, t))?;
        let xb = self.data_bn.forward_t(&xb, mode)?;
        let mut x = xb
            .reshape((n, v, c, t))?
            .permute((0, 2, 3, 1))?
            .contiguous()?;
        let mut taps = Vec::with_capacity(3);
        for (i, blk) in self.blocks.iter().enumerate() {
            x = blk.forward_t(&x, mode)?;
            if matches!(i, 3 | 6 | 9) {
                taps.push(x.clone());
            }
        }
        let g10 = taps.pop();
        let g7 = taps.pop();
        let g4 = taps.pop();
        match (g4, g7, g10) {
            (Some(g4), Some(g7), Some(g10)) => Ok(Taps { g4, g7, g10 }),
            _ => candle_core::bail!("encoder produced fewer than three taps"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    /// Sets variable `name`.
    fn set(vm: &VarMap, name: &str, values: &[f64]) {
        let data = vm.data().lock().unwrap();
        let var = data
            .get(name)
            .unwrap_or_else(|| panic!("{name}: {:?}", data.keys().collect::<Vec<_>>()));
        let t = Tensor::from_vec(values.to_vec(), var.dims(), &Device::Cpu).unwrap();
        var.set(&t).unwrap();
    }

    fn eval_bn_gain() -> f64 {
        1.0 / (1.0 + super::super::nn::BN_EPS).sqrt()
    }

    /// ST-GCN's conv runs before the aggregation, so each subset's bias reaches a node
    /// through that subset's column sum: worked by hand on two nodes.
    #[test]
    fn st_graph_conv_by_hand() {
        let dev = Device::Cpu;
        // A_0 = I, A_1 has the edge 0 → 1, A_2 is empty.
        let a = Tensor::from_vec(
            vec![1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            (3, 2, 2),
            &dev,
        )
        .unwrap();
        let vm = VarMap::new();
        let g = StGraphConv::new(1, 1, &a, VarBuilder::from_varmap(&vm, DType::F64, &dev)).unwrap();
        set(
            &vm,
            "edge_importance",
            &[1., 1., 1., 1., 1., 2., 1., 1., 1., 1., 1., 1.],
        );
        set(&vm, "conv.weight", &[1.0, 3.0, 5.0]);
        set(&vm, "conv.bias", &[0.5, 1.0, 2.0]);
        // x = [1, 2] at one frame: z_0 = [1.5, 2.5], z_1 = [4, 7]; y = z_0 + 2·z_1[0] e_1.
        let x = Tensor::from_vec(vec![1.0f64, 2.0], (1, 1, 1, 2), &dev).unwrap();
        let y: Vec<f64> = g
            .forward_t(&x, Mode::Eval)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let k = eval_bn_gain();
        assert!((y[0] - 1.5 * k).abs() < 1e-12, "{y:?}");
        assert!((y[1] - 10.5 * k).abs() < 1e-12, "{y:?}");
    }

    /// With θ = φ = 0 the attention is the constant 0: 2s-AGCN's softmax spreads it as 1/V
    /// over each column, PGCN's sigmoid gives 1/2. Three nodes tell them apart.
    #[test]
    fn agcn_softmax_and_pgcn_sigmoid_by_hand() {
        let dev = Device::Cpu;
        let v = 3;
        let mut av = vec![0.0; 3 * v * v];
        for i in 0..v {
            av[i * v + i] = 1.0; // A_0 = I
        }
        let a = Tensor::from_vec(av, (3, v, v), &dev).unwrap();
        for (norm, c) in [
            (AttentionNorm::Softmax, 1.0 / 3.0),
            (AttentionNorm::ScaledSigmoid, 0.5),
        ] {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F64, &dev);
            // Cout = 4 (the embeddings have Cout / 4 channels), so a down path exists.
            let g = AdaptiveGraphConv::new(1, 4, &a, norm, vb).unwrap();
            assert_eq!(
                vm.data().lock().unwrap().contains_key("s"),
                norm == AttentionNorm::ScaledSigmoid
            );
            for name in [
                "theta.weight",
                "theta.bias",
                "phi.weight",
                "phi.bias",
                "PA",
                "b",
                "down.0.weight",
                "down.0.bias",
            ] {
                let n = vm.data().lock().unwrap()[name].elem_count();
                set(&vm, name, &vec![0.0; n]);
            }
            // One weight per subset (1, 10, 100) for every output channel, the BN at identity
            // and the down path at zero.
            set(&vm, "w", &[1.0, 10.0, 100.0].repeat(4));
            set(&vm, "bn.weight", &[1.0; 4]);
            // Σ_u x_u adj_k[u, w] = (A_k x)_w + c·Σx, so y_w = x_w + (1 + 10 + 100)·6c.
            let x = Tensor::from_vec(vec![1.0f64, 2.0, 3.0], (1, 1, 1, 3), &dev).unwrap();
            let y: Vec<f64> = g
                .forward_t(&x, Mode::Eval)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            assert_eq!(y.len(), 4 * 3);
            for (i, got) in y.iter().enumerate() {
                let w = i % 3;
                let xw = (w + 1) as f64;
                let want = eval_bn_gain() * (xw + 666.0 * c);
                assert!(
                    (got - want).abs() < 1e-9,
                    "{norm:?} node {w}: {got} vs {want}"
                );
            }
        }
    }
}
