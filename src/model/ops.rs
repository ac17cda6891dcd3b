//! The model's hot ops as candle custom ops with an explicit backward, computed with the GEMM
//! primitives of [`super::gemm`] on the CPU.
//!
//! candle's own autograd expresses a `k × 1` conv as a concatenation of `k` shifted views and a
//! broadcast matmul, a graph aggregation as a chain of permutes, copies and batched matmuls, and
//! a training-mode BatchNorm as about a dozen broadcast ops; each of those ops allocates its
//! result and, in the backward pass, a zero gradient plus an add. The ops here do each of these
//! steps in one pass over the `[N, C, T, V]` maps, forward and backward, with the work
//! parallelised over the batch (or over channels) on the rayon pool:
//! - [`time_conv`]: a `k × 1` conv with zero padding `(k−1)/2` and a time stride, optional bias;
//! - [`graph_conv`]: the adaptive graph conv's aggregation `x · adj_k` fused with the 1×1 conv
//!   over the stacked subsets;
//! - [`graph_attention`]: the adaptive graph conv's attention logits `θ_kᵀ φ_k`;
//! - [`batch_norm_train`]: training-mode BatchNorm (batch statistics, biased variance), which
//!   also hands back the batch statistics for the running averages.
//!
//! They run on CPU `f32` tensors only; [`available`] says whether a tensor qualifies, and the
//! layers fall back to plain candle ops otherwise (other devices, other dtypes).

use std::sync::{Arc, Mutex};

use candle_core::{
    bail, CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Storage, Tensor,
};
use gemm::Parallelism;
use rayon::prelude::*;

use super::gemm::{mm, rm, split_phases, View};

/// Whether the custom ops can run on `x` (a CPU `f32` tensor).
pub fn available(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == DType::F32
}

/// The contiguous `f32` slice behind a custom op's argument.
fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let v = match s {
        CpuStorage::F32(v) => v,
        _ => bail!("{what}: expected an f32 tensor"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("{what}: expected a contiguous tensor"),
    }
}

/// Runs `f` on the contiguous `f32` data of a CPU tensor (copied first when strided).
fn with_data<R>(t: &Tensor, what: &str, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (st, l) = t.storage_and_layout();
    match &*st {
        Storage::Cpu(s) => f(slice(s, l, what)?),
        _ => bail!("{what}: expected a CPU tensor"),
    }
}

/// Like [`with_data`] for two tensors.
fn with_data2<R>(
    a: &Tensor,
    b: &Tensor,
    what: &str,
    f: impl FnOnce(&[f32], &[f32]) -> Result<R>,
) -> Result<R> {
    with_data(a, what, |a| with_data(b, what, |b| f(a, b)))
}

/// Like [`with_data`] for three tensors.
fn with_data3<R>(
    a: &Tensor,
    b: &Tensor,
    c: &Tensor,
    what: &str,
    f: impl FnOnce(&[f32], &[f32], &[f32]) -> Result<R>,
) -> Result<R> {
    with_data(a, what, |a| with_data2(b, c, what, |b, c| f(a, b, c)))
}

/// Threads of the rayon pool the ops run on.
fn threads() -> usize {
    rayon::current_num_threads().max(1)
}

/// GEMM parallelism for a loop over `n` independent samples: the samples are spread over the
/// pool when there are enough of them, otherwise each GEMM uses the pool itself.
fn inner_par(n: usize) -> Parallelism {
    let t = threads();
    if n >= t || t == 1 {
        Parallelism::None
    } else {
        Parallelism::Rayon(t)
    }
}

/// Splits `0..n` into at most `threads()` contiguous groups.
fn groups(n: usize) -> Vec<std::ops::Range<usize>> {
    let g = threads().min(n).max(1);
    let per = n.div_ceil(g);
    (0..g)
        .map(|i| (i * per).min(n)..((i + 1) * per).min(n))
        .filter(|r| !r.is_empty())
        .collect()
}

/// Runs `f(sample, out_chunk)` over `n` samples whose outputs are consecutive chunks of `out`.
fn per_sample(out: &mut [f32], n: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    if n == 0 {
        return;
    }
    let len = out.len() / n;
    out.par_chunks_mut(len.max(1))
        .enumerate()
        .for_each(|(i, o)| f(i, o));
}

/// Sums, over groups of samples run in parallel, the `len`-element partial results that
/// `f(samples, acc)` accumulates (a weight gradient is a sum over the batch).
fn reduce_samples(
    n: usize,
    len: usize,
    f: impl Fn(std::ops::Range<usize>, &mut [f32]) + Sync,
) -> Vec<f32> {
    let parts: Vec<Vec<f32>> = groups(n)
        .into_par_iter()
        .map(|r| {
            let mut acc = vec![0f32; len];
            f(r, &mut acc);
            acc
        })
        .collect();
    sum_parts(parts, len)
}

/// [`reduce_samples`] for a pass that also writes per-sample outputs: sample `i` owns
/// `a[i·a_per..]` and `b[i·b_per..]`, handed to `f` group by group with the group's samples.
fn reduce_samples_into(
    n: usize,
    len: usize,
    (a, a_per): (&mut [f32], usize),
    (b, b_per): (&mut [f32], usize),
    f: impl Fn(std::ops::Range<usize>, &mut [f32], &mut [f32], &mut [f32]) + Sync,
) -> Vec<f32> {
    let gs = groups(n);
    let per = gs.first().map_or(1, |r| r.len()).max(1);
    let parts: Vec<Vec<f32>> = gs
        .into_par_iter()
        .zip(a.par_chunks_mut((per * a_per).max(1)))
        .zip(b.par_chunks_mut((per * b_per).max(1)))
        .map(|((r, ac), bc)| {
            let mut acc = vec![0f32; len];
            f(r, ac, bc, &mut acc);
            acc
        })
        .collect();
    sum_parts(parts, len)
}

fn sum_parts(parts: Vec<Vec<f32>>, len: usize) -> Vec<f32> {
    let mut it = parts.into_iter();
    let mut total = it.next().unwrap_or_else(|| vec![0f32; len]);
    for p in it {
        for (a, b) in total.iter_mut().zip(p) {
            *a += b;
        }
    }
    total
}

