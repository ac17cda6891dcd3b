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

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

use super::gemm::{mm, rm, split_phases, take, View};
use super::{ClassifierKind, Config, DecoderKind, Model};
use crate::error::Error;
use crate::layout::Layout;

const BN_EPS: f64 = super::nn::BN_EPS;
/// Graph partition subsets.
const K_SUB: usize = 3;

/// Fills `rows` rows of length `n` (row stride `ld`) with the per-row bias.
fn fill_rows(dst: &mut [f32], ld: usize, n: usize, bias: &[f32]) {
    for (o, &b) in bias.iter().enumerate() {
        dst[o * ld..o * ld + n].fill(b);
    }
}

fn relu(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// Nearest resize along time of `[C, t_in, V]` into `[C, t_out, V]` (`src = ⌊d·t_in/t_out⌋`,
/// as [`super::nn::resize_t`]).
fn resize_into(src: &[f32], c: usize, t_in: usize, v: usize, t_out: usize, dst: &mut [f32]) {
    for ch in 0..c {
        for d in 0..t_out {
            let s = d * t_in / t_out;
            let so = (ch * t_in + s) * v;
            let dof = (ch * t_out + d) * v;
            dst[dof..dof + v].copy_from_slice(&src[so..so + v]);
        }
    }
}

/// Mean over the node axis: `[C, T, V] → [C, T]` written with row stride `ld`.
fn node_mean_into(src: &[f32], c: usize, t: usize, v: usize, dst: &mut [f32], ld: usize) {
    let inv = 1.0 / v as f32;
    for ch in 0..c {
        for tt in 0..t {
            let s = &src[(ch * t + tt) * v..(ch * t + tt + 1) * v];
            dst[ch * ld + tt] = s.iter().sum::<f32>() * inv;
        }
    }
}

/// Sets subnormal values to zero. Softmax weights of far-off frames underflow into the
/// subnormal range, and subnormal GEMM operands make the kernels several times slower (a
/// microcode assist per operation); the change to any output is below 1e-38 in absolute terms.
fn flush_denormals(x: &mut [f32]) {
    for v in x.iter_mut() {
        if v.abs() < f32::MIN_POSITIVE {
            *v = 0.0;
        }
    }
}

/// In-place softmax of a contiguous row, subnormal results flushed to zero (see
/// [`flush_denormals`]).
fn softmax_row(x: &mut [f32]) {
    let m = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut s = 0.0;
    for v in x.iter_mut() {
        *v = (*v - m).exp();
        s += *v;
    }
    let inv = 1.0 / s;
    for v in x.iter_mut() {
        *v *= inv;
        if *v < f32::MIN_POSITIVE {
            *v = 0.0;
        }
    }
}

// ------------------------------------------------------------------------------------------
// Folded layers

/// A dense map over channels with its BatchNorm folded in: `y = W x + b`, `W [cout, cin]`.
#[derive(Debug, Clone)]
struct Lin {
    w: Vec<f32>,
    b: Vec<f32>,
    cin: usize,
}

/// A `k × 1` conv with BN folded: taps `w[j]` are `[cout, cin]` blocks (`j`-major).
#[derive(Debug, Clone)]
struct TConv {
    w: Vec<f32>,
    b: Vec<f32>,
    cout: usize,
    cin: usize,
    k: usize,
}

impl TConv {
    /// `dst [cout, t_out, V] += Σ_j W_j[:, col_off..col_off+cin] · shift_j(src)` where `src`
    /// is given as its `s` time phases (phase `p` holds frames `p, p+s, …` as `[cin, len_p, V]`
    /// at `phases[p]`), so that output frame `to` reads input frame `s·to + j − pad`.
    #[allow(clippy::too_many_arguments)]
    fn accumulate(
        &self,
        par: Parallelism,
        col_off: usize,
        cin: usize,
        phases: &[(&[f32], usize)],
        v: usize,
        t_out: usize,
        dst: &mut [f32],
    ) {
        let s = phases.len() as isize;
        let pad = (self.k as isize - 1) / 2;
        let dld = t_out * v;
        for j in 0..self.k {
            let q = j as isize - pad;
            let (p, r) = (q.rem_euclid(s) as usize, q.div_euclid(s));
            let (src, len) = phases[p];
            // Output frames whose input frame `to + r` of phase p exists.
            let to0 = (-r).max(0) as usize;
            let to1 = (len as isize - r).min(t_out as isize).max(0) as usize;
            if to1 <= to0 {
                continue;
            }
            let n = (to1 - to0) * v;
            let ti0 = (to0 as isize + r) as usize;
            mm(
                par,
                (self.cout, n, cin),
                dst,
                rm(to0 * v, dld),
                true,
                &self.w,
                rm(j * self.cout * self.cin + col_off, self.cin),
                src,
                rm(ti0 * v, len * v),
            );
        }
    }
}

/// Fetches named parameters and folds BatchNorms.
struct Params<'a> {
    vars: &'a HashMap<String, Tensor>,
}

