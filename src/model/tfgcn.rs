//! UQ-TFGCN (Xing et al. 2024), the paper's strongest comparison system, in candle.
//!
//! The authors' code (GCN-HAU, `model/tfgcn_old.py`, the spectral-normalised variant whose
//! count is the paper's 20.13 M) is followed layer by layer:
//!
//! - **Encoder**: ten blocks `relu(tcn(gcn(x)) + res(x))` on the widths of the other encoders.
//!   The graph conv is CTR-GCN's channel-wise topology refinement, one [`Ctrgc`] per subset
//!   with its own refinement weight `α_k`. The temporal conv has eight branches of `C/8`
//!   channels: six dilated 5×1 convs (dilations 1, 2, 3, 5, 7, 9), a 3×1 max pool and a 1×1
//!   conv. G10 (`c3`) is the only tap the decoder reads.
//! - **Decoder**: a global feature extractor of nine MobileNetV2 linear bottlenecks (expansion
//!   2) at `T/4`, widening `w2 → 1.5·w2 → 2·w2`, and a pyramid pooling module: average pools
//!   to 1, 2, 3 and 6 time bins, each through a conv spanning all nodes. A feature fusion
//!   module then upsamples to T, linearly with aligned corners, and adds the projected `c3`.
//! - **Classifier**: two depthwise-separable convs, the first spanning 3 frames × all nodes,
//!   then a 1×1 conv to the classes. The second one's output is the feature (`feat`) that the
//!   authors' Gaussian density reads.
//!
//! **Spectral normalisation** (`spectral_norm_fc`: the weight as a `[Cout, ·]` matrix, one
//! power iteration per training step, `W / max(1, σ / coeff)`) sits on the convs the
//! authors wrap: the residual and 1×1 paths of the encoder, the decoder's residual and
//! `c3` projection, and both convs of the first classifier stage.

use candle_core::{Module, Result, Tensor, Var, D};
use candle_nn::{Init, VarBuilder};

use super::encoder::{ctrgc_sum, max_pool3, Ctrgc};
use super::names;
use super::nn::{BatchNorm, ConvInit, Mode, TimeConv};

/// The Lipschitz bound of every spectral-normalised conv (`coeff` in the authors' configs).
pub const SN_COEFF: f64 = 3.0;

/// Dilations of the temporal conv's dilated branches.
pub const DILATIONS: [usize; 6] = [1, 2, 3, 5, 7, 9];

/// Time bins of the pyramid pooling module.
pub const PPM_BINS: [usize; 4] = [1, 2, 3, 6];

/// Expansion of the linear bottlenecks.
const EXPANSION: usize = 2;

/// Leaf names of a spectral norm's power-iteration vectors (statistics, not parameters).
pub const SN_U: &str = "weight_u";
/// See [`SN_U`].
pub const SN_V: &str = "weight_v";

/// The decoder widths `(w2, 1.5·w2, 2·w2)` of the bottleneck stages for encoder widths `w`
/// (256, 384, 512 at full size); the last is the feature width.
pub fn decoder_widths(w: [usize; 3]) -> [usize; 3] {
    [w[2], w[2] * 3 / 2, w[2] * 2]
}

/// A conv weight under spectral normalisation: the stored weight divided by
/// `max(1, σ / coeff)`, σ its largest singular value as a `[Cout, ·]` matrix, estimated by
/// power iteration with vectors kept between steps.
#[derive(Debug, Clone)]
pub struct SpectralNorm {
    u: Var,
    v: Var,
    coeff: f64,
}

impl SpectralNorm {
    /// Vectors for a weight of `rows × cols` (as a matrix), under `vb`.
    pub fn new(rows: usize, cols: usize, coeff: f64, vb: &VarBuilder) -> Result<Self> {
        let init = Init::Randn {
            mean: 0.0,
            stdev: 1.0,
        };
        let u = vb.get_with_hints(rows, SN_U, init)?;
        let v = vb.get_with_hints(cols, SN_V, init)?;
        Ok(Self {
            u: Var::from_tensor(&u)?,
            v: Var::from_tensor(&v)?,
            coeff,
        })
    }

