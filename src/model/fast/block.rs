//! The encoder blocks: graph conv (PGCN's and 2s-AGCN's attention conv, ST-GCN's fixed one),
//! temporal conv and residual on folded weights.

use gemm::Parallelism;

use crate::model::EncoderKind;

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

/// Where a block's adjacency comes from.
#[derive(Debug, Clone)]
enum Graph {
    /// `apa + sigmoid(s_k · θᵀφ / (ce·T))` (PGCN); the scale is applied per call as T varies.
    Sigmoid {
        /// theta rows (`K·ce`) then phi rows, `[2·K·ce, cin]`.
        thph: Lin,
        s: [f32; K_SUB],
    },
    /// `apa + softmax_u(θᵀφ / (ce·T))` (2s-AGCN), the softmax over each column's sources.
    Softmax { thph: Lin },
    /// `apa` alone (ST-GCN's `A ⊙ M`); the conv's bias reaches node `w` as
    /// `Σ_k b_k colsum_k[w]`, folded with the BN into `node_bias [cout, V]`.
    Fixed { node_bias: Vec<f32> },
}

/// One encoder block with its BatchNorms folded.
#[derive(Debug, Clone)]
pub(super) struct Block {
    cin: usize,
    cout: usize,
    ce: usize,
    stride: usize,
    graph: Graph,
    /// `A + PA` (attention convs) or `A ⊙ M` (ST-GCN), `[K, V, V]`.
    apa: Vec<f32>,
    /// Whether the graph conv adds its input back when there is no down path (not ST-GCN).
    gcn_identity: bool,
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
        kind: EncoderKind,
    ) -> crate::Result<Self> {
        let gcn = at.pp(names::GCN);
        let ce = cout / 4;
        let (graph, apa, gw, down) = match kind {
            EncoderKind::Stgcn => {
                let (graph, apa, gw) = Self::load_fixed(p, &gcn, cin, cout, a, v)?;
                (graph, apa, gw, None)
            }
            _ => Self::load_attention(p, &gcn, cin, cout, a, v, kind)?,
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
            gcn_identity: kind != EncoderKind::Stgcn,
            graph,
            apa,
            gw,
            down,
            tcn,
            res,
        })
    }

    /// PGCN's or 2s-AGCN's graph conv: θ, φ, `A + PA`, the subset-stacked weight and bias with
    /// the BN folded, and the down path.
    #[allow(clippy::type_complexity)]
    fn load_attention(
        p: &Params,
        gcn: &Path,
        cin: usize,
        cout: usize,
        a: &[f32],
        v: usize,
        kind: EncoderKind,
    ) -> crate::Result<(Graph, Vec<f32>, Lin, Option<Lin>)> {
        let ce = cout / 4;
        let kc = K_SUB * ce;
        let th = p.lin_bn(&gcn.pp(names::THETA), true, None, kc, cin)?;
        let ph = p.lin_bn(&gcn.pp(names::PHI), true, None, kc, cin)?;
        let thph = Lin {
            w: [th.w, ph.w].concat(),
            b: [th.b, ph.b].concat(),
            cin,
        };
        let graph = if kind == EncoderKind::Agcn {
            Graph::Softmax { thph }
        } else {
            let sv = p.get(&gcn.leaf(names::ATT_SCALE), &[K_SUB])?;
            Graph::Sigmoid {
                thph,
                s: [sv[0], sv[1], sv[2]],
            }
        };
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
        Ok((graph, apa, gw, down))
    }

    /// ST-GCN's graph conv: `A ⊙ M`, the conv `[K·Cout, Cin]` restacked as `[Cout, K·Cin]`
    /// with the BN folded, and the per-node bias.
    fn load_fixed(
        p: &Params,
        gcn: &Path,
        cin: usize,
        cout: usize,
        a: &[f32],
        v: usize,
    ) -> crate::Result<(Graph, Vec<f32>, Lin)> {
        let m = p.get(&gcn.leaf(names::EDGE_IMPORTANCE), &[K_SUB, v, v])?;
        let adj: Vec<f32> = a.iter().zip(&m).map(|(x, y)| x * y).collect();
        let conv = gcn.pp(names::CONV);
        let w = p.get(&conv.leaf(names::WEIGHT), &[K_SUB * cout, cin, 1, 1])?;
        let b = p.get(&conv.leaf(names::BIAS), &[K_SUB * cout])?;
        let (scale, shift) = p.bn(&gcn.pp(names::BN), cout)?;
        let mut gwv = vec![0f32; cout * K_SUB * cin];
        for o in 0..cout {
            for k in 0..K_SUB {
                for c in 0..cin {
                    gwv[o * K_SUB * cin + k * cin + c] =
                        (w[(k * cout + o) * cin + c] as f64 * scale[o]) as f32;
                }
            }
        }
        let mut node_bias = vec![0f32; cout * v];
        for o in 0..cout {
            for wn in 0..v {
                let mut acc = 0f64;
                for k in 0..K_SUB {
                    let colsum: f64 = (0..v).map(|u| adj[(k * v + u) * v + wn] as f64).sum();
                    acc += b[k * cout + o] as f64 * colsum;
                }
                node_bias[o * v + wn] = (acc * scale[o]) as f32;
            }
        }
        let gw = Lin {
            w: gwv,
            b: shift.iter().map(|&x| x as f32).collect(),
            cin: K_SUB * cin,
        };
        Ok((Graph::Fixed { node_bias }, adj, gw))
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
        let thph_w = match &self.graph {
            Graph::Sigmoid { thph, .. } | Graph::Softmax { thph } => Some(thph),
            Graph::Fixed { .. } => None,
        };
        if let Some(tp) = thph_w {
            // theta and phi in one GEMM.
            let thph = take(&mut ws.thph, 2 * kc * tv);
            fill_rows(thph, tv, tv, &tp.b);
            mm(
                par,
                (2 * kc, tv, cin),
                thph,
                rm(0, tv),
                true,
                &tp.w,
                rm(0, cin),
                x,
                rm(0, tv),
            );
            // att_k[u, w] = Σ_{e,t} theta_k[e, t, u] phi_k[e, t, w]: Theta_k is [ce·T, V] as
            // stored.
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
            match &self.graph {
                Graph::Sigmoid { s, .. } => {
                    for (k, sk) in s.iter().enumerate() {
                        let sc = sk * norm;
                        let r = k * v * v..(k + 1) * v * v;
                        for (a, p) in att[r.clone()].iter_mut().zip(&self.apa[r]) {
                            *a = 1.0 / (1.0 + (-(*a * sc)).exp()) + p;
                        }
                    }
                }
                _ => {
                    // Softmax over the source u of each column w.
                    for k in 0..K_SUB {
                        let base = k * v * v;
                        for w in 0..v {
                            let col = |u: usize| base + u * v + w;
                            let mx = (0..v).map(|u| att[col(u)] * norm).fold(f32::MIN, f32::max);
                            let mut sum = 0f32;
                            for u in 0..v {
                                let e = (att[col(u)] * norm - mx).exp();
                                att[col(u)] = e;
                                sum += e;
                            }
                            for u in 0..v {
                                att[col(u)] = att[col(u)] / sum + self.apa[col(u)];
                            }
                        }
                    }
                }
            }
        }
        let adj: &[f32] = if thph_w.is_some() { &ws.att } else { &self.apa };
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
                adj,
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
            None if self.gcn_identity => {
                for (a, b) in g.iter_mut().zip(&x[..cout * tv]) {
                    *a += b;
                }
            }
            None => {}
        }
        if let Graph::Fixed { node_bias } = &self.graph {
            for (o, rows) in g.chunks_exact_mut(tv).enumerate() {
                let nb = &node_bias[o * v..(o + 1) * v];
                for row in rows.chunks_exact_mut(v) {
                    for (a, b) in row.iter_mut().zip(nb) {
                        *a += b;
                    }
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
