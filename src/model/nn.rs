//! Building blocks shared by the encoder and decoders: BatchNorm with running statistics and
//! convolutions written as GEMMs over the `[N, C, T, V]` layout.
//!
//! Convolutions here are expressed with `matmul` rather than candle's `conv2d`, because candle's
//! im2col path runs these shapes several times slower than its GEMM (see the performance notes
//! in the README). Weights keep PyTorch's `[Cout, Cin, kh, kw]` shapes so that checkpoints map
//! one to one onto the reference implementation.

use candle_core::{DType, Module, Result, Tensor, Var, D};
use candle_nn::{Init, VarBuilder};

use super::names;

/// BatchNorm eps used everywhere (PyTorch default).
pub const BN_EPS: f64 = 1e-5;
/// BatchNorm running-statistics momentum (PyTorch default).
pub const BN_MOMENTUM: f64 = 0.1;

/// Whether a forward pass trains (batch statistics, running stats updated) or evaluates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Train,
    Eval,
}

impl Mode {
    /// True in training mode.
    pub fn is_train(self) -> bool {
        self == Mode::Train
    }
}

/// BatchNorm over dimension 1 of a `[N, C, ...]` tensor, with affine parameters and running
/// statistics that training-mode passes update in place.
#[derive(Debug, Clone)]
pub struct BatchNorm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
    channels: usize,
    /// Eval mode pins channels without training variance (the input BN only).
    pin_untrained: bool,
}

impl BatchNorm {
    /// `weight_init` is the initial scale (1 normally; 1e-6 where a block starts as identity).
    pub fn new(channels: usize, weight_init: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(channels, names::WEIGHT, Init::Const(weight_init))?;
        let bias = vb.get_with_hints(channels, names::BIAS, Init::Const(0.0))?;
        let rm = vb.get_with_hints(channels, names::RUNNING_MEAN, Init::Const(0.0))?;
        let rv = vb.get_with_hints(channels, names::RUNNING_VAR, Init::Const(1.0))?;
        Ok(Self {
            weight,
            bias,
            running_mean: Var::from_tensor(&rm)?,
            running_var: Var::from_tensor(&rv)?,
            channels,
            pin_untrained: false,
        })
    }

    /// In eval mode, channels that never varied in training output their bias whatever the
    /// input (see [`super::input_norm`]).
    pub fn pinning_untrained(mut self) -> Self {
        self.pin_untrained = true;
        self
    }

