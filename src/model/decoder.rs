//! Decoders over the encoder taps: PGCN's JPU and EPGCN's TEU, and the TPP head.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::encoder::Taps;
use super::names;
use super::nn::{resize_t, softmax, BatchNorm, ConvBn, Mode, NodeConv, TimeConv};

/// Depthwise 3×1 conv + BN, pointwise conv + BN, ReLU (one JPU branch).
#[derive(Debug, Clone)]
pub struct SepConv {
    dw: TimeConv,
    dw_bn: BatchNorm,
    pw: TimeConv,
    bn: BatchNorm,
}

impl SepConv {
    /// A separable branch `c_in → c_out`.
    pub fn new(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            dw: TimeConv::depthwise(c_in, 3, vb.pp(names::SEP_DW))?,
            dw_bn: BatchNorm::new(c_in, 1.0, vb.pp(names::SEP_DW_BN))?,
            pw: TimeConv::new(
                c_in,
                c_out,
                1,
                1,
                false,
                super::nn::ConvInit::Default,
                vb.pp(names::SEP_PW),
            )?,
            bn: BatchNorm::new(c_out, 1.0, vb.pp(names::BN))?,
        })
    }

    /// Forward in the given mode.
    pub fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let y = self.dw_bn.forward_t(&self.dw.forward(x)?, mode)?;
        self.bn.forward_t(&self.pw.forward(&y)?, mode)?.relu()
    }
}

/// PGCN's joint pyramid upsampling: a 3×1 conv per tap, nearest upsampling to T, concat, four
/// separable branches, concat.
#[derive(Debug, Clone)]
pub struct Jpu {
    proj: Vec<ConvBn>,
    sep: Vec<SepConv>,
}

impl Jpu {
    /// `in_chs` are the tap widths, `width` the per-tap projection width.
    pub fn new(in_chs: [usize; 3], width: usize, vb: VarBuilder) -> Result<Self> {
        let proj = (0..3)
            .map(|i| ConvBn::new(in_chs[i], width, 3, true, vb.pp(names::jpu_proj(i))))
            .collect::<Result<Vec<_>>>()?;
        let sep = (0..4)
            .map(|i| SepConv::new(3 * width, width, vb.pp(names::jpu_sep(i))))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { proj, sep })
    }

    /// Output channels: `4 × width`.
    pub fn out_channels(width: usize) -> usize {
        4 * width
    }

    /// Taps → `[N, 4·width, T, V]`.
    pub fn forward_t(&self, taps: &Taps, mode: Mode) -> Result<Tensor> {
        let t = taps.g4.dim(2)?;
        let f = Tensor::cat(
            &[
                resize_t(&self.proj[2].forward_t(&taps.g10, mode)?, t)?,
                resize_t(&self.proj[1].forward_t(&taps.g7, mode)?, t)?,
                self.proj[0].forward_t(&taps.g4, mode)?,
            ],
            1,
        )?;
        let outs = self
            .sep
            .iter()
            .map(|s| s.forward_t(&f, mode))
            .collect::<Result<Vec<_>>>()?;
        Tensor::cat(&outs, 1)
    }
}

/// Temporal Efficient Upsampling (EPGCN, paper §III-B; shapes in EPGCN-SPEC §4).
#[derive(Debug, Clone)]
pub struct Teu {
    conv_a: ConvBn,
    conv_b: ConvBn,
    conv_d: ConvBn,
    conv_dt: ConvBn,
    width: usize,
}

impl Teu {
    /// `in_chs` are the tap widths, `width` is c (134 at full size).
    pub fn new(in_chs: [usize; 3], width: usize, vb: VarBuilder) -> Result<Self> {
        let cin: usize = in_chs.iter().sum();
        Ok(Self {
            conv_a: ConvBn::new(cin, width, 1, false, vb.pp(names::TEU_CONV_A))?,
            conv_b: ConvBn::new(cin, width, 1, false, vb.pp(names::TEU_CONV_B))?,
            conv_d: ConvBn::new(cin, width, 1, false, vb.pp(names::TEU_CONV_D))?,
            conv_dt: ConvBn::new(width, width, 1, false, vb.pp(names::TEU_CONV_DT))?,
            width,
        })
    }

    /// Output channels: `2c`.
    pub fn out_channels(width: usize) -> usize {
        2 * width
    }