// ------------------------------------------------------------------------------------------
// k × 1 conv over time

/// Shapes of one [`time_conv`].
#[derive(Debug, Clone, Copy)]
struct ConvGeom {
    n: usize,
    cin: usize,
    cout: usize,
    t: usize,
    v: usize,
    k: usize,
    s: usize,
    pad: usize,
    tout: usize,
}

impl ConvGeom {
    fn new(x: &[usize], w: &[usize], stride: usize) -> Result<Self> {
        let (&[n, cin, t, v], &[cout, wcin, k, 1]) = (x, w) else {
            bail!("time_conv: expected x [N, C, T, V] and w [Cout, Cin, k, 1], got {x:?} and {w:?}")
        };
        if wcin != cin || k % 2 == 0 || stride == 0 || t == 0 {
            bail!("time_conv: x {x:?} does not fit w {w:?} (odd k, stride {stride})")
        }
        let pad = (k - 1) / 2;
        let tout = (t + 2 * pad - k) / stride + 1;
        Ok(Self {
            n,
            cin,
            cout,
            t,
            v,
            k,
            s: stride,
            pad,
            tout,
        })
    }

    /// For tap `j`: the input phase, the phase-frame offset `d` (output frame `o` reads phase
    /// frame `o + d`) and the output frames `o0..o1` that read inside the input.
    fn tap(&self, j: usize, phases: &[(usize, usize)]) -> (usize, isize, usize, usize) {
        let q = j as isize - self.pad as isize;
        let s = self.s as isize;
        let p = q.rem_euclid(s) as usize;
        let d = q.div_euclid(s);
        let len = phases[p].1 as isize;
        let o0 = (-d).max(0) as usize;
        let o1 = (len - d).clamp(0, self.tout as isize) as usize;
        (p, d, o0, o1.max(o0))
    }

    /// Taps in the order the forward accumulates them: the centre tap first (it covers every
    /// output frame, so it initialises the output), then the others.
    fn taps(&self) -> impl Iterator<Item = usize> {
        let c = self.pad;
        std::iter::once(c).chain((0..self.k).filter(move |&j| j != c))
    }

    /// The `s` time phases of one sample (`x` itself when the stride is 1).
    fn phases<'a>(&self, x: &'a [f32], buf: &'a mut Vec<f32>) -> (&'a [f32], Vec<(usize, usize)>) {
        if self.s == 1 {
            (x, vec![(0, self.t)])
        } else {
            let ph = split_phases(x, self.cin, self.t, self.v, self.s, buf);
            (&buf[..], ph)
        }
    }
}

/// One sample of the conv forward: `y [Cout, Tout, V] = Σ_j W_j · shift_j(x)`.
fn conv_fwd_sample(g: &ConvGeom, x: &[f32], w: &[f32], y: &mut [f32], par: Parallelism) {
    let mut buf = Vec::new();
    let (xs, phases) = g.phases(x, &mut buf);
    let v = g.v;
    for (i, j) in g.taps().enumerate() {
        let (p, d, o0, o1) = g.tap(j, &phases);
        let (off, len) = phases[p];
        if o1 == o0 {
            continue;
        }
        mm(
            par,
            (g.cout, (o1 - o0) * v, g.cin),
            y,
            rm(o0 * v, g.tout * v),
            i != 0,
            w,
            View {
                off: j,
                rs: g.cin * g.k,
                cs: g.k,
            },
            xs,
            rm(off + ((o0 as isize + d) as usize) * v, len * v),
        );
    }
}

/// One sample of the input gradient: `gx = Σ_j shift_j⁻¹(W_jᵀ · gy)`.
fn conv_bwd_x_sample(g: &ConvGeom, gy: &[f32], w: &[f32], gx: &mut [f32], par: Parallelism) {
    let v = g.v;
    let mut buf = Vec::new();
    let phases: Vec<(usize, usize)> = if g.s == 1 {
        vec![(0, g.t)]
    } else {
        // Phase lengths and offsets as `split_phases` lays them out.
        let mut off = 0;
        (0..g.s)
            .map(|p| {
                let len = if p < g.t { (g.t - p).div_ceil(g.s) } else { 0 };
                let r = (off, len);
                off += g.cin * len * v;
                r
            })
            .collect()
    };
    let dst: &mut [f32] = if g.s == 1 {
        gx.fill(0.0);
        gx
    } else {
        buf.clear();
        buf.resize(g.cin * g.t * v, 0.0);
        &mut buf
    };
    for j in 0..g.k {
        let (p, d, o0, o1) = g.tap(j, &phases);
        let (off, len) = phases[p];
        if o1 == o0 {
            continue;
        }
        mm(
            par,
            (g.cin, (o1 - o0) * v, g.cout),
            dst,
            rm(off + ((o0 as isize + d) as usize) * v, len * v),
            true,
            w,
            View {
                off: j,
                rs: g.k,
                cs: g.cin * g.k,
            },
            gy,
            rm(o0 * v, g.tout * v),
        );
    }
    if g.s > 1 {
        for (p, &(off, len)) in phases.iter().enumerate() {
            for ch in 0..g.cin {
                for i in 0..len {
                    let so = off + (ch * len + i) * v;
                    let d = (ch * g.t + p + i * g.s) * v;
                    gx[d..d + v].copy_from_slice(&buf[so..so + v]);
                }
            }
        }
    }
}

/// Adds one sample's weight gradient, tap-major `[k, Cout, Cin]`, to `acc`.
fn conv_bwd_w_sample(g: &ConvGeom, gy: &[f32], x: &[f32], acc: &mut [f32], par: Parallelism) {
    let mut buf = Vec::new();
    let (xs, phases) = g.phases(x, &mut buf);
    let v = g.v;
    for j in 0..g.k {
        let (p, d, o0, o1) = g.tap(j, &phases);
        let (off, len) = phases[p];
        if o1 == o0 {
            continue;
        }
        mm(
            par,
            (g.cout, g.cin, (o1 - o0) * v),
            acc,
            rm(j * g.cout * g.cin, g.cin),
            true,
            gy,
            rm(o0 * v, g.tout * v),
            xs,
            View {
                off: off + ((o0 as isize + d) as usize) * v,
                rs: 1,
                cs: len * v,
            },
        );
    }
}