    /// The normalised weight. In training mode one power step updates the vectors first
    /// (without gradient); σ = uᵀ W v carries the gradient into W, as in the reference.
    pub fn apply(&self, weight: &Tensor, mode: Mode) -> Result<Tensor> {
        let rows = weight.dim(0)?;
        let w = weight.reshape((rows, ()))?;
        let (u, v) = if mode.is_train() {
            let wd = w.detach();
            let v = normalize(
                &wd.t()?
                    .matmul(&self.u.as_tensor().unsqueeze(1)?)?
                    .squeeze(1)?,
            )?;
            let u = normalize(&wd.matmul(&v.unsqueeze(1)?)?.squeeze(1)?)?;
            self.u.set(&u)?;
            self.v.set(&v)?;
            (u, v)
        } else {
            (
                normalize(self.u.as_tensor())?,
                normalize(self.v.as_tensor())?,
            )
        };
        let sigma = u
            .unsqueeze(0)?
            .matmul(&w.matmul(&v.unsqueeze(1)?)?)?
            .reshape(())?;
        let s = sigma
            .to_dtype(candle_core::DType::F64)?
            .to_scalar::<f64>()?;
        if s > self.coeff {
            weight.broadcast_div(&(sigma / self.coeff)?)
        } else {
            Ok(weight.clone())
        }
    }
}

/// `x / max(‖x‖, 1e-12)` for a vector.
fn normalize(x: &Tensor) -> Result<Tensor> {
    let n = x.sqr()?.sum_all()?.sqrt()?;
    let n = n.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
    x / n.max(1e-12)
}

/// A `k × 1` conv whose weight is spectral-normalised.
#[derive(Debug, Clone)]
struct SnConv {
    conv: TimeConv,
    sn: SpectralNorm,
}

impl SnConv {
    fn new(
        c_in: usize,
        c_out: usize,
        stride: usize,
        bias: bool,
        init: ConvInit,
        vb: VarBuilder,
    ) -> Result<Self> {
        let conv = TimeConv::new(c_in, c_out, 1, stride, bias, init, vb.clone())?;
        let sn = SpectralNorm::new(c_out, c_in, SN_COEFF, &vb)?;
        Ok(Self { conv, sn })
    }

    fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let w = self.sn.apply(self.conv.weight(), mode)?;
        self.conv.with_weight(w).forward(x)
    }
}

/// A conv, plain or spectral-normalised.
#[derive(Debug, Clone)]
enum Conv {
    Plain(TimeConv),
    Sn(SnConv),
}

impl Conv {
    fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        match self {
            Conv::Plain(c) => c.forward(x),
            Conv::Sn(c) => c.forward_t(x, mode),
        }
    }
}

/// `conv → BN (→ ReLU)`: the reference's `conv_unit`, named `conv` and `bn`.
#[derive(Debug, Clone)]
struct Unit {
    conv: Conv,
    bn: BatchNorm,
    relu: bool,
}

impl Unit {
    /// A 1×1 conv unit; `sn` wraps the conv in spectral normalisation.
    #[allow(clippy::too_many_arguments)]
    fn point(
        c_in: usize,
        c_out: usize,
        stride: usize,
        bias: bool,
        sn: bool,
        relu: bool,
        init: ConvInit,
        vb: VarBuilder,
    ) -> Result<Self> {
        Self::point_scaled(c_in, c_out, stride, bias, sn, relu, init, 1.0, vb)
    }

    /// [`Unit::point`] with the BN scale starting at `bn_scale`.
    #[allow(clippy::too_many_arguments)]
    fn point_scaled(
        c_in: usize,
        c_out: usize,
        stride: usize,
        bias: bool,
        sn: bool,
        relu: bool,
        init: ConvInit,
        bn_scale: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let cv = vb.pp(names::CONV);
        let conv = if sn {
            Conv::Sn(SnConv::new(c_in, c_out, stride, bias, init, cv)?)
        } else {
            Conv::Plain(TimeConv::new(c_in, c_out, 1, stride, bias, init, cv)?)
        };
        Ok(Self {
            conv,
            bn: BatchNorm::new(c_out, bn_scale, vb.pp(names::BN))?,
            relu,
        })
    }

    fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let y = self.conv.forward_t(x, mode)?;
        self.bn.forward_act(&y, None, self.relu, mode)
    }
}

/// The graph conv (`unit_gcn`): the sum of one [`Ctrgc`] per subset, each with its own
/// refinement weight (starting at 1), BN (scale starting at 1e-5), the residual (a
/// spectral-normalised 1×1 conv + BN where the width changes) and a ReLU.
#[derive(Debug, Clone)]
struct TfGraphConv {
    convs: Vec<Ctrgc>,
    pa: Tensor,
    alpha: Tensor,
    bn: BatchNorm,
    down: Option<Unit>,
}

impl TfGraphConv {
    fn new(c_in: usize, c_out: usize, a: &Tensor, vb: VarBuilder) -> Result<Self> {
        let (k, v, _) = a.dims3()?;
        let pa = vb.get_with_hints((k, v, v), names::PA, Init::Const(0.0))?;
        let convs = (0..k)
            .map(|i| Ctrgc::new(c_in, c_out, vb.pp(format!("convs.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        let alpha = vb.get_with_hints(k, names::CTR_ALPHA, Init::Const(1.0))?;
        let bn = BatchNorm::new(c_out, 1e-5, vb.pp(names::BN))?;
        let down = if c_in != c_out {
            Some(Unit::point_scaled(
                c_in,
                c_out,
                1,
                true,
                true,
                false,
                ConvInit::KaimingFanOut,
                1e-5,
                vb.pp("down"),
            )?)
        } else {
            None
        };
        Ok(Self {
            convs,
            pa,
            alpha,
            bn,
            down,
        })
    }

    fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let y = ctrgc_sum(&self.convs, x, &self.pa, |i| self.alpha.narrow(0, i, 1))?;
        let res = match &self.down {
            Some(u) => u.forward_t(x, mode)?,
            None => x.clone(),
        };
        self.bn.forward_act(&y, Some(&res), true, mode)
    }
}

/// The eight-branch temporal conv (`MultiScale_TemporalConv`, kernel 5, no inner residual).
#[derive(Debug, Clone)]
struct TfTcn {
    /// (1×1 conv + BN + ReLU, dilated 5×1 conv + BN + ReLU) per dilation.
    dilated: Vec<(Unit, Unit)>,
    /// 1×1 conv + BN + ReLU, then the max pool and a BN.
    pool: (Unit, BatchNorm),
    /// The spectral-normalised 1×1 branch (strided), BN, no ReLU.
    point: Unit,
    stride: usize,
}

impl TfTcn {
    fn new(c: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let bc = c / (DILATIONS.len() + 2);
        let init = ConvInit::KaimingFanOut;
        let dilated = DILATIONS
            .iter()
            .enumerate()
            .map(|(b, &d)| {
                let vb = vb.pp(format!("branches.{b}"));
                let open = Unit::point(c, bc, 1, false, false, true, init, vb.pp("0"))?;
                let tc = vb.pp("1");
                let conv = TimeConv::dilated_with_bias(
                    bc,
                    bc,
                    5,
                    stride,
                    d,
                    false,
                    init,
                    tc.pp(names::CONV),
                )?;
                let conv = Unit {
                    conv: Conv::Plain(conv),
                    bn: BatchNorm::new(bc, 1.0, tc.pp(names::BN))?,
                    relu: true,
                };
                Ok((open, conv))
            })
            .collect::<Result<Vec<_>>>()?;
        let nb = DILATIONS.len();
        let vp = vb.pp(format!("branches.{nb}"));
        let pool = (
            Unit::point(c, bc, 1, false, false, true, init, vp.pp("0"))?,
            BatchNorm::new(bc, 1.0, vp.pp("2"))?,
        );
        let point = Unit::point(
            c,
            bc,
            stride,
            true,
            true,
            false,
            init,
            vb.pp(format!("branches.{}", nb + 1)),
        )?;
        Ok(Self {
            dilated,
            pool,
            point,
            stride,
        })
    }

    fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let mut outs = Vec::with_capacity(DILATIONS.len() + 2);
        for (open, conv) in &self.dilated {
            outs.push(conv.forward_t(&open.forward_t(x, mode)?, mode)?);
        }
        let h = self.pool.0.forward_t(x, mode)?;
        outs.push(self.pool.1.forward_t(&max_pool3(&h, self.stride)?, mode)?);
        outs.push(self.point.forward_t(x, mode)?);
        Tensor::cat(&outs, 1)
    }
}

/// How a TFGCN block's input reaches its output.
#[derive(Debug, Clone)]
enum TfResidual {
    None,
    Identity,
    /// A strided 1×1 conv with bias, spectral-normalised, no BN.
    Conv(SnConv),
}

/// One encoder block (`PGCN_Encoder_unit`): `relu(tcn(gcn(x)) + res(x))`.
#[derive(Debug, Clone)]
pub struct TfBlock {
    gcn: TfGraphConv,
    tcn: TfTcn,
    res: TfResidual,
}

impl TfBlock {
    /// `residual = false` only for the first block; widths must be multiples of 8.
    pub fn new(
        c_in: usize,
        c_out: usize,
        a: &Tensor,
        stride: usize,
        residual: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        if !c_out.is_multiple_of(DILATIONS.len() + 2) {
            candle_core::bail!("TFGCN block width {c_out} is not a multiple of 8")
        }
        let gcn = TfGraphConv::new(c_in, c_out, a, vb.pp(names::GCN))?;
        let tcn = TfTcn::new(c_out, stride, vb.pp(names::TCN))?;
        let res = if !residual {
            TfResidual::None
        } else if c_in == c_out && stride == 1 {
            TfResidual::Identity
        } else {
            TfResidual::Conv(SnConv::new(
                c_in,
                c_out,
                stride,
                true,
                ConvInit::Default,
                vb.pp(names::RES),
            )?)
        };
        Ok(Self { gcn, tcn, res })
    }

    /// Forward in the given mode.
    pub fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let y = self.tcn.forward_t(&self.gcn.forward_t(x, mode)?, mode)?;
        let y = match &self.res {
            TfResidual::None => y,
            TfResidual::Identity => (y + x)?,
            TfResidual::Conv(c) => (y + c.forward_t(x, mode)?)?,
        };
        y.relu()
    }
}

/// MobileNetV2's linear bottleneck with 1×1 convs throughout (as the reference builds it):
/// expand ×2 + BN + ReLU, 1×1 + BN + ReLU, project + BN, plus the input where widths match.
#[derive(Debug, Clone)]
struct Bottleneck {
    units: [Unit; 3],
    shortcut: bool,
}

impl Bottleneck {
    fn new(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Self> {
        let m = c_in * EXPANSION;
        let init = ConvInit::Default;
        Ok(Self {
            units: [
                Unit::point(c_in, m, 1, false, false, true, init, vb.pp("pw"))?,
                Unit::point(m, m, 1, false, false, true, init, vb.pp("dw"))?,
                Unit::point(m, c_out, 1, true, false, false, init, vb.pp("pwl"))?,
            ],
            shortcut: c_in == c_out,
        })
    }

    fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let mut h = x.clone();
        for u in &self.units {
            h = u.forward_t(&h, mode)?;
        }
        if self.shortcut {
            h + x
        } else {
            Ok(h)
        }
    }
}

/// The matrix `[out, in]` of a linear resize along time with aligned corners (PyTorch's
/// `interpolate(mode='bilinear', align_corners=True)` on the time axis).
pub fn linear_resize_matrix(t_in: usize, t_out: usize) -> Vec<f32> {
    let mut m = vec![0f32; t_out * t_in];
    for i in 0..t_out {
        let src = if t_out > 1 {
            i as f64 * (t_in as f64 - 1.0) / (t_out as f64 - 1.0)
        } else {
            0.0
        };
        let lo = (src.floor() as usize).min(t_in - 1);
        let hi = (lo + 1).min(t_in - 1);
        let w = (src - lo as f64) as f32;
        m[i * t_in + lo] += 1.0 - w;
        m[i * t_in + hi] += w;
    }
    m
}

/// The matrix `[bins, in]` of PyTorch's adaptive average pool along time: bin `i` averages
/// frames `⌊i·T/bins⌋ .. ⌈(i+1)·T/bins⌉`.
pub fn adaptive_pool_matrix(t_in: usize, bins: usize) -> Vec<f32> {
    let mut m = vec![0f32; bins * t_in];
    for i in 0..bins {
        let s = i * t_in / bins;
        let e = ((i + 1) * t_in).div_ceil(bins);
        for j in s..e {
            m[i * t_in + j] = 1.0 / (e - s) as f32;
        }
    }
    m
}

/// Applies a `[out, in]` matrix along the time axis of `x [N, C, T, V]`.
fn along_time(x: &Tensor, m: Vec<f32>, t_out: usize) -> Result<Tensor> {
    let (n, c, t, v) = x.dims4()?;
    let m = Tensor::from_vec(m, (t_out, t), x.device())?.to_dtype(x.dtype())?;
    // [N, C, T, V] → [N, C·V, T] · Mᵀ → [N, C, V, T'] → [N, C, T', V]
    let xt = x.permute((0, 1, 3, 2))?.reshape((n, c * v, t))?;
    xt.broadcast_matmul(&m.t()?)?
        .reshape((n, c, v, t_out))?
        .permute((0, 1, 3, 2))?
        .contiguous()
}

/// Linear resize along time with aligned corners.
pub fn resize_linear(x: &Tensor, t_out: usize) -> Result<Tensor> {
    let t = x.dim(2)?;
    if t == t_out {
        return Ok(x.clone());
    }
    along_time(x, linear_resize_matrix(t, t_out), t_out)
}

/// The pyramid pooling module: per bin count, the adaptive average pool over time, a conv
/// spanning all nodes (`1 × V`, no bias) + BN + ReLU, resized back to T and broadcast over the
/// nodes; concatenated with the input and fused by a 1×1 conv + BN + ReLU.
#[derive(Debug, Clone)]
struct PyramidPooling {
    /// `[C/4, C, 1, V]` each, with its BN.
    branches: Vec<(Tensor, BatchNorm)>,
    out: Unit,
}

impl PyramidPooling {
    fn new(c: usize, v: usize, vb: VarBuilder) -> Result<Self> {
        let inter = c / 4;
        let b = 1.0 / ((c * v) as f64).sqrt();
        let branches = (0..PPM_BINS.len())
            .map(|i| {
                let vb = vb.pp(format!("conv{}", i + 1));
                let w = vb.pp(names::CONV).get_with_hints(
                    (inter, c, 1, v),
                    names::WEIGHT,
                    Init::Uniform { lo: -b, up: b },
                )?;
                Ok((w, BatchNorm::new(inter, 1.0, vb.pp(names::BN))?))
            })
            .collect::<Result<Vec<_>>>()?;
        let out = Unit::point(
            2 * c,
            c,
            1,
            false,
            false,
            true,
            ConvInit::Default,
            vb.pp("out"),
        )?;
        Ok(Self { branches, out })
    }

    fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let (n, c, t, v) = x.dims4()?;
        let mut parts = vec![x.clone()];
        for ((w, bn), &bins) in self.branches.iter().zip(PPM_BINS.iter()) {
            let pooled = along_time(x, adaptive_pool_matrix(t, bins), bins)?; // [N, C, b, V]
            let inter = w.dim(0)?;
            // The (1, V) conv: [N, b, C·V] · [C·V, C/4] → [N, C/4, b, 1]
            let p = pooled.permute((0, 2, 1, 3))?.reshape((n, bins, c * v))?;
            let y = p
                .broadcast_matmul(&w.reshape((inter, c * v))?.t()?)?
                .transpose(1, 2)?
                .reshape((n, inter, bins, 1))?;
            let y = bn.forward_act(&y, None, true, mode)?;
            parts.push(
                resize_linear(&y, t)?
                    .broadcast_as((n, inter, t, v))?
                    .contiguous()?,
            );
        }
        self.out.forward_t(&Tensor::cat(&parts, 1)?, mode)
    }
}

/// A depthwise conv spanning 3 frames and `V` nodes (zero padding in time), `[N, C, T, V] →
/// [N, C, T, 1]`, its weight `[C, 1, 3, V]`.
fn depthwise_3xv(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let (_n, c, t, v) = x.dims4()?;
    let xp = x.pad_with_zeros(2, 1, 1)?;
    super::nn::sum_terms(
        (0..3).map(|j| {
            let wj = w.narrow(2, j, 1)?.reshape((1, c, 1, v))?;
            xp.narrow(2, j, t)?.broadcast_mul(&wj)?.sum_keepdim(3)
        }),
        "empty kernel",
    )
}

