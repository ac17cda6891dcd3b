//! GEMM on strided views of plain `f32` slices: the one matrix-multiply primitive of the fast
//! eval engine ([`super::fast`]) and of the training ops ([`super::ops`]).
//!
//! A view places a matrix inside a slice by offset and row/column strides, so that time shifts,
//! transposes and subset-major layouts of the `[C, T, V]` maps are read and written in place,
//! with no im2col copy. The kernels are the `gemm` crate's (the ones candle's own CPU matmul
//! uses).

/// How [`mm`] spreads over threads (the `gemm` crate's setting).
pub use gemm::Parallelism;

/// Where a matrix sits in a slice: element `(i, j)` is at `off + i·rs + j·cs`.
#[derive(Debug, Clone, Copy)]
pub struct View {
    /// Offset of element `(0, 0)`.
    pub off: usize,
    /// Row stride.
    pub rs: usize,
    /// Column stride.
    pub cs: usize,
}

/// A row-major matrix with `ld` elements per row, starting at `off`.
pub fn rm(off: usize, ld: usize) -> View {
    View { off, rs: ld, cs: 1 }
}

/// One past the largest index a `rows × cols` view touches (`usize::MAX` if that overflows).
pub fn span(v: View, rows: usize, cols: usize) -> usize {
    if rows == 0 || cols == 0 {
        return 0;
    }
    (rows - 1)
        .checked_mul(v.rs)
        .and_then(|r| (cols - 1).checked_mul(v.cs).and_then(|c| r.checked_add(c)))
        .and_then(|e| e.checked_add(v.off))
        .and_then(|e| e.checked_add(1))
        .unwrap_or(usize::MAX)
}

/// Whether distinct elements of a `rows × cols` view sit at distinct indices (one stride is 1
/// and the other steps over a whole row or column), as a destination written by several
/// threads must.
fn distinct(v: View, rows: usize, cols: usize) -> bool {
    rows <= 1 && (cols <= 1 || v.cs >= 1)
        || cols <= 1 && v.rs >= 1
        || v.cs == 1 && v.rs >= cols
        || v.rs == 1 && v.cs >= rows
}

/// `dst[m×n] = (acc ? dst : 0) + lhs[m×k] · rhs[k×n]`.
#[allow(clippy::too_many_arguments)]
pub fn mm(
    par: Parallelism,
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    d: View,
    acc: bool,
    lhs: &[f32],
    l: View,
    rhs: &[f32],
    r: View,
) {
    if m == 0 || n == 0 {
        return;
    }
    // The views are computed from the model's own shapes; a violation is a bug, and the checks
    // are what makes the raw-pointer call below sound.
    assert!(span(d, m, n) <= dst.len(), "gemm dst view out of bounds");
    assert!(distinct(d, m, n), "gemm dst view overlaps itself");
    assert!(span(l, m, k) <= lhs.len(), "gemm lhs view out of bounds");
    assert!(span(r, k, n) <= rhs.len(), "gemm rhs view out of bounds");
    if k == 0 {
        if !acc {
            for i in 0..m {
                for j in 0..n {
                    dst[d.off + i * d.rs + j * d.cs] = 0.0;
                }
            }
        }
        return;
    }
    // SAFETY: all three views lie inside their slices and the destination's elements are
    // distinct (checked above, with overflow-checked spans), so no two threads of the GEMM write
    // one element; `dst` is a unique borrow and so cannot alias `lhs` or `rhs`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr().add(d.off),
            d.cs as isize,
            d.rs as isize,
            acc,
            lhs.as_ptr().add(l.off),
            l.cs as isize,
            l.rs as isize,
            rhs.as_ptr().add(r.off),
            r.cs as isize,
            r.rs as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            par,
        )
    }
}

/// Grows `v` to at least `n` elements and returns the first `n`.
pub fn take(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    if v.len() < n {
        v.resize(n, 0.0);
    }
    &mut v[..n]
}

/// Splits `[c, t, v]` into its `s` time phases, stored one after the other; returns each
/// phase's `(offset, length)`.
pub fn split_phases(
    src: &[f32],
    c: usize,
    t: usize,
    v: usize,
    s: usize,
    dst: &mut Vec<f32>,
) -> Vec<(usize, usize)> {
    let dst = take(dst, c * t * v);
    let mut out = Vec::with_capacity(s);
    let mut off = 0;
    for p in 0..s {
        let len = if p < t { (t - p).div_ceil(s) } else { 0 };
        for ch in 0..c {
            for i in 0..len {
                let so = (ch * t + p + i * s) * v;
                let d = off + (ch * len + i) * v;
                dst[d..d + v].copy_from_slice(&src[so..so + v]);
            }
        }
        out.push((off, len));
        off += c * len * v;
    }
    out
}
