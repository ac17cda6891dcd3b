//! The model behind the online pipeline: frames in the stream's `[t, V, 3]` layout in,
//! per-frame logits and features out. The node, the replay and the trainer's validation all
//! go through [`batch_input`], so frames reach the network the same way everywhere.

use candle_core::{Device, Tensor};

use super::{Epgcn, Mode};
use crate::error::{Error, Result};
use crate::stream::{WindowModel, WindowOutput};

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

/// Eval-mode EPGCN as a [`WindowModel`].
pub struct Runner {
    net: Epgcn,
    device: Device,
}

impl Runner {
    /// Wraps a model (its weights are shared, not copied).
    pub fn new(net: Epgcn, device: Device) -> Self {
        Self { net, device }
    }

    /// The network.
    pub fn net(&self) -> &Epgcn {
        &self.net
    }
}

impl WindowModel for Runner {
    fn infer(&mut self, coords: &[f32], t: usize) -> Result<WindowOutput> {
        let x = batch_input(&[coords], t, self.net.num_nodes(), &self.device)?;
        let out = self.net.forward_t(&x, Mode::Eval)?;
        Ok(WindowOutput {
            logits: out.logits.squeeze(0)?.flatten_all()?.to_vec1::<f32>()?,
            feat: out.feat.squeeze(0)?.flatten_all()?.to_vec1::<f32>()?,
        })
    }

    fn num_classes(&self) -> usize {
        self.net.config().num_classes()
    }

    fn feat_dim(&self) -> usize {
        self.net.config().feat_dim()
    }
}