impl Params<'_> {
    fn get(&self, name: &str, shape: &[usize]) -> crate::Result<Vec<f32>> {
        let t = self
            .vars
            .get(name)
            .ok_or_else(|| Error::Config(format!("fast model: no parameter `{name}`")))?;
        if t.dims() != shape {
            return Err(Error::Config(format!(
                "fast model: `{name}` has shape {:?}, expected {shape:?}",
                t.dims()
            )));
        }
        Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
    }

    /// Eval-mode `(scale, shift)` of the BatchNorm at `prefix`.
    fn bn(&self, prefix: &str, c: usize) -> crate::Result<(Vec<f64>, Vec<f64>)> {
        let g = self.get(&format!("{prefix}.weight"), &[c])?;
        let b = self.get(&format!("{prefix}.bias"), &[c])?;
        let m = self.get(&format!("{prefix}.running_mean"), &[c])?;
        let v = self.get(&format!("{prefix}.running_var"), &[c])?;
        let scale: Vec<f64> = (0..c)
            .map(|i| g[i] as f64 / (v[i] as f64 + BN_EPS).sqrt())
            .collect();
        let shift = (0..c)
            .map(|i| b[i] as f64 - m[i] as f64 * scale[i])
            .collect();
        Ok((scale, shift))
    }

    /// A conv weight `[cout, cin, k, 1]` (or `[cout, cin, 1, 1]`), optional bias, followed by
    /// the BN at `bn`, folded into taps `[k][cout][cin]`.
    fn conv_bn(
        &self,
        conv: &str,
        bias: bool,
        bn: Option<&str>,
        (cout, cin, k): (usize, usize, usize),
    ) -> crate::Result<TConv> {
        let w = self.get(&format!("{conv}.weight"), &[cout, cin, k, 1])?;
        let b = if bias {
            self.get(&format!("{conv}.bias"), &[cout])?
        } else {
            vec![0.0; cout]
        };
        let (scale, shift) = match bn {
            Some(p) => self.bn(p, cout)?,
            None => (vec![1.0; cout], vec![0.0; cout]),
        };
        let mut taps = vec![0f32; k * cout * cin];
        for o in 0..cout {
            for c in 0..cin {
                for j in 0..k {
                    taps[(j * cout + o) * cin + c] =
                        (w[(o * cin + c) * k + j] as f64 * scale[o]) as f32;
                }
            }
        }
        let b = (0..cout)
            .map(|o| (b[o] as f64 * scale[o] + shift[o]) as f32)
            .collect();
        Ok(TConv {
            w: taps,
            b,
            cout,
            cin,
            k,
        })
    }

    fn lin_bn(
        &self,
        conv: &str,
        bias: bool,
        bn: Option<&str>,
        cout: usize,
        cin: usize,
    ) -> crate::Result<Lin> {
        let t = self.conv_bn(conv, bias, bn, (cout, cin, 1))?;
        Ok(Lin {
            w: t.w,
            b: t.b,
            cin,
        })
    }
}

// ------------------------------------------------------------------------------------------
// Encoder

#[derive(Debug, Clone)]
enum Res {
    None,
    Identity,
    Conv(Lin),
}

#[derive(Debug, Clone)]
struct Block {
    cin: usize,
    cout: usize,
    ce: usize,
    stride: usize,
    /// theta rows (`K·ce`) then phi rows, `[2·K·ce, cin]`.
    thph: Lin,
    /// Attention scale `s_k / (ce·T)` is applied per call (T varies); this is `s_k`.
    s: [f32; K_SUB],
    /// `A + PA`, `[K, V, V]`.
    apa: Vec<f32>,
    /// Graph conv `[cout, K·cin]` with BN folded (bias = scale·Σ_k b_k + shift, plus the down
    /// path's folded bias when there is one).
    gw: Lin,
    down: Option<Lin>,
    tcn: TConv,
    res: Res,
}

/// Scratch buffers of one block, shared by all blocks.
#[derive(Default)]
struct BlockWs {
    thph: Vec<f32>,
    att: Vec<f32>,
    xa: Vec<f32>,
    g: Vec<f32>,
    phase: Vec<f32>,
    xres: Vec<f32>,
}

