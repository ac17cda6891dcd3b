//! Parameter loading with every BatchNorm folded into the conv in front of it, and the folded
//! layers it produces.

use std::cell::RefCell;
use std::collections::{BTreeSet, HashMap};

use candle_core::{DType, Tensor};
use gemm::Parallelism;

use crate::error::Error;
use crate::model::gemm::{mm, rm};
use crate::model::names::{self, Path};

const BN_EPS: f64 = crate::model::nn::BN_EPS;

/// A dense map over channels with its BatchNorm folded in: `y = W x + b`, `W [cout, cin]`.
#[derive(Debug, Clone)]
pub(super) struct Lin {
    pub(super) w: Vec<f32>,
    pub(super) b: Vec<f32>,
    pub(super) cin: usize,
}

/// A `k × 1` conv with BN folded: taps `w[j]` are `[cout, cin]` blocks (`j`-major).
#[derive(Debug, Clone)]
pub(super) struct TConv {
    pub(super) w: Vec<f32>,
    pub(super) b: Vec<f32>,
    pub(super) cout: usize,
    pub(super) cin: usize,
    pub(super) k: usize,
}

impl TConv {
    /// `dst [cout, t_out, V] += Σ_j W_j[:, col_off..col_off+cin] · shift_j(src)` where `src`
    /// is given as its `s` time phases (phase `p` holds frames `p, p+s, …` as `[cin, len_p, V]`
    /// at `phases[p]`), so that output frame `to` reads input frame `s·to + j − pad`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn accumulate(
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
pub(super) struct Params<'a> {
    vars: &'a HashMap<String, Tensor>,
    /// Every name fetched, so that tests can hold the loader to the candle model's variables.
    read: RefCell<BTreeSet<String>>,
}

impl<'a> Params<'a> {
    pub(super) fn new(vars: &'a HashMap<String, Tensor>) -> Self {
        Self {
            vars,
            read: RefCell::default(),
        }
    }

    /// The names fetched so far.
    #[cfg(test)]
    pub(super) fn read_names(&self) -> BTreeSet<String> {
        self.read.borrow().clone()
    }

    /// Parameter `name` as a flat vector, checked to have `shape`.
    pub(super) fn get(&self, name: &str, shape: &[usize]) -> crate::Result<Vec<f32>> {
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
        self.read.borrow_mut().insert(name.to_string());
        Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
    }

    /// Eval-mode `(scale, shift)` of the BatchNorm at `at`.
    pub(super) fn bn(&self, at: &Path, c: usize) -> crate::Result<(Vec<f64>, Vec<f64>)> {
        let g = self.get(&at.leaf(names::WEIGHT), &[c])?;
        let b = self.get(&at.leaf(names::BIAS), &[c])?;
        let m = self.get(&at.leaf(names::RUNNING_MEAN), &[c])?;
        let v = self.get(&at.leaf(names::RUNNING_VAR), &[c])?;
        let scale: Vec<f64> = (0..c)
            .map(|i| g[i] as f64 / (v[i] as f64 + BN_EPS).sqrt())
            .collect();
        let shift = (0..c)
            .map(|i| b[i] as f64 - m[i] as f64 * scale[i])
            .collect();
        Ok((scale, shift))
    }

    /// A conv weight `[cout, cin, k, 1]` (or `[cout, cin, 1, 1]`) at `conv`, optional bias,
    /// followed by the BN at `bn`, folded into taps `[k][cout][cin]`.
    pub(super) fn conv_bn(
        &self,
        conv: &Path,
        bias: bool,
        bn: Option<&Path>,
        (cout, cin, k): (usize, usize, usize),
    ) -> crate::Result<TConv> {
        let w = self.get(&conv.leaf(names::WEIGHT), &[cout, cin, k, 1])?;
        let b = if bias {
            self.get(&conv.leaf(names::BIAS), &[cout])?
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

    /// [`conv_bn`](Self::conv_bn) for a 1×1 conv.
    pub(super) fn lin_bn(
        &self,
        conv: &Path,
        bias: bool,
        bn: Option<&Path>,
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

    /// The bias-free conv and BN of a `Sequential(conv, bn)` at `at` ([`ConvBn`]), folded.
    ///
    /// [`ConvBn`]: crate::model::nn::ConvBn
    pub(super) fn seq_conv_bn(
        &self,
        at: &Path,
        dims: (usize, usize, usize),
    ) -> crate::Result<TConv> {
        let bn = at.pp(names::SEQ_BN);
        self.conv_bn(&at.pp(names::SEQ_CONV), false, Some(&bn), dims)
    }

    /// [`seq_conv_bn`](Self::seq_conv_bn) for a 1×1 conv.
    pub(super) fn seq_lin_bn(&self, at: &Path, cout: usize, cin: usize) -> crate::Result<Lin> {
        let bn = at.pp(names::SEQ_BN);
        self.lin_bn(&at.pp(names::SEQ_CONV), false, Some(&bn), cout, cin)
    }
}
