//! Element-wise and reduction kernels on raw `[C, T, V]` buffers, between the GEMMs.

/// Fills `rows` rows of length `n` (row stride `ld`) with the per-row bias.
pub(super) fn fill_rows(dst: &mut [f32], ld: usize, n: usize, bias: &[f32]) {
    for (o, &b) in bias.iter().enumerate() {
        dst[o * ld..o * ld + n].fill(b);
    }
}

/// In-place ReLU.
pub(super) fn relu(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// Nearest resize along time of `[C, t_in, V]` into `[C, t_out, V]` (`src = ⌊d·t_in/t_out⌋`,
/// as [`crate::model::nn::resize_t`]).
pub(super) fn resize_into(
    src: &[f32],
    c: usize,
    t_in: usize,
    v: usize,
    t_out: usize,
    dst: &mut [f32],
) {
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
pub(super) fn node_mean_into(
    src: &[f32],
    c: usize,
    t: usize,
    v: usize,
    dst: &mut [f32],
    ld: usize,
) {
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
pub(super) fn flush_denormals(x: &mut [f32]) {
    for v in x.iter_mut() {
        if v.abs() < f32::MIN_POSITIVE {
            *v = 0.0;
        }
    }
}

/// In-place softmax of a contiguous row, subnormal results flushed to zero (see
/// [`flush_denormals`]).
pub(super) fn softmax_row(x: &mut [f32]) {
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