impl Block {
    fn load(
        p: &Params,
        pre: &str,
        (cin, cout, stride): (usize, usize, usize),
        first: bool,
        a: &[f32],
        v: usize,
    ) -> crate::Result<Self> {
        let ce = cout / 4;
        let kc = K_SUB * ce;
        let th = p.lin_bn(&format!("{pre}.gcn.theta"), true, None, kc, cin)?;
        let ph = p.lin_bn(&format!("{pre}.gcn.phi"), true, None, kc, cin)?;
        let thph = Lin {
            w: [th.w, ph.w].concat(),
            b: [th.b, ph.b].concat(),
            cin,
        };
        let sv = p.get(&format!("{pre}.gcn.s"), &[K_SUB])?;
        let pa = p.get(&format!("{pre}.gcn.PA"), &[K_SUB, v, v])?;
        let apa = a.iter().zip(&pa).map(|(x, y)| x + y).collect();
        let w = p.get(&format!("{pre}.gcn.w"), &[cout, K_SUB * cin, 1, 1])?;
        let bk = p.get(&format!("{pre}.gcn.b"), &[K_SUB, cout])?;
        let (scale, shift) = p.bn(&format!("{pre}.gcn.bn"), cout)?;
        let mut gwv = vec![0f32; cout * K_SUB * cin];
        let mut gb = vec![0f32; cout];
        for o in 0..cout {
            for i in 0..K_SUB * cin {
                gwv[o * K_SUB * cin + i] = (w[o * K_SUB * cin + i] as f64 * scale[o]) as f32;
            }
            let bsum: f64 = (0..K_SUB).map(|k| bk[k * cout + o] as f64).sum();
            gb[o] = (bsum * scale[o] + shift[o]) as f32;
        }
        let down = if cin != cout {
            let d = p.lin_bn(
                &format!("{pre}.gcn.down.0"),
                true,
                Some(&format!("{pre}.gcn.down.1")),
                cout,
                cin,
            )?;
            for o in 0..cout {
                gb[o] += d.b[o];
            }
            Some(d)
        } else {
            None
        };
        let gw = Lin {
            w: gwv,
            b: gb,
            cin: K_SUB * cin,
        };
        let mut tcn = p.conv_bn(
            &format!("{pre}.tcn.conv"),
            true,
            Some(&format!("{pre}.tcn.bn")),
            (cout, cout, 9),
        )?;
        let res = if first {
            Res::None
        } else if cin == cout && stride == 1 {
            Res::Identity
        } else {
            let r = p.lin_bn(
                &format!("{pre}.res.conv"),
                true,
                Some(&format!("{pre}.res.bn")),
                cout,
                cin,
            )?;
            for o in 0..cout {
                tcn.b[o] += r.b[o];
            }
            Res::Conv(r)
        };
        Ok(Self {
            cin,
            cout,
            ce,
            stride,
            thph,
            s: [sv[0], sv[1], sv[2]],
            apa,
            gw,
            down,
            tcn,
            res,
        })
    }

