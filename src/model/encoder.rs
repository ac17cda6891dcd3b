//! The PGCN encoder: input BatchNorm, then ten adaptive-graph-conv + temporal-conv blocks with
//! taps G4, G7 and G10.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::names;
use super::nn::{BatchNorm, ConvInit, Mode, TimeConv};

/// Adaptive graph convolution with `K = 3` partition subsets (the authors' `unit_gcn`).
#[derive(Debug, Clone)]
pub struct AdaptiveGraphConv {
    /// Fixed partition `[K, V, V]`.
    a: Tensor,
    /// Learned additive adjacency `[K, V, V]` (`PA`).
    pa: Tensor,
    theta: TimeConv,
    phi: TimeConv,
    /// Per-subset attention scale `[K]`.
    s: Tensor,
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
    pub fn new(c_in: usize, c_out: usize, a: &Tensor, vb: VarBuilder) -> Result<Self> {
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
        let s = vb.get_with_hints(k, names::ATT_SCALE, Init::Const(1.0))?;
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
        let down = if c_in != c_out {
            let conv = TimeConv::new(
                c_in,
                c_out,
                1,
                1,
                true,
                ConvInit::KaimingFanOut,
                vb.pp(names::DOWN_CONV),
            )?;
            Some((conv, BatchNorm::new(c_out, 1.0, vb.pp(names::DOWN_BN))?))
        } else {
            None
        };
        Ok(Self {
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
        let (n, c, t, v) = x.dims4()?;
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
        let att = super::nn::sigmoid(&att.broadcast_mul(&self.s.reshape((1, k, 1, 1))?)?)?;
        let adj = att.broadcast_add(&(&self.a + &self.pa)?.unsqueeze(0)?)?; // [N, K, V, V]
        let w = self.w.reshape((self.c_out, k * self.c_in))?;
        let bias = self.b.sum(0)?;
        let y = if super::ops::available(x) {
            super::ops::graph_conv(x, &adj, &w, &bias)?
        } else {
            let adj2 = adj.permute((0, 2, 1, 3))?.reshape((n, v, k * v))?;
            let xa = x.reshape((n, c * t, v))?.matmul(&adj2)?; // [N, C·T, K·V]
            let xa = xa
                .reshape((n, c, t, k, v))?
                .permute((0, 3, 1, 2, 4))?
                .reshape((n, k * c, t * v))?;
            w.broadcast_matmul(&xa)?
                .reshape((n, self.c_out, t, v))?
                .broadcast_add(&bias.reshape((1, self.c_out, 1, 1))?)?
        };
        let res = match &self.down {
            Some((conv, bn)) => bn.forward_t(&conv.forward(x)?, mode)?,
            None => x.clone(),
        };
        self.bn.forward_act(&y, Some(&res), true, mode)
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

/// One encoder block: graph conv, temporal conv, residual, ReLU.
#[derive(Debug, Clone)]
pub struct GcnBlock {
    gcn: AdaptiveGraphConv,
    tcn: TemporalConv,
    res: Residual,
}

impl GcnBlock {
    /// `residual = false` only for the first block.
    pub fn new(
        c_in: usize,
        c_out: usize,
        a: &Tensor,
        stride: usize,
        residual: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let gcn = AdaptiveGraphConv::new(c_in, c_out, a, vb.pp(names::GCN))?;
        let tcn = TemporalConv::new(c_out, c_out, 9, stride, vb.pp(names::TCN))?;
        let res = if !residual {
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
        };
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
    blocks: Vec<GcnBlock>,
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
    pub fn new(in_channels: usize, widths: [usize; 3], a: &Tensor, vb: VarBuilder) -> Result<Self> {
        let v = a.dim(1)?;
        let data_bn =
            BatchNorm::new(in_channels * v, 1.0, vb.pp(names::DATA_BN))?.pinning_untrained();
        let blocks = block_spec(in_channels, widths)
            .into_iter()
            .enumerate()
            .map(|(i, (ci, co, s))| GcnBlock::new(ci, co, a, s, i != 0, vb.pp(names::block(i))))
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