/// The conv as a custom op; the bias, when there is one, is the third argument.
struct TimeConvOp {
    stride: usize,
}

impl TimeConvOp {
    fn fwd(
        &self,
        x: &[f32],
        xl: &Layout,
        w: &[f32],
        wl: &Layout,
        bias: Option<&[f32]>,
    ) -> Result<(CpuStorage, Shape)> {
        let g = ConvGeom::new(xl.dims(), wl.dims(), self.stride)?;
        let per_out = g.cout * g.tout * g.v;
        let mut y = vec![0f32; g.n * per_out];
        let par = inner_par(g.n);
        let per_in = g.cin * g.t * g.v;
        per_sample(&mut y, g.n, |i, yo| {
            conv_fwd_sample(&g, &x[i * per_in..(i + 1) * per_in], w, yo, par);
            if let Some(b) = bias {
                for (o, &bo) in b.iter().enumerate() {
                    yo[o * g.tout * g.v..(o + 1) * g.tout * g.v]
                        .iter_mut()
                        .for_each(|e| *e += bo);
                }
            }
        });
        Ok((CpuStorage::F32(y), Shape::from((g.n, g.cout, g.tout, g.v))))
    }

    fn grads(&self, x: &Tensor, w: &Tensor, gy: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let g = ConvGeom::new(x.dims(), w.dims(), self.stride)?;
        let (per_in, per_out) = (g.cin * g.t * g.v, g.cout * g.tout * g.v);
        let par = inner_par(g.n);
        let (gx, gw, gb) = with_data3(x, w, gy, "time_conv backward", |x, w, gy| {
            let mut gx = vec![0f32; g.n * per_in];
            per_sample(&mut gx, g.n, |i, o| {
                conv_bwd_x_sample(&g, &gy[i * per_out..(i + 1) * per_out], w, o, par)
            });
            let wlen = g.k * g.cout * g.cin;
            let tap_major = reduce_samples(g.n, wlen + g.cout, |r, acc| {
                let (aw, ab) = acc.split_at_mut(wlen);
                for i in r {
                    let gyi = &gy[i * per_out..(i + 1) * per_out];
                    conv_bwd_w_sample(&g, gyi, &x[i * per_in..(i + 1) * per_in], aw, par);
                    for (o, b) in ab.iter_mut().enumerate() {
                        *b += gyi[o * g.tout * g.v..(o + 1) * g.tout * g.v]
                            .iter()
                            .sum::<f32>();
                    }
                }
            });
            // Tap-major [k, Cout, Cin] back to PyTorch's [Cout, Cin, k].
            let mut gw = vec![0f32; wlen];
            for j in 0..g.k {
                for o in 0..g.cout {
                    for c in 0..g.cin {
                        gw[(o * g.cin + c) * g.k + j] = tap_major[(j * g.cout + o) * g.cin + c];
                    }
                }
            }
            Ok((gx, gw, tap_major[wlen..].to_vec()))
        })?;
        let dev = x.device();
        Ok((
            Tensor::from_vec(gx, x.shape(), dev)?,
            Tensor::from_vec(gw, w.shape(), dev)?,
            Tensor::from_vec(gb, g.cout, dev)?,
        ))
    }
}

impl CustomOp2 for TimeConvOp {
    fn name(&self) -> &'static str {
        "time-conv"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, "time_conv x")?;
        let w = slice(s2, l2, "time_conv w")?;
        self.fwd(x, l1, w, l2, None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (gx, gw, _) = self.grads(x, w, gy)?;
        Ok((Some(gx), Some(gw)))
    }
}

impl CustomOp3 for TimeConvOp {
    fn name(&self) -> &'static str {
        "time-conv-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, "time_conv x")?;
        let w = slice(s2, l2, "time_conv w")?;
        let b = slice(s3, l3, "time_conv bias")?;
        if b.len() != l2.dims()[0] {
            bail!(
                "time_conv: bias of {} for {} output channels",
                b.len(),
                l2.dims()[0]
            )
        }
        self.fwd(x, l1, w, l2, Some(b))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (gx, gw, gb) = self.grads(x, w, gy)?;
        Ok((Some(gx), Some(gw), Some(gb)))
    }
}

/// `k × 1` conv over time with zero padding `(k−1)/2` and time stride `stride`:
/// `x [N, Cin, T, V]`, `w [Cout, Cin, k, 1]`, optional `bias [Cout]` → `[N, Cout, Tout, V]`.
pub fn time_conv(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, stride: usize) -> Result<Tensor> {
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    let op = TimeConvOp { stride };
    match bias {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, op),
        None => x.apply_op2(&w, op),
    }
}

// ------------------------------------------------------------------------------------------
// graph aggregation + 1×1 conv over the stacked subsets

/// Shapes of one [`graph_conv`].
#[derive(Debug, Clone, Copy)]
struct GraphGeom {
    n: usize,
    cin: usize,
    cout: usize,
    t: usize,
    v: usize,
    k: usize,
}

impl GraphGeom {
    fn new(x: &[usize], adj: &[usize], w: &[usize]) -> Result<Self> {
        let (&[n, cin, t, v], &[an, k, av, aw], &[cout, wk]) = (x, adj, w) else {
            bail!("graph_conv: expected x [N, C, T, V], adj [N, K, V, V], w [Cout, K·C + 1], got {x:?}, {adj:?}, {w:?}")
        };
        if an != n || av != v || aw != v || wk != k * cin + 1 {
            bail!("graph_conv: x {x:?}, adj {adj:?} and w {w:?} do not fit")
        }
        Ok(Self {
            n,
            cin,
            cout,
            t,
            v,
            k,
        })
    }

    /// `xa_k = x [Cin·T, V] · adj_k [V, V]`, stacked subset-major: `[K·Cin, T·V]`.
    fn aggregate(&self, x: &[f32], adj: &[f32], xa: &mut [f32], par: Parallelism) {
        let (ct, v) = (self.cin * self.t, self.v);
        for k in 0..self.k {
            mm(
                par,
                (ct, v, v),
                xa,
                rm(k * ct * v, v),
                false,
                x,
                rm(0, v),
                adj,
                rm(k * v * v, v),
            );
        }
    }
}