/// The decoder and classifier of TFGCN on the encoder's last map `c3 [N, w2, T/4, V]`.
#[derive(Debug, Clone)]
pub struct TfHead {
    bottlenecks: Vec<Bottleneck>,
    ppm: PyramidPooling,
    gfe_res: SnConv,
    ffm_dw: Unit,
    ffm_lower: Unit,
    ffm_higher: Unit,
    /// First separable conv: the `3 × V` depthwise weight (spectral-normalised with its own
    /// coefficient 3), its BN, and the pointwise unit.
    ds1_dw: (Tensor, SpectralNorm, BatchNorm),
    ds1_pw: Unit,
    ds2_dw: (TimeConv, BatchNorm),
    ds2_pw: Unit,
    out: TimeConv,
}

/// What the head returns.
pub struct TfOutput {
    /// `[N, K, T]`.
    pub logits: Tensor,
    /// `[N, 2·w2, T]`: the second separable conv's output (the authors' density feature).
    pub feat: Tensor,
    /// `[N, 2·w2, T, V]`: the fused map before the classifier.
    pub dec: Tensor,
}

impl TfHead {
    /// `w` the encoder widths, `v` the nodes, `k` the classes; `vb` at the decoder, `cls`
    /// at the classifier.
    pub fn new(w: [usize; 3], v: usize, k: usize, vb: VarBuilder, cls: VarBuilder) -> Result<Self> {
        let [d0, d1, d2] = decoder_widths(w);
        let mut bottlenecks = Vec::new();
        let gfe = vb.pp("gfe");
        for (stage, (ci, co)) in [(w[2], d0), (d0, d1), (d1, d2)].into_iter().enumerate() {
            for j in 0..3 {
                let cin = if j == 0 { ci } else { co };
                bottlenecks.push(Bottleneck::new(
                    cin,
                    co,
                    gfe.pp(format!("bottleneck{}.{j}", stage + 1)),
                )?);
            }
        }
        let ppm = PyramidPooling::new(d2, v, gfe.pp("ppm"))?;
        let gfe_res = SnConv::new(w[2], d2, 1, true, ConvInit::Default, gfe.pp(names::RES))?;
        let ffm = vb.pp("ffm");
        let init = ConvInit::Default;
        let ffm_dw = Unit::point(d2, d2, 1, false, false, true, init, ffm.pp("dwconv"))?;
        let ffm_lower = Unit::point(d2, d2, 1, true, false, false, init, ffm.pp("lower_res"))?;
        let ffm_higher = Unit::point(w[2], d2, 1, true, true, false, init, ffm.pp("higher_res"))?;
        let ds1 = cls.pp("dsconv1");
        let dwv = ds1.pp("dw");
        let b = 1.0 / ((3 * v) as f64).sqrt();
        let dww = dwv.pp(names::CONV).get_with_hints(
            (d2, 1, 3, v),
            names::WEIGHT,
            Init::Uniform { lo: -b, up: b },
        )?;
        let dwsn = SpectralNorm::new(d2, 3 * v, SN_COEFF, &dwv.pp(names::CONV))?;
        let ds1_dw = (dww, dwsn, BatchNorm::new(d2, 1.0, dwv.pp(names::BN))?);
        let ds1_pw = Unit::point(d2, d2, 1, false, true, true, init, ds1.pp("pw"))?;
        let ds2 = cls.pp("dsconv2");
        let ds2_dw = (
            TimeConv::depthwise(d2, 3, ds2.pp("dw").pp(names::CONV))?,
            BatchNorm::new(d2, 1.0, ds2.pp("dw").pp(names::BN))?,
        );
        let ds2_pw = Unit::point(d2, d2, 1, false, false, true, init, ds2.pp("pw"))?;
        let out = TimeConv::new(d2, k, 1, 1, false, init, cls.pp("out"))?;
        Ok(Self {
            bottlenecks,
            ppm,
            gfe_res,
            ffm_dw,
            ffm_lower,
            ffm_higher,
            ds1_dw,
            ds1_pw,
            ds2_dw,
            ds2_pw,
            out,
        })
    }