    /// Normalises `x` (`[N, C, ...]`).
    pub fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        self.forward_act(x, None, false, mode)
    }

    /// `act(BN(x) + residual)`: the normalisation, then the residual (same shape as `x`) when
    /// given, then a ReLU when `relu`. In training mode on the CPU this is one fused op.
    pub fn forward_act(
        &self,
        x: &Tensor,
        residual: Option<&Tensor>,
        relu: bool,
        mode: Mode,
    ) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let (n, c) = (dims[0], dims[1]);
        if c != self.channels {
            candle_core::bail!("batchnorm expects {} channels, got {c}", self.channels)
        }
        let l: usize = dims[2..].iter().product();
        let x3 = x.reshape((n, c, l))?;
        let y = match mode {
            Mode::Eval => {
                let (scale, shift) = self.eval_affine()?;
                x3.broadcast_mul(&scale.reshape((1, c, 1))?)?
                    .broadcast_add(&shift.reshape((1, c, 1))?)?
            }
            Mode::Train if super::ops::available(x) => {
                // The op takes `[N, C, ...]` as it is: a reshape would add a node whose
                // gradient candle accumulates into a fresh zero tensor.
                let (y, st) = super::ops::batch_norm_train(
                    x,
                    &self.weight,
                    &self.bias,
                    BN_EPS,
                    residual,
                    relu,
                )?;
                let dev = x3.device();
                let (mean, var) = (Tensor::new(st.mean, dev)?, Tensor::new(st.var, dev)?);
                self.update_running((n * l) as f64, mean, var)?;
                return Ok(y);
            }
            Mode::Train => {
                let count = (n * l) as f64;
                let mean = (x3.sum_keepdim(2)?.sum_keepdim(0)? / count)?; // [1, C, 1]
                let xc = x3.broadcast_sub(&mean)?;
                let var = (xc.sqr()?.sum_keepdim(2)?.sum_keepdim(0)? / count)?;
                let inv = (var.clone() + BN_EPS)?.sqrt()?.recip()?;
                let y = xc
                    .broadcast_mul(&inv)?
                    .broadcast_mul(&self.weight.reshape((1, c, 1))?)?
                    .broadcast_add(&self.bias.reshape((1, c, 1))?)?;
                self.update_running(
                    count,
                    mean.detach().flatten_all()?,
                    var.detach().flatten_all()?,
                )?;
                y
            }
        };
        let y = y.reshape(dims)?;
        let y = match residual {
            Some(r) => (y + r)?,
            None => y,
        };
        if relu {
            y.relu()
        } else {
            Ok(y)
        }
    }

    /// Moves the running statistics towards a batch's `mean` and biased `var` (`[C]`, over
    /// `count` values per channel).
    fn update_running(&self, count: f64, mean: Tensor, var: Tensor) -> Result<()> {
        // Running variance uses the unbiased estimate, as PyTorch does.
        let unbias = if count > 1.0 {
            count / (count - 1.0)
        } else {
            1.0
        };
        let m = BN_MOMENTUM;
        let new_mean = ((self.running_mean.as_tensor() * (1.0 - m))? + (mean * m)?)?;
        let new_var = ((self.running_var.as_tensor() * (1.0 - m))? + (var * (m * unbias))?)?;
        self.running_mean.set(&new_mean)?;
        self.running_var.set(&new_var)?;
        Ok(())
    }

    /// Per-channel `(scale, shift)` of the eval-mode affine map, for folding into a conv.
    pub fn eval_affine(&self) -> Result<(Tensor, Tensor)> {
        let scale = (self.weight.as_ref() / (self.running_var.as_tensor() + BN_EPS)?.sqrt()?)?;
        let shift = (&self.bias - (self.running_mean.as_tensor() * &scale)?)?;
        if self.pin_untrained {
            return super::input_norm::pin_untrained_tensors(
                &scale,
                &shift,
                self.running_var.as_tensor(),
                &self.bias,
            );
        }
        Ok((scale, shift))
    }
}

/// PyTorch's default conv initialisation bound: U(−1/√fan_in, 1/√fan_in).
fn default_init(fan_in: usize) -> Init {
    let b = 1.0 / (fan_in as f64).sqrt();
    Init::Uniform { lo: -b, up: b }
}

/// Kaiming normal with fan_out, as the 2s-AGCN family initialises its convs.
pub fn kaiming_fan_out(fan_out: usize) -> Init {
    Init::Randn {
        mean: 0.0,
        stdev: (2.0 / fan_out as f64).sqrt(),
    }
}

/// A convolution over time only (kernel `k × 1`, stride in time, zero padding `(k−1)/2`),
/// optionally grouped depthwise. `k = 1` is the 1×1 conv.
#[derive(Debug, Clone)]
pub struct TimeConv {
    /// `[Cout, Cin/groups, k, 1]`, PyTorch layout.
    weight: Tensor,
    bias: Option<Tensor>,
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    /// Spacing of the taps in time (CTR-GCN's multi-scale branches); 1 elsewhere.
    dilation: usize,
    depthwise: bool,
}

/// How a [`TimeConv`]'s weights start.
#[derive(Debug, Clone, Copy)]
pub enum ConvInit {
    /// PyTorch's default (kaiming uniform, a = √5), bias likewise.
    Default,
    /// Kaiming normal, fan-out mode, zero bias.
    KaimingFanOut,
}