/// The fused aggregation and conv as a custom op.
struct GraphConvOp;

impl CustomOp3 for GraphConvOp {
    fn name(&self) -> &'static str {
        "graph-conv"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, "graph_conv x")?;
        let adj = slice(s2, l2, "graph_conv adj")?;
        let w = slice(s3, l3, "graph_conv w")?;
        let g = GraphGeom::new(l1.dims(), l2.dims(), l3.dims())?;
        let (tv, kc) = (g.t * g.v, g.k * g.cin);
        let mut y = vec![0f32; g.n * g.cout * tv];
        let par = inner_par(g.n);
        per_sample(&mut y, g.n, |i, yo| {
            let mut xa = vec![0f32; kc * tv];
            g.aggregate(
                &x[i * g.cin * tv..(i + 1) * g.cin * tv],
                &adj[i * g.k * g.v * g.v..(i + 1) * g.k * g.v * g.v],
                &mut xa,
                par,
            );
            mm(
                par,
                (g.cout, tv, kc),
                yo,
                rm(0, tv),
                false,
                w,
                rm(0, kc + 1),
                &xa,
                rm(0, tv),
            );
            for o in 0..g.cout {
                let b = w[o * (kc + 1) + kc];
                yo[o * tv..(o + 1) * tv].iter_mut().for_each(|e| *e += b);
            }
        });
        Ok((CpuStorage::F32(y), Shape::from((g.n, g.cout, g.t, g.v))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        adj: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = GraphGeom::new(x.dims(), adj.dims(), w.dims())?;
        let (tv, kc, vv) = (g.t * g.v, g.k * g.cin, g.v * g.v);
        let (ct, v) = (g.cin * g.t, g.v);
        let par = inner_par(g.n);
        let (gx, gadj, gw) = with_data2(x, adj, "graph_conv backward", |x, adj| {
            with_data2(w, gy, "graph_conv backward", |w, gy| {
                let mut gx = vec![0f32; g.n * g.cin * tv];
                let mut gadj = vec![0f32; g.n * g.k * vv];
                // Per sample: gxa = Wᵀ gy, gx = Σ_k gxa_k adj_kᵀ, gadj_k = xᵀ gxa_k; the
                // weight gradient gy · xaᵀ needs xa, which is recomputed rather than kept.
                let gw = reduce_samples_into(
                    g.n,
                    g.cout * (kc + 1),
                    (&mut gx, ct * v),
                    (&mut gadj, g.k * vv),
                    |r, gxs, gas, acc| {
                        let mut xa = vec![0f32; kc * tv];
                        let mut gxa = vec![0f32; kc * tv];
                        let first = r.start;
                        for i in r {
                            let xi = &x[i * ct * v..(i + 1) * ct * v];
                            let ai = &adj[i * g.k * vv..(i + 1) * g.k * vv];
                            let gyi = &gy[i * g.cout * tv..(i + 1) * g.cout * tv];
                            g.aggregate(xi, ai, &mut xa, par);
                            for o in 0..g.cout {
                                acc[o * (kc + 1) + kc] +=
                                    gyi[o * tv..(o + 1) * tv].iter().sum::<f32>();
                            }
                            mm(
                                par,
                                (g.cout, kc, tv),
                                acc,
                                rm(0, kc + 1),
                                true,
                                gyi,
                                rm(0, tv),
                                &xa,
                                View {
                                    off: 0,
                                    rs: 1,
                                    cs: tv,
                                },
                            );
                            mm(
                                par,
                                (kc, tv, g.cout),
                                &mut gxa,
                                rm(0, tv),
                                false,
                                w,
                                View {
                                    off: 0,
                                    rs: 1,
                                    cs: kc + 1,
                                },
                                gyi,
                                rm(0, tv),
                            );
                            let j = i - first;
                            let gxi = &mut gxs[j * ct * v..(j + 1) * ct * v];
                            let gai = &mut gas[j * g.k * vv..(j + 1) * g.k * vv];
                            for k in 0..g.k {
                                mm(
                                    par,
                                    (ct, v, v),
                                    gxi,
                                    rm(0, v),
                                    k != 0,
                                    &gxa,
                                    rm(k * ct * v, v),
                                    ai,
                                    View {
                                        off: k * vv,
                                        rs: 1,
                                        cs: v,
                                    },
                                );
                                mm(
                                    par,
                                    (v, v, ct),
                                    gai,
                                    rm(k * vv, v),
                                    false,
                                    xi,
                                    View {
                                        off: 0,
                                        rs: 1,
                                        cs: v,
                                    },
                                    &gxa,
                                    rm(k * ct * v, v),
                                );
                            }
                        }
                    },
                );
                Ok((gx, gadj, gw))
            })
        })?;
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(gx, x.shape(), dev)?),
            Some(Tensor::from_vec(gadj, adj.shape(), dev)?),
            Some(Tensor::from_vec(gw, w.shape(), dev)?),
        ))
    }
}

/// Graph aggregation fused with the 1×1 conv over the stacked subsets:
/// `y[o, t, w] = b[o] + Σ_k Σ_c W[o, k·Cin + c] Σ_u x[c, t, u] adj_k[u, w]`, for
/// `x [N, Cin, T, V]`, `adj [N, K, V, V]`, `w [Cout, K·Cin]`, `b [Cout]` → `[N, Cout, T, V]`.
pub fn graph_conv(x: &Tensor, adj: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    // The bias rides along as the weight's last column: a custom op takes three arguments.
    let wb = Tensor::cat(&[w, &b.unsqueeze(1)?], 1)?;
    x.contiguous()?
        .apply_op3(&adj.contiguous()?, &wb, GraphConvOp)
}

// ------------------------------------------------------------------------------------------
// adaptive graph attention θᵀφ

/// `att[n, k] = scale · θ_kᵀ φ_k`, contracting channels and time, with `θ`, `φ` as
/// `[N, K·C', T, V]` maps (subset-major channels) and the output `[N, K, V, V]`.
struct GraphAttentionOp {
    k: usize,
    scale: f32,
}

