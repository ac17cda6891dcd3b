//! The encoder blocks: adaptive graph conv, temporal conv and residual on folded weights.

use gemm::Parallelism;

use super::fold::{Lin, Params, TConv};
use super::kernels::{fill_rows, relu};
use crate::model::gemm::{mm, rm, split_phases, take, View};
use crate::model::names::{self, Path};

/// Graph partition subsets.
const K_SUB: usize = 3;

/// How a block's input reaches its output, the conv's bias already folded into the TCN's.
#[derive(Debug, Clone)]
enum Res {
    None,
    Identity,
    Conv(Lin),
}

/// One encoder block with its BatchNorms folded.
#[derive(Debug, Clone)]
pub(super) struct Block {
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
pub(super) struct BlockWs {
    thph: Vec<f32>,
    att: Vec<f32>,
    xa: Vec<f32>,
    g: Vec<f32>,
    phase: Vec<f32>,
    xres: Vec<f32>,
}

impl Block {
    /// Loads the block at `at` with shape `(cin, cout, stride)` (see
    /// [`block_spec`](crate::model::encoder::block_spec)); `first` has no residual, `a` is the
    /// layout's partition `[K, V, V]`.
    pub(super) fn load(
        p: &Params,
        at: &Path,
        (cin, cout, stride): (usize, usize, usize),
        first: bool,
        a: &[f32],
        v: usize,
    ) -> crate::Result<Self> {
        let gcn = at.pp(names::GCN);
        let ce = cout / 4;
        let kc = K_SUB * ce;
        let th = p.lin_bn(&gcn.pp(names::THETA), true, None, kc, cin)?;
        let ph = p.lin_bn(&gcn.pp(names::PHI), true, None, kc, cin)?;
        let thph = Lin {
            w: [th.w, ph.w].concat(),
            b: [th.b, ph.b].concat(),
            cin,
        };
        let sv = p.get(&gcn.leaf(names::ATT_SCALE), &[K_SUB])?;
        let pa = p.get(&gcn.leaf(names::PA), &[K_SUB, v, v])?;
        let apa = a.iter().zip(&pa).map(|(x, y)| x + y).collect();
        let w = p.get(&gcn.leaf(names::GCN_WEIGHT), &[cout, K_SUB * cin, 1, 1])?;
        let bk = p.get(&gcn.leaf(names::GCN_BIAS), &[K_SUB, cout])?;
        let (scale, shift) = p.bn(&gcn.pp(names::BN), cout)?;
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
                &gcn.pp(names::DOWN_CONV),
                true,
                Some(&gcn.pp(names::DOWN_BN)),
                cout,
                cin,
            )?;
            for (g, b) in gb.iter_mut().zip(&d.b) {
                *g += b;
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
        let tcn_at = at.pp(names::TCN);
        let mut tcn = p.conv_bn(
            &tcn_at.pp(names::CONV),
            true,
            Some(&tcn_at.pp(names::BN)),
            (cout, cout, 9),
        )?;
        let res = if first {
            Res::None
        } else if cin == cout && stride == 1 {
            Res::Identity
        } else {
            let res = at.pp(names::RES);
            let r = p.lin_bn(
                &res.pp(names::CONV),
                true,
                Some(&res.pp(names::BN)),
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

    /// `x [cin, t, v]` → `out [cout, t_out, v]`; returns `t_out`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn forward(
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
            let r = k * v * v..(k + 1) * v * v;
            for (a, p) in att[r.clone()].iter_mut().zip(&self.apa[r]) {
                *a = 1.0 / (1.0 + (-(*a * sc)).exp()) + p;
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
                let (src, ld) = if s == 1 {
                    (x, tv)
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
                    (&*xr, tov)
                };
                mm(
                    par,
                    (cout, tov, cin),
                    out,
                    rm(0, tov),
                    true,
                    &r.w,
                    rm(0, cin),
                    src,
                    rm(0, ld),
                );
            }
        }
        relu(out);
        t_out
    }
}