    /// `x [cin, t, v]` → `out [cout, t_out, v]`.
    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        par: Parallelism,
        x: &[f32],
        t: usize,
        v: usize,
        ws: &mut BlockWs,
        out: &mut Vec<f32>,
    ) -> usize {
        let (cin, cout, ce) = (self.cin, self.cout, self.ce);
        let tv = t * v;
        let kc = K_SUB * ce;
        // theta and phi in one GEMM.
        let thph = take(&mut ws.thph, 2 * kc * tv);
        fill_rows(thph, tv, tv, &self.thph.b);
        mm(
            par,
            (2 * kc, tv, cin),
            thph,
            rm(0, tv),
            true,
            &self.thph.w,
            rm(0, cin),
            x,
            rm(0, tv),
        );
        // att_k[u, w] = Σ_{e,t} theta_k[e, t, u] phi_k[e, t, w]: Theta_k is [ce·T, V] as stored.
        let att = take(&mut ws.att, K_SUB * v * v);
        for k in 0..K_SUB {
            mm(
                par,
                (v, v, ce * t),
                att,
                rm(k * v * v, v),
                false,
                thph,
                View {
                    off: k * ce * tv,
                    rs: 1,
                    cs: v,
                },
                thph,
                rm((kc + k * ce) * tv, v),
            );
        }
        let norm = 1.0 / (ce * t) as f32;
        for k in 0..K_SUB {
            let sc = self.s[k] * norm;
            for i in k * v * v..(k + 1) * v * v {
                att[i] = 1.0 / (1.0 + (-(att[i] * sc)).exp()) + self.apa[i];
            }
        }
        // xa[k] = x [cin·T, V] · adj_k, subset-major: [K, cin, T, V].
        let xa = take(&mut ws.xa, K_SUB * cin * tv);
        for k in 0..K_SUB {
            mm(
                par,
                (cin * t, v, v),
                xa,
                rm(k * cin * tv, v),
                false,
                x,
                rm(0, v),
                att,
                rm(k * v * v, v),
            );
        }
        let g = take(&mut ws.g, cout * tv);
        fill_rows(g, tv, tv, &self.gw.b);
        mm(
            par,
            (cout, tv, K_SUB * cin),
            g,
            rm(0, tv),
            true,
            &self.gw.w,
            rm(0, K_SUB * cin),
            xa,
            rm(0, tv),
        );
        match &self.down {
            Some(d) => mm(
                par,
                (cout, tv, cin),
                g,
                rm(0, tv),
                true,
                &d.w,
                rm(0, cin),
                x,
                rm(0, tv),
            ),
            None => {
                for (a, b) in g.iter_mut().zip(&x[..cout * tv]) {
                    *a += b;
                }
            }
        }
        relu(g);
        // Temporal conv (with the residual's bias already in tcn.b).
        let s = self.stride;
        let t_out = (t - 1) / s + 1;
        let tov = t_out * v;
        let out = take(out, cout * tov);
        fill_rows(out, tov, tov, &self.tcn.b);
        if s == 1 {
            self.tcn.accumulate(par, 0, cout, &[(g, t)], v, t_out, out);
        } else {
            let ph = split_phases(g, cout, t, v, s, &mut ws.phase);
            let views: Vec<(&[f32], usize)> = ph
                .iter()
                .map(|&(o, l)| (&ws.phase[o..o + cout * l * v], l))
                .collect();
            self.tcn.accumulate(par, 0, cout, &views, v, t_out, out);
        }
        match &self.res {
            Res::None => {}
            Res::Identity => {
                for (a, b) in out.iter_mut().zip(&x[..cout * tov]) {
                    *a += b;
                }
            }
            Res::Conv(r) => {
                if s == 1 {
                    mm(
                        par,
                        (cout, tov, cin),
                        out,
                        rm(0, tov),
                        true,
                        &r.w,
                        rm(0, cin),
                        x,
                        rm(0, tv),
                    );
                } else {
                    // Frames 0, s, 2s, … of x.
                    let xr = take(&mut ws.xres, cin * tov);
                    for ch in 0..cin {
                        for i in 0..t_out {
                            let so = (ch * t + i * s) * v;
                            xr[(ch * t_out + i) * v..(ch * t_out + i + 1) * v]
                                .copy_from_slice(&x[so..so + v]);
                        }
                    }
                    mm(
                        par,
                        (cout, tov, cin),
                        out,
                        rm(0, tov),
                        true,
                        &r.w,
                        rm(0, cin),
                        xr,
                        rm(0, tov),
                    );
                }
            }
        }
        relu(out);
        t_out
    }
}

// ------------------------------------------------------------------------------------------
// Decoders

#[derive(Debug, Clone)]
struct FastTeu {
    /// conv_a rows then conv_b rows, `[2c, Σw]`.
    ab: Lin,
    d: Lin,
    dt: Lin,
    c: usize,
}

#[derive(Debug, Clone)]
struct FastJpu {
    proj: Vec<TConv>,
    /// Depthwise 3-tap weights `[C, 3]` with dw_bn folded, and their bias.
    dw: Vec<(Vec<f32>, Vec<f32>)>,
    pw: Vec<Lin>,
    width: usize,
}

#[derive(Debug, Clone)]
enum FastDec {
    Teu(FastTeu),
    Jpu(FastJpu),
}

#[derive(Debug, Clone)]
struct FastTpp {
    /// Per bin: `[c_out, C·V]` (node conv, BN folded).
    branches: Vec<Lin>,
    fuse: TConv,
    bins: [usize; 4],
    c_in: usize,
    c_out: usize,
}

#[derive(Debug, Clone)]
enum FastCls {
    /// `[K, C·V]` (index `c·V + v`) and bias.
    Joint(Lin),
    /// `[K, C]` and bias, on the node mean.
    Mean(Lin),
}

/// Decoder, TPP and head scratch.
#[derive(Default)]
struct DecWs {
    id: Vec<f32>,
    ab: Vec<f32>,
    cmap: Vec<f32>,
    z7: Vec<f32>,
    z10: Vec<f32>,
    cvec: Vec<f32>,
    dt: Vec<f32>,
    s: Vec<f32>,
    ov: Vec<f32>,
    e: Vec<f32>,
    p7: Vec<f32>,
    p10: Vec<f32>,
    f: Vec<f32>,
    dwo: Vec<f32>,
    pooled: Vec<f32>,
    pb: Vec<f32>,
    pt: Vec<f32>,
    q: Vec<f32>,
    h: Vec<f32>,
    hm: Vec<f32>,
}