impl GraphAttentionOp {
    /// `(N, rows per subset = C'·T, V)`.
    fn dims(&self, d: &[usize]) -> Result<(usize, usize, usize)> {
        match d {
            &[n, kc, t, v] if self.k > 0 && kc % self.k == 0 && kc * t * v > 0 => {
                Ok((n, kc / self.k * t, v))
            }
            _ => bail!(
                "graph_attention: expected [N, {}·C', T, V], got {d:?}",
                self.k
            ),
        }
    }
}

impl CustomOp2 for GraphAttentionOp {
    fn name(&self) -> &'static str {
        "graph-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let th = slice(s1, l1, "graph_attention theta")?;
        let ph = slice(s2, l2, "graph_attention phi")?;
        if l1.dims() != l2.dims() {
            bail!(
                "graph_attention: theta {:?} and phi {:?} differ",
                l1.dims(),
                l2.dims()
            )
        }
        let (n, r, v) = self.dims(l1.dims())?;
        let (k, vv) = (self.k, v * v);
        let mut att = vec![0f32; n * k * vv];
        let par = inner_par(n * k);
        per_sample(&mut att, n * k, |i, o| {
            let base = i * r * v;
            mm(
                par,
                (v, v, r),
                o,
                rm(0, v),
                false,
                th,
                View {
                    off: base,
                    rs: 1,
                    cs: v,
                },
                ph,
                rm(base, v),
            );
            o.iter_mut().for_each(|e| *e *= self.scale);
        });
        Ok((CpuStorage::F32(att), Shape::from((n, k, v, v))))
    }

    fn bwd(
        &self,
        th: &Tensor,
        ph: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, r, v) = self.dims(th.dims())?;
        let vv = v * v;
        let par = inner_par(n * self.k);
        let (gth, gph) = with_data3(th, ph, g, "graph_attention backward", |th, ph, g| {
            // gθ_k = s·φ_k gᵀ and gφ_k = s·θ_k g, per sample and subset.
            let mut gth = vec![0f32; th.len()];
            let mut gph = vec![0f32; ph.len()];
            gth.par_chunks_mut(r * v)
                .zip(gph.par_chunks_mut(r * v))
                .enumerate()
                .for_each(|(i, (gt, gp))| {
                    let base = i * r * v;
                    let gv = View {
                        off: i * vv,
                        rs: 1,
                        cs: v,
                    };
                    mm(par, (r, v, v), gt, rm(0, v), false, ph, rm(base, v), g, gv);
                    mm(
                        par,
                        (r, v, v),
                        gp,
                        rm(0, v),
                        false,
                        th,
                        rm(base, v),
                        g,
                        rm(i * vv, v),
                    );
                    gt.iter_mut().for_each(|e| *e *= self.scale);
                    gp.iter_mut().for_each(|e| *e *= self.scale);
                });
            Ok((gth, gph))
        })?;
        let dev = th.device();
        Ok((
            Some(Tensor::from_vec(gth, th.shape(), dev)?),
            Some(Tensor::from_vec(gph, ph.shape(), dev)?),
        ))
    }
}

/// The adaptive graph conv's attention logits before the sigmoid: for `θ`, `φ` of shape
/// `[N, K·C', T, V]`, `att[n, k, u, w] = scale · Σ_{c, t} θ[n, k·C' + c, t, u] φ[n, k·C' + c, t, w]`,
/// `[N, K, V, V]`.
pub fn graph_attention(th: &Tensor, ph: &Tensor, k: usize, scale: f64) -> Result<Tensor> {
    th.contiguous()?.apply_op2(
        &ph.contiguous()?,
        GraphAttentionOp {
            k,
            scale: scale as f32,
        },
    )
}

// ------------------------------------------------------------------------------------------
// training-mode BatchNorm

/// Batch statistics of one training-mode BatchNorm: per-channel mean and biased variance.
#[derive(Debug, Clone, Default)]
pub struct BnStats {
    /// Per-channel mean.
    pub mean: Vec<f32>,
    /// Per-channel biased variance (what the normalisation divides by).
    pub var: Vec<f32>,
}

/// Training-mode BatchNorm over dimension 1 of `[N, C, L]`, optionally followed by a residual
/// add and a ReLU: `y = act(BN(x) + r)`. The affine parameters come as one `[2, C]` argument
/// (weight; bias) and the residual, when there is one, as the third. The batch statistics are
/// left in `stats` for the running averages and the backward pass.
struct BnTrainOp {
    eps: f64,
    relu: bool,
    stats: Arc<Mutex<Option<BnStats>>>,
}

/// `(N, C, L)` of a `[N, C, ...]` shape, `L` the product of the trailing dimensions.
fn bn_dims(d: &[usize]) -> Result<(usize, usize, usize)> {
    match d {
        [n, c, rest @ ..] => Ok((*n, *c, rest.iter().product())),
        _ => bail!("batch_norm_train: expected [N, C, ...], got {d:?}"),
    }
}

/// Per-channel sums over `[N, C, L]` of `f(c, offset of row (n, c))`, in parallel over
/// channels (f64 accumulation keeps the statistics of long rows exact to f32).
fn channel_sums(
    n: usize,
    c: usize,
    l: usize,
    f: impl Fn(usize, usize) -> (f64, f64) + Sync,
) -> Vec<(f64, f64)> {
    (0..c)
        .into_par_iter()
        .map(|ch| {
            let mut acc = (0.0, 0.0);
            for i in 0..n {
                let (a, b) = f(ch, (i * c + ch) * l);
                acc.0 += a;
                acc.1 += b;
            }
            acc
        })
        .collect()
}