    /// Taps → `E = [O, D]`, `[N, 2c, T, V]`.
    pub fn forward_t(&self, taps: &Taps, mode: Mode) -> Result<Tensor> {
        let t = taps.g4.dim(2)?;
        let tq = taps.g10.dim(2)?;
        let i_d = Tensor::cat(
            &[
                resize_t(&taps.g4, tq)?,
                resize_t(&taps.g7, tq)?,
                taps.g10.clone(),
            ],
            1,
        )?;
        let a = self.conv_a.forward_t(&i_d, mode)?;
        let b = self.conv_b.forward_t(&i_d, mode)?;
        // C = softmax over the coarse time axis, per channel and node, gating B.
        let cmap = (softmax(&a, 2)? * &b)?; // [N, c, Tq, V]
                                            // D = BN(conv_d([G4, G7↑, G10↑])): a 1×1 conv commutes with nearest upsampling, so
                                            // each tap's share runs at the tap's own frame rate and is upsampled after.
        let conv = &self.conv_d.conv;
        if conv.kernel() != 1 {
            candle_core::bail!("TEU conv_d must be 1×1 to commute with upsampling")
        }
        let w = [taps.g4.dim(1)?, taps.g7.dim(1)?];
        let d = (conv.forward_columns(&taps.g4, 0)?
            + resize_t(&conv.forward_columns(&taps.g7, w[0])?, t)?)?;
        let d = (d + resize_t(&conv.forward_columns(&taps.g10, w[0] + w[1])?, t)?)?;
        let d = self.conv_d.after_conv(&d, mode)?; // [N, c, T, V]
        let dt = self
            .conv_dt
            .forward_t(&d.broadcast_add(&b.mean_keepdim(2)?)?, mode)?;
        // Per-node cross-attention: queries from the fine map D~, keys = values = C.
        let q = dt.permute((0, 3, 2, 1))?.contiguous()?; // [N, V, T, c]
        let kv = cmap.permute((0, 3, 2, 1))?.contiguous()?; // [N, V, Tq, c]
        let s = (q.matmul(&kv.transpose(2, 3)?)? / (self.width as f64).sqrt())?; // [N, V, T, Tq]
        let w = softmax(&s, 3)?;
        let o = w.matmul(&kv)?.permute((0, 3, 2, 1))?; // [N, c, T, V]
        Tensor::cat(&[o, d], 1)
    }
}

/// Temporal pyramid pooling: pooled context at 1, 2, 3 and 6 bins fused with the input.
#[derive(Debug, Clone)]
pub struct Tpp {
    branches: Vec<(NodeConv, BatchNorm)>,
    fuse: ConvBn,
    bins: [usize; 4],
    c_out: usize,
}

impl Tpp {
    /// On a map with `c_in` channels over `v` nodes; output `c_in / 4` channels.
    pub fn new(c_in: usize, v: usize, vb: VarBuilder) -> Result<Self> {
        let bins = [1, 2, 3, 6];
        let c_out = c_in / 4;
        let branches = (0..bins.len())
            .map(|i| {
                let p = vb.pp(names::tpp_branch(i));
                Ok((
                    NodeConv::new(c_in, c_out, v, false, p.pp(names::SEQ_CONV))?,
                    BatchNorm::new(c_out, 1.0, p.pp(names::SEQ_BN))?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        let fuse = ConvBn::new(
            c_in + bins.len() * c_out,
            c_out,
            3,
            true,
            vb.pp(names::TPP_FUSE),
        )?;
        Ok(Self {
            branches,
            fuse,
            bins,
            c_out,
        })
    }

    /// Output channels.
    pub fn c_out(&self) -> usize {
        self.c_out
    }

    /// `[N, C, T, V] → [N, C/4, T, V]`.
    pub fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let (n, c, t, v) = x.dims4()?;
        // Adaptive average pooling with PyTorch's bin edges, every bin of every branch as one
        // matmul with a [bins, T] averaging matrix.
        let total: usize = self.bins.iter().sum();
        let mut pool = vec![0f32; total * t];
        let mut row = 0;
        for &b in &self.bins {
            for i in 0..b {
                let start = i * t / b;
                let end = ((i + 1) * t).div_ceil(b);
                for tt in start..end {
                    pool[row * t + tt] = 1.0 / (end - start) as f32;
                }
                row += 1;
            }
        }
        let pool = Tensor::from_vec(pool, (total, t), x.device())?.to_dtype(x.dtype())?;
        let pooled = pool
            .broadcast_matmul(&x.reshape((n * c, t, v))?)?
            .reshape((n, c, total, v))?;
        let mut ups = Vec::with_capacity(self.bins.len());
        let mut off = 0;
        for (&b, (conv, bn)) in self.bins.iter().zip(&self.branches) {
            let p = conv.forward(&pooled.narrow(2, off, b)?)?; // [N, c/4, b]
            off += b;
            let p = bn.forward_t(&p, mode)?.relu()?;
            ups.push(resize_t(&p.unsqueeze(3)?, t)?); // [N, c/4, T, 1]
        }
        // The fusion conv over [x, up_1..up_4] is its x share plus its share of the branches,
        // which are constant over nodes: that share runs on [N, ·, T, 1] and is broadcast.
        let conv = &self.fuse.conv;
        let branches = conv.forward_columns(&Tensor::cat(&ups, 1)?, c)?;
        let y = conv.forward_columns(x, 0)?.broadcast_add(&branches)?;
        self.fuse.after_conv(&y, mode)
    }
}