impl TimeConv {
    /// A dense `k × 1` conv `c_in → c_out`.
    pub fn new(
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        bias: bool,
        init: ConvInit,
        vb: VarBuilder,
    ) -> Result<Self> {
        let (winit, binit) = match init {
            ConvInit::Default => (default_init(c_in * k), default_init(c_in * k)),
            ConvInit::KaimingFanOut => (kaiming_fan_out(c_out * k), Init::Const(0.0)),
        };
        let weight = vb.get_with_hints((c_out, c_in, k, 1), names::WEIGHT, winit)?;
        let bias = if bias {
            Some(vb.get_with_hints(c_out, names::BIAS, binit)?)
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            c_in,
            c_out,
            k,
            stride,
            dilation: 1,
            depthwise: false,
        })
    }

    /// A dense `k × 1` conv whose taps are `dilation` frames apart, zero padding
    /// `(k−1)·dilation/2` (PyTorch's `dilation=(d, 1)`; `k` odd).
    #[allow(clippy::too_many_arguments)]
    pub fn dilated(
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        dilation: usize,
        init: ConvInit,
        vb: VarBuilder,
    ) -> Result<Self> {
        Self::dilated_with_bias(c_in, c_out, k, stride, dilation, true, init, vb)
    }

    /// [`TimeConv::dilated`] with or without a bias.
    #[allow(clippy::too_many_arguments)]
    pub fn dilated_with_bias(
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        dilation: usize,
        bias: bool,
        init: ConvInit,
        vb: VarBuilder,
    ) -> Result<Self> {
        if dilation == 0 || k.is_multiple_of(2) {
            candle_core::bail!("dilated conv needs an odd kernel and dilation ≥ 1")
        }
        let mut c = Self::new(c_in, c_out, k, stride, bias, init, vb)?;
        c.dilation = dilation;
        Ok(c)
    }

    /// A depthwise `k × 1` conv (groups = channels), no bias.
    pub fn depthwise(c: usize, k: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints((c, 1, k, 1), names::WEIGHT, default_init(k))?;
        Ok(Self {
            weight,
            bias: None,
            c_in: c,
            c_out: c,
            k,
            stride: 1,
            dilation: 1,
            depthwise: true,
        })
    }

    /// Output channels.
    pub fn c_out(&self) -> usize {
        self.c_out
    }

    /// The weight, `[Cout, Cin/groups, k, 1]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The same conv with another weight of the same shape (a spectral-normalised one).
    pub fn with_weight(&self, weight: Tensor) -> Self {
        Self {
            weight,
            ..self.clone()
        }
    }

    /// Kernel length in time.
    pub fn kernel(&self) -> usize {
        self.k
    }

    /// The conv restricted to input channels `c0..c0 + x.dim(1)`, without bias: the share of
    /// those channels in the output. A conv over concatenated inputs is the sum of these
    /// shares, which lets callers skip materialising broadcast or upsampled inputs.
    pub fn forward_columns(&self, x: &Tensor, c0: usize) -> Result<Tensor> {
        if self.depthwise || self.bias.is_some() {
            // A bias would have to be added once, not once per share.
            candle_core::bail!("forward_columns: only for dense convs without bias")
        }
        let c = x.dim(1)?;
        if c0 + c > self.c_in {
            candle_core::bail!(
                "forward_columns: channels {c0}..{} of {}",
                c0 + c,
                self.c_in
            )
        }
        let part = Self {
            weight: self.weight.narrow(1, c0, c)?,
            bias: None,
            c_in: c,
            c_out: self.c_out,
            k: self.k,
            stride: self.stride,
            dilation: self.dilation,
            depthwise: false,
        };
        part.forward(x)
    }
}

/// Selects every `stride`-th frame starting at `start`, `len` frames: `[N, C, T, V]`.
fn time_slice(x: &Tensor, start: usize, len: usize, stride: usize) -> Result<Tensor> {
    if stride == 1 {
        return x.narrow(2, start, len);
    }
    let (n, c, _t, v) = x.dims4()?;
    x.narrow(2, start, len * stride)?
        .reshape((n, c, len, stride, v))?
        .narrow(3, 0, 1)?
        .reshape((n, c, len, v))
}