impl BnTrainOp {
    fn fwd(
        &self,
        x: &[f32],
        xl: &Layout,
        wb: &[f32],
        res: Option<&[f32]>,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, c, l) = bn_dims(xl.dims())?;
        if wb.len() != 2 * c {
            bail!(
                "batch_norm_train: {c} channels but {} affine values",
                wb.len()
            )
        }
        if res.is_some_and(|r| r.len() != x.len()) {
            bail!("batch_norm_train: the residual's shape differs from the input's")
        }
        let m = (n * l) as f64;
        let sums = channel_sums(n, c, l, |_, off| {
            let row = &x[off..off + l];
            (row.iter().map(|&e| e as f64).sum(), 0.0)
        });
        let mean: Vec<f64> = sums.iter().map(|s| s.0 / m).collect();
        let sq = channel_sums(n, c, l, |ch, off| {
            let mu = mean[ch];
            let row = &x[off..off + l];
            (row.iter().map(|&e| (e as f64 - mu).powi(2)).sum(), 0.0)
        });
        let var: Vec<f64> = sq.iter().map(|s| s.0 / m).collect();
        let (scale, shift): (Vec<f32>, Vec<f32>) = (0..c)
            .map(|ch| {
                let inv = 1.0 / (var[ch] + self.eps).sqrt();
                let sc = wb[ch] as f64 * inv;
                (sc as f32, (wb[c + ch] as f64 - mean[ch] * sc) as f32)
            })
            .unzip();
        let mut y = vec![0f32; x.len()];
        let relu = self.relu;
        y.par_chunks_mut(l.max(1))
            .zip(x.par_chunks(l.max(1)))
            .enumerate()
            .for_each(|(r, (yo, xi))| {
                let ch = r % c;
                let (a, s) = (scale[ch], shift[ch]);
                for (o, &e) in yo.iter_mut().zip(xi) {
                    *o = e * a + s;
                }
                if let Some(res) = res {
                    for (o, &e) in yo.iter_mut().zip(&res[r * l..(r + 1) * l]) {
                        *o += e;
                    }
                }
                if relu {
                    yo.iter_mut().for_each(|o| *o = o.max(0.0));
                }
            });
        if let Ok(mut st) = self.stats.lock() {
            *st = Some(BnStats {
                mean: mean.iter().map(|&e| e as f32).collect(),
                var: var.iter().map(|&e| e as f32).collect(),
            });
        }
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    /// Gradients of x, of the `[2, C]` affine parameters and of the residual (which is the
    /// gradient through the activation).
    fn grads(&self, x: &Tensor, wb: &Tensor, y: &Tensor, gy: &Tensor) -> Result<[Tensor; 3]> {
        let (n, c, l) = bn_dims(x.dims())?;
        let stats = match self.stats.lock() {
            Ok(s) => s.clone(),
            Err(_) => None,
        };
        let Some(stats) = stats else {
            bail!("batch_norm_train: backward before forward")
        };
        let m = (n * l) as f64;
        let relu = self.relu;
        let (gx, gwb, gz) = with_data2(x, wb, "batch_norm backward", |x, wb| {
            with_data2(y, gy, "batch_norm backward", |y, gy| {
                // Gradient at the BN output: through the ReLU (y > 0), and equal to the
                // residual's gradient.
                let gz: Vec<f32> = if relu {
                    gy.par_iter()
                        .zip(y.par_iter())
                        .map(|(&g, &o)| if o > 0.0 { g } else { 0.0 })
                        .collect()
                } else {
                    gy.to_vec()
                };
                let inv: Vec<f64> = stats
                    .var
                    .iter()
                    .map(|&v| 1.0 / (v as f64 + self.eps).sqrt())
                    .collect();
                let sums = channel_sums(n, c, l, |ch, off| {
                    let (mu, iv) = (stats.mean[ch] as f64, inv[ch]);
                    let mut sg = 0.0;
                    let mut sgx = 0.0;
                    for (&g, &e) in gz[off..off + l].iter().zip(&x[off..off + l]) {
                        sg += g as f64;
                        sgx += g as f64 * (e as f64 - mu) * iv;
                    }
                    (sg, sgx)
                });
                // gx = a·(gz − Σgz/M − x̂·Σ(gz·x̂)/M) with a = w·inv, as a·gz + k0 + kx·x.
                let coef: Vec<(f32, f32, f32)> = (0..c)
                    .map(|ch| {
                        let a = wb[ch] as f64 * inv[ch];
                        let mu = stats.mean[ch] as f64;
                        let (sg, sgx) = sums[ch];
                        let kx = a * inv[ch] * sgx / m;
                        (a as f32, (-a * sg / m + kx * mu) as f32, -kx as f32)
                    })
                    .collect();
                let mut gx = vec![0f32; x.len()];
                gx.par_chunks_mut(l.max(1)).enumerate().for_each(|(r, o)| {
                    let (a, k0, kx) = coef[r % c];
                    let off = r * l;
                    for ((o, &g), &e) in o.iter_mut().zip(&gz[off..off + l]).zip(&x[off..off + l]) {
                        *o = a * g + k0 + kx * e;
                    }
                });
                let mut gwb: Vec<f32> = sums.iter().map(|s| s.1 as f32).collect();
                gwb.extend(sums.iter().map(|s| s.0 as f32));
                Ok((gx, gwb, gz))
            })
        })?;
        let dev = x.device();
        Ok([
            Tensor::from_vec(gx, x.shape(), dev)?,
            Tensor::from_vec(gwb, wb.shape(), dev)?,
            Tensor::from_vec(gz, x.shape(), dev)?,
        ])
    }
}

impl CustomOp2 for BnTrainOp {
    fn name(&self) -> &'static str {
        "batch-norm-train"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, "batch_norm x")?;
        let wb = slice(s2, l2, "batch_norm affine")?;
        self.fwd(x, l1, wb, None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        wb: &Tensor,
        y: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let [gx, gwb, _] = self.grads(x, wb, y, gy)?;
        Ok((Some(gx), Some(gwb)))
    }
}

impl CustomOp3 for BnTrainOp {
    fn name(&self) -> &'static str {
        "batch-norm-train-residual"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, "batch_norm x")?;
        let wb = slice(s2, l2, "batch_norm affine")?;
        let r = slice(s3, l3, "batch_norm residual")?;
        self.fwd(x, l1, wb, Some(r))
    }

    fn bwd(
        &self,
        x: &Tensor,
        wb: &Tensor,
        _r: &Tensor,
        y: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let [gx, gwb, gr] = self.grads(x, wb, y, gy)?;
        Ok((Some(gx), Some(gwb), Some(gr)))
    }
}

