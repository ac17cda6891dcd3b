//! Windows in the stream's `[t, V, 3]` layout as the network's input. The runtime's engines
//! and the trainer's validation all go through [`batch_input`], so frames reach the network
//! the same way everywhere.

use candle_core::{Device, Tensor};

use crate::error::{Error, Result};

/// Stacks windows of `[t, V, 3]` coordinates into the network input `[N, 3, t, V]`.
pub fn batch_input(windows: &[&[f32]], t: usize, v: usize, device: &Device) -> Result<Tensor> {
    let n = windows.len();
    let mut flat = Vec::with_capacity(n * t * v * 3);
    for w in windows {
        if w.len() != t * v * 3 {
            return Err(Error::Input(format!(
                "window of {} values, expected {t}×{v}×3",
                w.len()
            )));
        }
        flat.extend_from_slice(w);
    }
    let x = Tensor::from_vec(flat, (n, t, v, 3), device)?;
    Ok(x.permute((0, 3, 1, 2))?.contiguous()?)
}
