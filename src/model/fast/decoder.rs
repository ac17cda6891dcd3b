//! The decoders on the encoder taps (EPGCN's TEU, PGCN's JPU) and the TPP head.

use gemm::Parallelism;
use rayon::prelude::*;

use super::fold::{Lin, Params, TConv};
use super::kernels::{fill_rows, flush_denormals, relu, resize_into, softmax_row};
use crate::model::gemm::{mm, rm, take, View};
use crate::model::names::{self, Path};

/// TEU with its BatchNorms folded.
#[derive(Debug, Clone)]
pub(super) struct FastTeu {
    /// conv_a rows then conv_b rows, `[2c, Σw]`.
    ab: Lin,
    d: Lin,
    dt: Lin,
    c: usize,
}

/// JPU with its BatchNorms folded.
#[derive(Debug, Clone)]
pub(super) struct FastJpu {
    proj: Vec<TConv>,
    /// Depthwise 3-tap weights `[C, 3]` with dw_bn folded, and their bias.
    dw: Vec<(Vec<f32>, Vec<f32>)>,
    pw: Vec<Lin>,
    width: usize,
}

/// The decoder in use.
#[derive(Debug, Clone)]
pub(super) enum FastDec {
    Teu(FastTeu),
    Jpu(FastJpu),
}

/// TPP with its BatchNorms folded.
#[derive(Debug, Clone)]
pub(super) struct FastTpp {
    /// Per bin: `[c_out, C·V]` (node conv, BN folded).
    pub(super) branches: Vec<Lin>,
    pub(super) fuse: TConv,
    pub(super) bins: [usize; 4],
    pub(super) c_in: usize,
    pub(super) c_out: usize,
}

/// Decoder, TPP and head scratch.
#[derive(Default)]
pub(super) struct DecWs {
    pub(super) id: Vec<f32>,
    pub(super) ab: Vec<f32>,
    pub(super) cmap: Vec<f32>,
    pub(super) z7: Vec<f32>,
    pub(super) z10: Vec<f32>,
    pub(super) cvec: Vec<f32>,
    pub(super) dt: Vec<f32>,
    pub(super) s: Vec<f32>,
    pub(super) ov: Vec<f32>,
    pub(super) e: Vec<f32>,
    pub(super) p7: Vec<f32>,
    pub(super) p10: Vec<f32>,
    pub(super) f: Vec<f32>,
    pub(super) dwo: Vec<f32>,
    pub(super) pooled: Vec<f32>,
    pub(super) pb: Vec<f32>,
    pub(super) pt: Vec<f32>,
    pub(super) q: Vec<f32>,
    pub(super) h: Vec<f32>,
    pub(super) hm: Vec<f32>,
}

/// Encoder taps of one sample: `(buffer, channels, frames)`.
pub(super) struct TapsRef<'a> {
    pub(super) g4: (&'a [f32], usize, usize),
    pub(super) g7: (&'a [f32], usize, usize),
    pub(super) g10: (&'a [f32], usize, usize),
}

impl FastTeu {
    /// Loads the TEU at `at` on taps of widths `w`, with width `c`.
    pub(super) fn load(p: &Params, at: &Path, w: [usize; 3], c: usize) -> crate::Result<Self> {
        let cin: usize = w.iter().sum();
        let a = p.seq_lin_bn(&at.pp(names::TEU_CONV_A), c, cin)?;
        let b = p.seq_lin_bn(&at.pp(names::TEU_CONV_B), c, cin)?;
        let ab = Lin {
            w: [a.w, b.w].concat(),
            b: [a.b, b.b].concat(),
            cin,
        };
        let d = p.seq_lin_bn(&at.pp(names::TEU_CONV_D), c, cin)?;
        let dt = p.seq_lin_bn(&at.pp(names::TEU_CONV_DT), c, c)?;
        Ok(Self { ab, d, dt, c })
    }

    /// Taps → `E = [O; D]` `[2c, T, V]` in `ws.e`.
    pub(super) fn forward(
        &self,
        par: Parallelism,
        threads: usize,
        taps: &TapsRef,
        v: usize,
        ws: &mut DecWs,
    ) {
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
    /// Loads the JPU at `at` on taps of widths `w`, with projection width `width`.
    pub(super) fn load(p: &Params, at: &Path, w: [usize; 3], width: usize) -> crate::Result<Self> {
        let proj = (0..3)
            .map(|i| p.seq_conv_bn(&at.pp(names::jpu_proj(i)), (width, w[i], 3)))
            .collect::<crate::Result<Vec<_>>>()?;
        let cf = 3 * width;
        let mut dw = Vec::new();
        let mut pw = Vec::new();
        for i in 0..4 {
            let sep = at.pp(names::jpu_sep(i));
            let raw = p.get(&sep.pp(names::SEP_DW).leaf(names::WEIGHT), &[cf, 1, 3, 1])?;
            let (sc, sh) = p.bn(&sep.pp(names::SEP_DW_BN), cf)?;
            let wf = (0..cf * 3)
                .map(|j| (raw[j] as f64 * sc[j / 3]) as f32)
                .collect();
            let bf = sh.iter().map(|&x| x as f32).collect();
            dw.push((wf, bf));
            pw.push(p.lin_bn(
                &sep.pp(names::SEP_PW),
                false,
                Some(&sep.pp(names::BN)),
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
    pub(super) fn forward(&self, par: Parallelism, taps: &TapsRef, v: usize, ws: &mut DecWs) {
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
    /// Loads the TPP at `at` on a map of `c_in` channels over `v` nodes.
    pub(super) fn load(p: &Params, at: &Path, c_in: usize, v: usize) -> crate::Result<Self> {
        let bins = [1, 2, 3, 6];
        let c_out = c_in / 4;
        let branches = (0..4)
            .map(|i| {
                let br = at.pp(names::tpp_branch(i));
                let w = p.get(
                    &br.pp(names::SEQ_CONV).leaf(names::WEIGHT),
                    &[c_out, c_in, 1, v],
                )?;
                let (sc, sh) = p.bn(&br.pp(names::SEQ_BN), c_out)?;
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
        let fuse = p.seq_conv_bn(&at.pp(names::TPP_FUSE), (c_out, c_in + 4 * c_out, 3))?;
        Ok(Self {
            branches,
            fuse,
            bins,
            c_in,
            c_out,
        })
    }

    /// `ws.e [C, T, V]` → `ws.h [C/4, T, V]`.
    pub(super) fn forward(&self, par: Parallelism, t: usize, v: usize, ws: &mut DecWs) {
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