/// Encoder taps of one sample: `(buffer, channels, frames)`.
struct TapsRef<'a> {
    g4: (&'a [f32], usize, usize),
    g7: (&'a [f32], usize, usize),
    g10: (&'a [f32], usize, usize),
}

impl FastTeu {
    fn load(p: &Params, w: [usize; 3], c: usize) -> crate::Result<Self> {
        let cin: usize = w.iter().sum();
        let a = p.lin_bn("decoder.conv_a.0", false, Some("decoder.conv_a.1"), c, cin)?;
        let b = p.lin_bn("decoder.conv_b.0", false, Some("decoder.conv_b.1"), c, cin)?;
        let ab = Lin {
            w: [a.w, b.w].concat(),
            b: [a.b, b.b].concat(),
            cin,
        };
        let d = p.lin_bn("decoder.conv_d.0", false, Some("decoder.conv_d.1"), c, cin)?;
        let dt = p.lin_bn("decoder.conv_dt.0", false, Some("decoder.conv_dt.1"), c, c)?;
        Ok(Self { ab, d, dt, c })
    }

    /// Taps → `E = [O; D]` `[2c, T, V]` in `ws.e`.
    fn forward(&self, par: Parallelism, threads: usize, taps: &TapsRef, v: usize, ws: &mut DecWs) {
        let c = self.c;
        let (g4, w0, t) = taps.g4;
        let (g7, w1, t7) = taps.g7;
        let (g10, w2, tq) = taps.g10;
        let cin = self.ab.cin;
        let qv = tq * v;
        let tv = t * v;
        // I_d's first two blocks are frame picks of G4 and G7; G10 is read in place.
        let id = take(&mut ws.id, (w0 + w1) * qv);
        resize_into(g4, w0, t, v, tq, &mut id[..w0 * qv]);
        resize_into(g7, w1, t7, v, tq, &mut id[w0 * qv..]);
        let ab = take(&mut ws.ab, 2 * c * qv);
        fill_rows(ab, qv, qv, &self.ab.b);
        mm(
            par,
            (2 * c, qv, w0 + w1),
            ab,
            rm(0, qv),
            true,
            &self.ab.w,
            rm(0, cin),
            id,
            rm(0, qv),
        );
        mm(
            par,
            (2 * c, qv, w2),
            ab,
            rm(0, qv),
            true,
            &self.ab.w,
            rm(w0 + w1, cin),
            g10,
            rm(0, qv),
        );
        // cmap = softmax_t(A) ⊙ B, per channel and node.
        let cmap = take(&mut ws.cmap, c * qv);
        let mut col = vec![0f32; tq];
        for e in 0..c {
            for n in 0..v {
                for d in 0..tq {
                    col[d] = ab[e * qv + d * v + n];
                }
                softmax_row(&mut col);
                for d in 0..tq {
                    let val = col[d] * ab[(c + e) * qv + d * v + n];
                    // Subnormal products would slow the attention GEMMs (see `flush_denormals`).
                    cmap[e * qv + d * v + n] = if val.abs() < f32::MIN_POSITIVE {
                        0.0
                    } else {
                        val
                    };
                }
            }
        }
        // D = W4·G4 + up(W7·G7) + up(W10·G10) + b, into the lower half of E.
        let e_buf = take(&mut ws.e, 2 * c * tv);
        let (o_part, d_part) = e_buf.split_at_mut(c * tv);
        fill_rows(d_part, tv, tv, &self.d.b);
        mm(
            par,
            (c, tv, w0),
            d_part,
            rm(0, tv),
            true,
            &self.d.w,
            rm(0, cin),
            g4,
            rm(0, tv),
        );
        let z7 = take(&mut ws.z7, c * t7 * v);
        mm(
            par,
            (c, t7 * v, w1),
            z7,
            rm(0, t7 * v),
            false,
            &self.d.w,
            rm(w0, cin),
            g7,
            rm(0, t7 * v),
        );
        let z10 = take(&mut ws.z10, c * qv);
        mm(
            par,
            (c, qv, w2),
            z10,
            rm(0, qv),
            false,
            &self.d.w,
            rm(w0 + w1, cin),
            g10,
            rm(0, qv),
        );
        for e in 0..c {
            for tt in 0..t {
                let s7 = tt * t7 / t;
                let s10 = tt * tq / t;
                let dr = &mut d_part[e * tv + tt * v..e * tv + (tt + 1) * v];
                let r7 = &z7[(e * t7 + s7) * v..(e * t7 + s7 + 1) * v];
                let r10 = &z10[(e * tq + s10) * v..(e * tq + s10 + 1) * v];
                for n in 0..v {
                    dr[n] += r7[n] + r10[n];
                }
            }
        }
        // D~ = W_dt·(D + mean_t B) + b = W_dt·D + (W_dt·mean_t B + b) per node.
        let cvec = take(&mut ws.cvec, 2 * c * v);
        let (mb, cv) = cvec.split_at_mut(c * v);
        let inv_q = 1.0 / tq as f32;
        for e in 0..c {
            for n in 0..v {
                mb[e * v + n] = (0..tq).map(|d| ab[(c + e) * qv + d * v + n]).sum::<f32>() * inv_q;
            }
        }
        fill_rows(cv, v, v, &self.dt.b);
        mm(
            Parallelism::None,
            (c, v, c),
            cv,
            rm(0, v),
            true,
            &self.dt.w,
            rm(0, c),
            mb,
            rm(0, v),
        );
        let dt = take(&mut ws.dt, c * tv);
        for e in 0..c {
            for tt in 0..t {
                dt[e * tv + tt * v..e * tv + (tt + 1) * v].copy_from_slice(&cv[e * v..(e + 1) * v]);
            }
        }
        mm(
            par,
            (c, tv, c),
            dt,
            rm(0, tv),
            true,
            &self.dt.w,
            rm(0, c),
            d_part,
            rm(0, tv),
        );
        // Per-node cross-attention, nodes in parallel; O_v [T, c] lands in ws.ov.
        let scale = 1.0 / (c as f32).sqrt();
        let sbuf = take(&mut ws.s, v * t * tq);
        let ov = take(&mut ws.ov, v * t * c);
        let (dt, cmap) = (&*dt, &*cmap);
        let node = |n: usize, s: &mut [f32], o: &mut [f32]| {
            mm(
                Parallelism::None,
                (t, tq, c),
                s,
                rm(0, tq),
                false,
                dt,
                View {
                    off: n,
                    rs: v,
                    cs: tv,
                },
                cmap,
                View {
                    off: n,
                    rs: qv,
                    cs: v,
                },
            );
            for row in s.chunks_mut(tq) {
                for x in row.iter_mut() {
                    *x *= scale;
                }
                softmax_row(row);
            }
            mm(
                Parallelism::None,
                (t, c, tq),
                o,
                rm(0, c),
                false,
                s,
                rm(0, tq),
                cmap,
                View {
                    off: n,
                    rs: v,
                    cs: qv,
                },
            );
        };
        if threads > 1 {
            sbuf.par_chunks_mut(t * tq)
                .zip(ov.par_chunks_mut(t * c))
                .enumerate()
                .for_each(|(n, (s, o))| node(n, s, o));
        } else {
            for (n, (s, o)) in sbuf
                .chunks_mut(t * tq)
                .zip(ov.chunks_mut(t * c))
                .enumerate()
            {
                node(n, s, o);
            }
        }
        for n in 0..v {
            for tt in 0..t {
                let src = &ov[(n * t + tt) * c..(n * t + tt + 1) * c];
                for e in 0..c {
                    o_part[e * tv + tt * v + n] = src[e];
                }
            }
        }
    }
}

impl FastJpu {
    fn load(p: &Params, w: [usize; 3], width: usize) -> crate::Result<Self> {
        let proj = (0..3)
            .map(|i| {
                p.conv_bn(
                    &format!("decoder.proj.{i}.0"),
                    false,
                    Some(&format!("decoder.proj.{i}.1")),
                    (width, w[i], 3),
                )
            })
            .collect::<crate::Result<Vec<_>>>()?;
        let cf = 3 * width;
        let mut dw = Vec::new();
        let mut pw = Vec::new();
        for i in 0..4 {
            let raw = p.get(&format!("decoder.sep.{i}.dw.weight"), &[cf, 1, 3, 1])?;
            let (sc, sh) = p.bn(&format!("decoder.sep.{i}.dw_bn"), cf)?;
            let wf = (0..cf * 3)
                .map(|j| (raw[j] as f64 * sc[j / 3]) as f32)
                .collect();
            let bf = sh.iter().map(|&x| x as f32).collect();
            dw.push((wf, bf));
            pw.push(p.lin_bn(
                &format!("decoder.sep.{i}.pw"),
                false,
                Some(&format!("decoder.sep.{i}.bn")),
                width,
                cf,
            )?);
        }
        Ok(Self {
            proj,
            dw,
            pw,
            width,
        })
    }

    /// Taps → `[4w, T, V]` in `ws.e`.
    fn forward(&self, par: Parallelism, taps: &TapsRef, v: usize, ws: &mut DecWs) {
        let w = self.width;
        let (g4, w0, t) = taps.g4;
        let (g7, w1, t7) = taps.g7;
        let (g10, w2, tq) = taps.g10;
        let tv = t * v;
        let cf = 3 * w;
        let f = take(&mut ws.f, cf * tv);
        // f = [up(P10), up(P7), P4].
        {
            let p4 = &mut f[2 * w * tv..];
            fill_rows(p4, tv, tv, &self.proj[0].b);
            self.proj[0].accumulate(par, 0, w0, &[(g4, t)], v, t, p4);
            relu(p4);
        }
        for (i, (g, cin, tt, buf)) in [
            (1usize, (g7, w1, t7, &mut ws.p7)),
            (2, (g10, w2, tq, &mut ws.p10)),
        ] {
            let pb = take(buf, w * tt * v);
            fill_rows(pb, tt * v, tt * v, &self.proj[i].b);
            self.proj[i].accumulate(par, 0, cin, &[(g, tt)], v, tt, pb);
            relu(pb);
            let row = if i == 2 { 0 } else { w };
            resize_into(pb, w, tt, v, t, &mut f[row * tv..(row + w) * tv]);
        }
        let e = take(&mut ws.e, 4 * w * tv);
        let dwo = take(&mut ws.dwo, cf * tv);
        for (i, ((dww, dwb), pw)) in self.dw.iter().zip(&self.pw).enumerate() {
            for ch in 0..cf {
                let src = &f[ch * tv..(ch + 1) * tv];
                let dst = &mut dwo[ch * tv..(ch + 1) * tv];
                let (k0, k1, k2) = (dww[ch * 3], dww[ch * 3 + 1], dww[ch * 3 + 2]);
                dst.fill(dwb[ch]);
                for tt in 0..t {
                    let d = &mut dst[tt * v..(tt + 1) * v];
                    let mid = &src[tt * v..(tt + 1) * v];
                    for n in 0..v {
                        d[n] += k1 * mid[n];
                    }
                    if tt > 0 {
                        let prev = &src[(tt - 1) * v..tt * v];
                        for n in 0..v {
                            d[n] += k0 * prev[n];
                        }
                    }
                    if tt + 1 < t {
                        let next = &src[(tt + 1) * v..(tt + 2) * v];
                        for n in 0..v {
                            d[n] += k2 * next[n];
                        }
                    }
                }
            }
            let out = &mut e[i * w * tv..(i + 1) * w * tv];
            fill_rows(out, tv, tv, &pw.b);
            mm(
                par,
                (w, tv, cf),
                out,
                rm(0, tv),
                true,
                &pw.w,
                rm(0, cf),
                dwo,
                rm(0, tv),
            );
            relu(out);
        }
    }
}

impl FastTpp {
    fn load(p: &Params, c_in: usize, v: usize) -> crate::Result<Self> {
        let bins = [1, 2, 3, 6];
        let c_out = c_in / 4;
        let branches = (0..4)
            .map(|i| {
                let w = p.get(&format!("tpp.branches.{i}.0.weight"), &[c_out, c_in, 1, v])?;
                let (sc, sh) = p.bn(&format!("tpp.branches.{i}.1"), c_out)?;
                let w = (0..c_out * c_in * v)
                    .map(|j| (w[j] as f64 * sc[j / (c_in * v)]) as f32)
                    .collect();
                Ok(Lin {
                    w,
                    b: sh.iter().map(|&x| x as f32).collect(),
                    cin: c_in * v,
                })
            })
            .collect::<crate::Result<Vec<_>>>()?;
        let fuse = p.conv_bn(
            "tpp.fuse.0",
            false,
            Some("tpp.fuse.1"),
            (c_out, c_in + 4 * c_out, 3),
        )?;
        Ok(Self {
            branches,
            fuse,
            bins,
            c_in,
            c_out,
        })
    }

    /// `ws.e [C, T, V]` → `ws.h [C/4, T, V]`.
    fn forward(&self, par: Parallelism, t: usize, v: usize, ws: &mut DecWs) {
        let (c, co) = (self.c_in, self.c_out);
        let tv = t * v;
        flush_denormals(&mut ws.e[..c * tv]);
        let e = &ws.e[..c * tv];
        // Pooled maps laid out [C·V, b] so that the node conv is one GEMM.
        let nb: usize = self.bins.iter().sum();
        let pt = take(&mut ws.pt, 4 * co * t);
        let pooled = take(&mut ws.pooled, c * v * 6);
        let pb = take(&mut ws.pb, co * 6);
        let mut row0 = 0;
        for (bi, (&b, br)) in self.bins.iter().zip(&self.branches).enumerate() {
            let mut acc = vec![0f32; v];
            for ch in 0..c {
                let ech = &e[ch * tv..(ch + 1) * tv];
                for i in 0..b {
                    let start = i * t / b;
                    let end = ((i + 1) * t).div_ceil(b);
                    acc.fill(0.0);
                    for row in ech[start * v..end * v].chunks_exact(v) {
                        for (a, x) in acc.iter_mut().zip(row) {
                            *a += x;
                        }
                    }
                    let inv = 1.0 / (end - start) as f32;
                    for (n, a) in acc.iter().enumerate() {
                        pooled[(ch * v + n) * b + i] = a * inv;
                    }
                }
            }
            fill_rows(pb, b, b, &br.b);
            mm(
                Parallelism::None,
                (co, b, c * v),
                pb,
                rm(0, b),
                true,
                &br.w,
                rm(0, c * v),
                pooled,
                rm(0, b),
            );
            relu(&mut pb[..co * b]);
            // Nearest upsampling to T of this branch: rows bi·co.. of P [4co, T].
            for o in 0..co {
                for tt in 0..t {
                    pt[(bi * co + o) * t + tt] = pb[o * b + tt * b / t];
                }
            }
            row0 += b;
        }
        debug_assert_eq!(row0, nb);

        // Fusion conv: full 3-tap conv on E, and on P over time only (constant over nodes).
        let q = take(&mut ws.q, co * t);
        q.fill(0.0);
        self.fuse
            .accumulate(Parallelism::None, c, 4 * co, &[(pt, t)], 1, t, q);
        let h = take(&mut ws.h, co * tv);
        for o in 0..co {
            for tt in 0..t {
                h[o * tv + tt * v..o * tv + (tt + 1) * v].fill(q[o * t + tt] + self.fuse.b[o]);
            }
        }

        self.fuse.accumulate(par, 0, c, &[(e, t)], v, t, h);
        relu(h);
    }
}

// ------------------------------------------------------------------------------------------
// The model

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
    /// Builds the fast path from a model's current parameters.
    pub fn from_model(m: &Model) -> crate::Result<Self> {
        let vars: HashMap<String, Tensor> = m
            .named_vars()
            .into_iter()
            .map(|(k, v)| (k, v.as_tensor().clone()))
            .collect();
        Self::from_named(m.net.config(), &vars)
    }

    /// Builds the fast path from named parameters (the model's variable names, as in a
    /// checkpoint) and a configuration.
    pub fn from_named(cfg: &Config, vars: &HashMap<String, Tensor>) -> crate::Result<Self> {
        cfg.validate()?;
        let layout = Layout::by_name(&cfg.layout)?;
        let v = layout.num_nodes();
        let a = layout.partition();
        let p = Params { vars };
        let cin = cfg.in_channels;
        let (mut sc, mut sh) = p.bn("encoder.data_bn", cin * v)?;
        super::input_norm::pin_untrained(
            &mut sc,
            &mut sh,
            &p.get("encoder.data_bn.running_var", &[cin * v])?,
            &p.get("encoder.data_bn.bias", &[cin * v])?,
        );
        let data_bn = (
            sc.iter().map(|&x| x as f32).collect(),
            sh.iter().map(|&x| x as f32).collect(),
        );
        let blocks = super::encoder::block_spec(cin, cfg.encoder_widths)
            .into_iter()
            .enumerate()
            .map(|(i, spec)| Block::load(&p, &format!("encoder.blocks.{i}"), spec, i == 0, &a, v))
            .collect::<crate::Result<Vec<_>>>()?;
        let w = cfg.encoder_widths;
        let dec = match cfg.decoder {
            DecoderKind::Teu => FastDec::Teu(FastTeu::load(&p, w, cfg.teu_width)?),
            DecoderKind::Pgcn => FastDec::Jpu(FastJpu::load(&p, w, cfg.jpu_width)?),
        };
        let cd = cfg.feat_dim();
        let tpp = FastTpp::load(&p, cd, v)?;
        let ch = tpp.c_out;
        let k = cfg.num_classes();
        let cls = match cfg.classifier_kind() {
            ClassifierKind::Joint => {
                let w = p.get("cls.weight", &[k, ch, 1, v])?;
                FastCls::Joint(Lin {
                    w,
                    b: p.get("cls.bias", &[k])?,
                    cin: ch * v,
                })
            }
            ClassifierKind::Mean1x1 => {
                let w = p.get("cls.weight", &[k, ch, 1])?;
                FastCls::Mean(Lin {
                    w,
                    b: p.get("cls.bias", &[k])?,
                    cin: ch,
                })
            }
        };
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

    fn run(&self, x: &Tensor, mut prof: Option<&mut StageTimes>) -> crate::Result<FastOutput> {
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
                            xs[(ci * t + tt) * v + nd]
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
            match &self.cls {
                FastCls::Mean(l) => {
                    fill_rows(&mut lg, tp, tp, &l.b);
                    mm(
                        Parallelism::None,
                        (kc, tp, ch),
                        &mut lg,
                        rm(0, tp),
                        true,
                        &l.w,
                        rm(0, ch),
                        hm,
                        rm(0, tp),
                    );
                }
                FastCls::Joint(l) => {
                    fill_rows(&mut lg, tp, tp, &l.b);
                    for ci in 0..ch {
                        mm(
                            Parallelism::None,
                            (kc, tp, v),
                            &mut lg,
                            rm(0, tp),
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
        let dev = Device::Cpu;
        Ok(FastOutput {
            logits: Tensor::from_vec(logits, (n, kc, t), &dev)?,
            feat: Tensor::from_vec(feat, (n, cd, t), &dev)?,
            feat_head: Tensor::from_vec(feat_head, (n, ch, t), &dev)?,
        })
    }
}