impl TimeConv {
    /// The dilated conv: with taps `d` apart, frames `τ·d + p` only meet frames of the same
    /// phase `p`, so each phase goes through the undilated stride-1 conv (the GEMM op), the
    /// phases are interleaved back, and the stride keeps every `stride`-th frame, as PyTorch's
    /// output `⌈T / stride⌉` does.
    fn forward_dilated(&self, x: &Tensor) -> Result<Tensor> {
        let (n, c, t, v) = x.dims4()?;
        let d = self.dilation;
        let tp = t.div_ceil(d) * d;
        let xp = x.pad_with_zeros(2, 0, tp - t)?;
        let phases = xp
            .reshape((n, c, tp / d, d, v))?
            .permute((0, 3, 1, 2, 4))?
            .reshape((n * d, c, tp / d, v))?;
        let undilated = Self {
            dilation: 1,
            stride: 1,
            ..self.clone()
        };
        let y = undilated.forward(&phases)?;
        let co = self.c_out;
        let y = y
            .reshape((n, d, co, tp / d, v))?
            .permute((0, 2, 3, 1, 4))?
            .reshape((n, co, tp, v))?
            .narrow(2, 0, t)?;
        if self.stride == 1 {
            return Ok(y);
        }
        let t_out = t.div_ceil(self.stride);
        let y = y.pad_with_zeros(2, 0, t_out * self.stride - t)?;
        time_slice(&y, 0, t_out, self.stride)
    }
}

impl Module for TimeConv {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if self.dilation > 1 {
            return self.forward_dilated(x);
        }
        let (n, c, t, v) = x.dims4()?;
        if c != self.c_in {
            candle_core::bail!("conv expects {} input channels, got {c}", self.c_in)
        }
        let pad = (self.k - 1) / 2;
        let t_out = (t + 2 * pad - self.k) / self.stride + 1;
        let y = if self.depthwise {
            let xp = x.pad_with_zeros(2, pad, pad)?;
            let w = self.weight.reshape((c, self.k))?;
            sum_terms(
                (0..self.k).map(|j| {
                    xp.narrow(2, j, t)?
                        .broadcast_mul(&w.narrow(1, j, 1)?.reshape((1, c, 1, 1))?)
                }),
                "empty kernel",
            )?
        } else if super::ops::available(x) && self.k % 2 == 1 && t > 0 {
            // The bias is applied inside the op.
            return super::ops::time_conv(x, &self.weight, self.bias.as_ref(), self.stride);
        } else if self.k == 1 {
            // Frames past the end pad the last stride group, so that T need not divide by it.
            let xs = x.pad_with_zeros(2, 0, t_out * self.stride - t)?;
            let xs = time_slice(&xs, 0, t_out, self.stride)?;
            let w = self.weight.reshape((self.c_out, c))?;
            w.broadcast_matmul(&xs.reshape((n, c, t_out * v))?)?
                .reshape((n, self.c_out, t_out, v))?
        } else {
            // Stack the k time-shifted views along channels (index j·Cin + c) and do one GEMM.
            let extra = self.stride - 1;
            let xp = x.pad_with_zeros(2, pad, pad + extra)?;
            let views: Vec<Tensor> = (0..self.k)
                .map(|j| time_slice(&xp, j, t_out, self.stride))
                .collect::<Result<_>>()?;
            let stacked = Tensor::cat(&views, 1)?.reshape((n, self.k * c, t_out * v))?;
            let w = self
                .weight
                .squeeze(3)?
                .transpose(1, 2)?
                .contiguous()?
                .reshape((self.c_out, self.k * c))?;
            w.broadcast_matmul(&stacked)?
                .reshape((n, self.c_out, t_out, v))?
        };
        match &self.bias {
            Some(b) => y.broadcast_add(&b.reshape((1, self.c_out, 1, 1))?),
            None => Ok(y),
        }
    }
}

/// A conv spanning all `V` nodes (kernel `1 × V`): `[N, Cin, T, V] → [N, Cout, T]`.
#[derive(Debug, Clone)]
pub struct NodeConv {
    /// `[Cout, Cin, 1, V]`.
    weight: Tensor,
    bias: Option<Tensor>,
    c_out: usize,
}