/// Training-mode BatchNorm of `x [N, C, ...]` with affine `weight`, `bias` (`[C]`), normalising
/// with the biased batch variance, then `+ residual` (same shape as `x`) and a ReLU when asked.
/// Returns the output and the batch statistics.
pub fn batch_norm_train(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
    residual: Option<&Tensor>,
    relu: bool,
) -> Result<(Tensor, BnStats)> {
    let stats = Arc::new(Mutex::new(None));
    let op = BnTrainOp {
        eps,
        relu,
        stats: stats.clone(),
    };
    let wb = Tensor::stack(&[weight, bias], 0)?;
    let x = x.contiguous()?;
    let y = match residual {
        Some(r) if r.dims() == x.dims() => x.apply_op3(&wb, &r.contiguous()?, op)?,
        Some(r) => bail!(
            "batch_norm_train: residual {:?} for input {:?}",
            r.dims(),
            x.dims()
        ),
        None => x.apply_op2(&wb, op)?,
    };
    let st = match stats.lock() {
        Ok(s) => s.clone(),
        Err(_) => None,
    };
    match st {
        Some(s) => Ok((y, s)),
        None => bail!("batch_norm_train: no statistics"),
    }
}

#[cfg(test)]
mod tests {
    //! Each op against the plain candle formulation of the same layer, which the layers use
    //! for tensors the ops do not take: the reference runs in f64, the op in f32, and the
    //! outputs and the gradients of a fixed random projection of them must agree.
    use candle_core::{DType, Device, Tensor, Var};
    use candle_nn::{VarBuilder, VarMap};

    use crate::layout::Layout;
    use crate::model::encoder::{CtrBlock, GcnBlock};
    use crate::model::names::{RUNNING_VAR, WEIGHT};
    use crate::model::nn::{BatchNorm, ConvInit, Mode, TimeConv};
    use crate::model::EncoderKind;

    fn rel(a: &Tensor, b: &Tensor) -> f64 {
        let a = a.to_dtype(DType::F64).unwrap();
        let b = b.to_dtype(DType::F64).unwrap();
        let d = (&a - &b).unwrap().sqr().unwrap().sum_all().unwrap();
        let s = b.sqr().unwrap().sum_all().unwrap();
        let d: f64 = d.to_scalar().unwrap();
        let s: f64 = s.to_scalar().unwrap();
        (d / s.max(1e-30)).sqrt()
    }