    /// `c3 [N, w2, T/4, V]` → logits and features at `t` frames.
    pub fn forward_t(&self, c3: &Tensor, t: usize, mode: Mode) -> Result<TfOutput> {
        let mut h = c3.clone();
        for b in &self.bottlenecks {
            h = b.forward_t(&h, mode)?;
        }
        let gfe = (self.ppm.forward_t(&h, mode)? + self.gfe_res.forward_t(c3, mode)?)?;
        let lower = self.ffm_dw.forward_t(&resize_linear(&gfe, t)?, mode)?;
        let lower = self.ffm_lower.forward_t(&lower, mode)?;
        let higher = resize_linear(&self.ffm_higher.forward_t(c3, mode)?, t)?;
        let dec = (higher + lower)?.relu()?;
        let (w, sn, bn) = &self.ds1_dw;
        let w = sn.apply(w, mode)?;
        let y = bn.forward_act(&depthwise_3xv(&dec, &w)?, None, true, mode)?; // [N, C, T, 1]
        let y = self.ds1_pw.forward_t(&y, mode)?;
        let y = self
            .ds2_dw
            .1
            .forward_act(&self.ds2_dw.0.forward(&y)?, None, true, mode)?;
        let y = self.ds2_pw.forward_t(&y, mode)?;
        let logits = self.out.forward(&y)?.squeeze(D::Minus1)?;
        let feat = y.squeeze(D::Minus1)?;
        Ok(TfOutput { logits, feat, dec })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn linear_resize_with_aligned_corners_hits_both_ends() {
        // 3 → 5: sources 0, 0.5, 1, 1.5, 2.
        let m = linear_resize_matrix(3, 5);
        let x = [1.0f32, 3.0, 7.0];
        let y: Vec<f32> = (0..5)
            .map(|i| (0..3).map(|j| m[i * 3 + j] * x[j]).sum())
            .collect();
        assert_eq!(y, vec![1.0, 2.0, 3.0, 5.0, 7.0]);
        // From one frame, every output is that frame (PyTorch's scale 0).
        assert_eq!(linear_resize_matrix(1, 4), vec![1.0; 4]);
    }

    #[test]
    fn adaptive_pool_bins_overlap_as_pytorchs() {
        // T = 5 into 3 bins: frames 0..2, 1..4, 3..5.
        let m = adaptive_pool_matrix(5, 3);
        let x = [1.0f32, 2.0, 3.0, 4.0, 5.0];
        let y: Vec<f32> = (0..3)
            .map(|i| (0..5).map(|j| m[i * 5 + j] * x[j]).sum())
            .collect();
        assert_eq!(y, vec![1.5, 3.0, 4.5]);
        // One bin is the mean.
        let m1 = adaptive_pool_matrix(4, 1);
        assert_eq!(m1, vec![0.25; 4]);
    }

    #[test]
    fn depthwise_conv_over_three_frames_and_all_nodes() {
        let dev = Device::Cpu;
        // N = 1, C = 1, T = 2, V = 2; x = [[1, 2], [3, 4]] (frames × nodes).
        let x = Tensor::from_vec(vec![1f32, 2., 3., 4.], (1, 1, 2, 2), &dev).unwrap();
        // Weights (taps t−1, t, t+1 × nodes): [[1, 0], [0, 1], [10, 0]].
        let w = Tensor::from_vec(vec![1f32, 0., 0., 1., 10., 0.], (1, 1, 3, 2), &dev).unwrap();
        let y: Vec<f32> = depthwise_3xv(&x, &w)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        // Frame 0: pad·[1,0] + x0·[0,1] + x1·[10,0] = 2 + 30; frame 1: x0·[1,0] + x1·[0,1] = 1 + 4.
        assert_eq!(y, vec![32.0, 5.0]);
    }

    /// The gradient through σ (u and v held, as between training steps) against finite
    /// differences, above the bound.
    #[test]
    fn spectral_norm_gradient_matches_finite_differences() {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F64, &dev);
        let sn = SpectralNorm::new(3, 2, 1.0, &vb).unwrap();
        let base = vec![2.0f64, -1.0, 0.5, 1.5, -0.7, 0.3];
        let w = Var::from_vec(base.clone(), (3, 2, 1, 1), &dev).unwrap();
        for _ in 0..50 {
            sn.apply(w.as_tensor(), Mode::Train).unwrap();
        }
        let r =
            Tensor::from_vec(vec![0.3f64, -0.2, 0.9, 0.4, -1.1, 0.6], (3, 2, 1, 1), &dev).unwrap();
        let f = |w: &Tensor| -> Tensor {
            (sn.apply(w, Mode::Eval).unwrap() * &r)
                .unwrap()
                .sum_all()
                .unwrap()
        };
        let g: Vec<f64> = f(w.as_tensor())
            .backward()
            .unwrap()
            .get(w.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for i in 0..base.len() {
            let at = |d: f64| {
                let mut p = base.clone();
                p[i] += d;
                let t = Tensor::from_vec(p, (3, 2, 1, 1), &dev).unwrap();
                f(&t).to_scalar::<f64>().unwrap()
            };
            let fd = (at(1e-6) - at(-1e-6)) / 2e-6;
            assert!(
                (fd - g[i]).abs() < 1e-6,
                "entry {i}: autograd {} vs {fd}",
                g[i]
            );
        }
    }

    #[test]
    fn spectral_norm_scales_down_only_above_the_bound() {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F64, &dev);
        // diag(6, 2): σ = 6 > 3, so the weight halves; diag(2, 1) stays.
        let sn = SpectralNorm::new(2, 2, 3.0, &vb.pp("a")).unwrap();
        let big = Tensor::from_vec(vec![6f64, 0., 0., 2.], (2, 2, 1, 1), &dev).unwrap();
        let mut w = big.clone();
        for _ in 0..30 {
            w = sn.apply(&big, Mode::Train).unwrap();
        }
        let got: Vec<f64> = w.flatten_all().unwrap().to_vec1().unwrap();
        for (g, e) in got.iter().zip([3.0, 0.0, 0.0, 1.0]) {
            assert!((g - e).abs() < 1e-6, "{got:?}");
        }
        // Eval uses the vectors training left: the same result without a power step.
        let e: Vec<f64> = sn
            .apply(&big, Mode::Eval)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(e, got);
        let sn2 = SpectralNorm::new(2, 2, 3.0, &vb.pp("b")).unwrap();
        let small = Tensor::from_vec(vec![2f64, 0., 0., 1.], (2, 2, 1, 1), &dev).unwrap();
        let s: Vec<f64> = sn2
            .apply(&small, Mode::Train)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(s, vec![2.0, 0.0, 0.0, 1.0]);
    }
}