impl NodeConv {
    /// A `(1, V)` conv `c_in → c_out`.
    pub fn new(c_in: usize, c_out: usize, v: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        let init = default_init(c_in * v);
        let weight = vb.get_with_hints((c_out, c_in, 1, v), names::WEIGHT, init)?;
        let bias = if bias {
            Some(vb.get_with_hints(c_out, names::BIAS, init)?)
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            c_out,
        })
    }
}

impl Module for NodeConv {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, c, t, v) = x.dims4()?;
        let xt = x.permute((0, 2, 1, 3))?.reshape((n, t, c * v))?;
        let w = self.weight.reshape((self.c_out, c * v))?;
        let y = xt.broadcast_matmul(&w.t()?)?.transpose(1, 2)?; // [N, Cout, T]
        match &self.bias {
            Some(b) => y.broadcast_add(&b.reshape((1, self.c_out, 1))?),
            None => Ok(y),
        }
    }
}

/// `conv → BN (→ ReLU)`, the PyTorch `Sequential(conv, bn, relu)` with names `0` and `1`.
#[derive(Debug, Clone)]
pub struct ConvBn {
    pub conv: TimeConv,
    pub bn: BatchNorm,
    relu: bool,
}

impl ConvBn {
    /// A `k × 1` conv without bias, then BN, then ReLU when `relu`.
    pub fn new(c_in: usize, c_out: usize, k: usize, relu: bool, vb: VarBuilder) -> Result<Self> {
        let conv = TimeConv::new(
            c_in,
            c_out,
            k,
            1,
            false,
            ConvInit::Default,
            vb.pp(names::SEQ_CONV),
        )?;
        let bn = BatchNorm::new(c_out, 1.0, vb.pp(names::SEQ_BN))?;
        Ok(Self { conv, bn, relu })
    }

    /// Forward in the given mode.
    pub fn forward_t(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        self.after_conv(&self.conv.forward(x)?, mode)
    }

    /// The BN (and ReLU) part, on a conv output computed by the caller.
    pub fn after_conv(&self, y: &Tensor, mode: Mode) -> Result<Tensor> {
        self.bn.forward_act(y, None, self.relu, mode)
    }
}

/// The sum of `terms` in order (an error names `what` when there are none): the taps of a
/// kernel, the subsets of a graph conv.
pub fn sum_terms(terms: impl IntoIterator<Item = Result<Tensor>>, what: &str) -> Result<Tensor> {
    let mut acc: Option<Tensor> = None;
    for t in terms {
        let t = t?;
        acc = Some(match acc {
            None => t,
            Some(a) => (a + t)?,
        });
    }
    acc.ok_or_else(|| candle_core::Error::Msg(what.to_string()))
}

/// Nearest-neighbour resize along time (dim 2): `src = floor(dst · T_in / T_out)`.
pub fn resize_t(x: &Tensor, t_out: usize) -> Result<Tensor> {
    let t_in = x.dim(2)?;
    if t_in == t_out {
        return Ok(x.clone());
    }
    let idx: Vec<u32> = (0..t_out).map(|d| (d * t_in / t_out) as u32).collect();
    let idx = Tensor::from_vec(idx, t_out, x.device())?;
    x.index_select(&idx, 2)
}

/// Logistic sigmoid (candle-nn's op, whose backward uses the result and so stays finite).
pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    candle_nn::ops::sigmoid(x)
}

/// Softmax along `dim`.
pub fn softmax(x: &Tensor, dim: usize) -> Result<Tensor> {
    candle_nn::ops::softmax(x, dim)
}

/// Mean over the last (node) axis.
pub fn node_mean(x: &Tensor) -> Result<Tensor> {
    x.mean(D::Minus1)
}

/// Number of scalar parameters in a list of variables.
pub fn count(vars: &[Var]) -> usize {
    vars.iter().map(|v| v.elem_count()).sum()
}

/// Float dtype the model runs in.
pub const DTYPE: DType = DType::F32;