    /// Seeded standard-normal values (candle's own `randn` on the CPU takes no seed).
    fn randn(shape: &[usize], seed: u64, std: f64) -> Tensor {
        use rand::SeedableRng;
        use rand_distr::Distribution;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n)
            .map(|_| {
                let z: f64 = rand_distr::StandardNormal.sample(&mut rng);
                std * z
            })
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// [`check_on`] with the ops on one thread and on two: the split of the batch over the
    /// pool decides which code paths run (samples grouped per thread, or one GEMM using the
    /// whole pool).
    fn check<L>(
        what: &str,
        build: impl Fn(VarBuilder) -> candle_core::Result<L> + Sync,
        x_shape: &[usize],
        fwd: &(dyn Fn(&L, &Tensor) -> candle_core::Result<Tensor> + Sync),
    ) {
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| check_on(&format!("{what} ({threads} threads)"), &build, x_shape, fwd));
        }
    }

    /// Builds the layer twice (f64 reference, f32 with the same values), runs both on the same
    /// input and compares outputs and every gradient.
    fn check_on<L>(
        what: &str,
        build: &dyn Fn(VarBuilder) -> candle_core::Result<L>,
        x_shape: &[usize],
        fwd: &(dyn Fn(&L, &Tensor) -> candle_core::Result<Tensor> + Sync),
    ) {
        let dev = Device::Cpu;
        let vm64 = VarMap::new();
        let l64 = build(VarBuilder::from_varmap(&vm64, DType::F64, &dev)).unwrap();
        let vm32 = VarMap::new();
        let l32 = build(VarBuilder::from_varmap(&vm32, DType::F32, &dev)).unwrap();
        {
            let d64 = vm64.data().lock().unwrap();
            let d32 = vm32.data().lock().unwrap();
            let mut names: Vec<&String> = d64.keys().collect();
            names.sort();
            for (i, k) in names.into_iter().enumerate() {
                let v = &d64[k];
                // Seeded values, not the (unseeded) initialisation, with BN scales and
                // variances around 1, so that no gradient is trivially zero.
                let val = randn(v.dims(), 100 + i as u64, 0.3);
                let bn_scale =
                    k.ends_with(RUNNING_VAR) || (k.ends_with(WEIGHT) && v.dims().len() == 1);
                let val = if bn_scale {
                    (val + 1.0).unwrap().abs().unwrap()
                } else {
                    val
                };
                v.set(&val).unwrap();
                d32[k].set(&val.to_dtype(DType::F32).unwrap()).unwrap();
            }
        }
        let x64 = Var::from_tensor(&randn(x_shape, 1, 1.0)).unwrap();
        let x32 = Var::from_tensor(&x64.to_dtype(DType::F32).unwrap()).unwrap();
        let y64 = fwd(&l64, x64.as_tensor()).unwrap();
        let y32 = fwd(&l32, x32.as_tensor()).unwrap();
        assert_eq!(y64.dims(), y32.dims(), "{what}: output shape");
        let e = rel(&y32, &y64);
        assert!(e < 1e-5, "{what}: output rel err {e}");
        let r = randn(y64.dims(), 2, 1.0);
        let g64 = (&y64 * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let r32 = r.to_dtype(DType::F32).unwrap();
        let g32 = (&y32 * &r32)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let gx = rel(
            g32.get(x32.as_tensor()).unwrap(),
            g64.get(x64.as_tensor()).unwrap(),
        );
        assert!(gx < 1e-4, "{what}: input gradient rel err {gx}");
        let d64 = vm64.data().lock().unwrap();
        let d32 = vm32.data().lock().unwrap();
        for (k, v) in d64.iter() {
            let Some(want) = g64.get(v.as_tensor()) else {
                continue;
            };
            let got = g32
                .get(d32[k].as_tensor())
                .unwrap_or_else(|| panic!("{what}: no gradient for {k}"));
            let norm = |t: &Tensor| -> f64 {
                let t = t
                    .to_dtype(DType::F64)
                    .unwrap()
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap();
                t.to_scalar::<f64>().unwrap().sqrt()
            };
            if norm(want) < 1e-9 {
                // Structurally zero (a bias in front of a training-mode BatchNorm): both sides
                // must be float noise.
                assert!(norm(got) < 1e-4, "{what}: gradient of {k} should vanish");
                continue;
            }
            let e = rel(got, want);
            assert!(e < 1e-4, "{what}: gradient of {k} rel err {e}");
        }
        // Training-mode BatchNorm updates its running statistics the same way on both paths.
        for (k, v) in d64.iter().filter(|(k, _)| k.contains("running")) {
            let e = rel(d32[k].as_tensor(), v.as_tensor());
            assert!(e < 1e-5, "{what}: {k} rel err {e}");
        }
    }

    fn conv_case(c_in: usize, c_out: usize, k: usize, stride: usize, bias: bool, n: usize) {
        conv_case_t(c_in, c_out, k, stride, bias, n, 11)
    }

    fn conv_case_t(
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        bias: bool,
        n: usize,
        t: usize,
    ) {
        let what = format!("time_conv {c_in}->{c_out} k{k} s{stride} bias {bias} n{n} T{t}");
        check(
            &what,
            |vb| TimeConv::new(c_in, c_out, k, stride, bias, ConvInit::Default, vb),
            &[n, c_in, t, 5],
            &|l: &TimeConv, x| candle_core::Module::forward(l, x),
        );
    }

    #[test]
    fn time_conv_matches_candle() {
        conv_case(4, 6, 9, 1, true, 3);
        conv_case(4, 6, 9, 2, true, 3);
        conv_case(5, 3, 1, 2, false, 2);
        conv_case(3, 7, 3, 1, false, 1);
        conv_case(3, 2, 9, 3, true, 4);
        // Taps that fall entirely outside a short input.
        conv_case_t(3, 4, 9, 3, true, 3, 2);
        conv_case_t(2, 3, 9, 1, false, 2, 3);
    }

    #[test]
    fn batch_norm_train_matches_candle() {
        check(
            "batch_norm",
            |vb| BatchNorm::new(6, 1.0, vb),
            &[3, 6, 7, 4],
            &|l: &BatchNorm, x| l.forward_t(x, Mode::Train),
        );
    }

    #[test]
    fn gcn_block_matches_candle() {
        for kind in [EncoderKind::Pgcn, EncoderKind::Agcn, EncoderKind::Stgcn] {
            gcn_block_case(kind);
        }
    }

    #[test]
    fn ctr_block_matches_candle() {
        for (c_in, c_out, stride, residual, n) in
            [(3, 8, 1, false, 2), (8, 8, 1, true, 2), (8, 12, 2, true, 2)]
        {
            let v = Layout::bimacs().num_nodes();
            check(
                &format!("ctr-gcn block {c_in}->{c_out} s{stride}"),
                |vb| {
                    let a =
                        Tensor::from_vec(Layout::bimacs().partition(), (3, v, v), &Device::Cpu)?
                            .to_dtype(vb.dtype())?;
                    CtrBlock::new(c_in, c_out, &a, stride, residual, vb)
                },
                &[n, c_in, 13, v],
                &|l: &CtrBlock, x| l.forward_t(x, Mode::Train),
            );
        }
    }

    /// The dilated conv (phases through the GEMM op) against candle's own dilated conv2d.
    #[test]
    fn dilated_time_conv_matches_candle_conv2d() {
        let dev = Device::Cpu;
        for (t, stride, dil) in [(13, 1, 2), (13, 2, 2), (12, 2, 2), (9, 1, 3), (7, 3, 2)] {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
            let conv =
                TimeConv::dilated(3, 4, 5, stride, dil, ConvInit::Default, vb.clone()).unwrap();
            let x = randn(&[2, 3, t, 6], 5, 1.0).to_dtype(DType::F32).unwrap();
            let got = candle_core::Module::forward(&conv, &x).unwrap();
            let data = vm.data().lock().unwrap();
            let w = data["weight"].as_tensor().clone();
            let b = data["bias"].as_tensor().clone();
            let pad = 2 * dil;
            // conv2d pads and strides both axes: run it at stride 1, cut the padded node
            // columns (the kernel is 1 wide) and keep every stride-th frame.
            let full = x
                .conv2d(&w, pad, 1, dil, 1)
                .unwrap()
                .narrow(3, pad, 6)
                .unwrap()
                .broadcast_add(&b.reshape((1, 4, 1, 1)).unwrap())
                .unwrap();
            let frames: Vec<u32> = (0..t as u32).step_by(stride).collect();
            let idx = Tensor::new(frames.as_slice(), &dev).unwrap();
            let want = full.index_select(&idx, 2).unwrap();
            assert_eq!(got.dims(), want.dims(), "T{t} s{stride} d{dil}");
            let e = rel(&got, &want);
            assert!(e < 1e-5, "T{t} s{stride} d{dil}: rel err {e}");
        }
    }

    fn gcn_block_case(kind: EncoderKind) {
        for (c_in, c_out, stride, residual, n) in
            [(3, 8, 1, false, 3), (8, 8, 1, true, 2), (8, 12, 2, true, 2)]
        {
            let v = Layout::bimacs().num_nodes();
            check(
                &format!("{kind:?} block {c_in}->{c_out} s{stride}"),
                |vb| {
                    let a =
                        Tensor::from_vec(Layout::bimacs().partition(), (3, v, v), &Device::Cpu)?
                            .to_dtype(vb.dtype())?;
                    GcnBlock::new(kind, c_in, c_out, &a, stride, residual, vb)
                },
                &[n, c_in, 12, v],
                &|l: &GcnBlock, x| l.forward_t(x, Mode::Train),
            );
        }
    }
}
