//! The optimiser of training.

use candle_core::{backprop::GradStore, Tensor, Var};

use crate::error::Result;
use crate::model::Model;

use super::config::OptimConfig;

/// SGD with (Nesterov) momentum and L2 weight decay, with PyTorch's update rule:
/// `d = g + wd·p; b = μ·b + d; p −= lr·(d + μ·b)` (Nesterov) or `lr·b`.
/// Written here because candle-nn's SGD has no momentum.
pub struct Sgd {
    vars: Vec<(String, Var)>,
    bufs: Vec<Option<Tensor>>,
    momentum: f64,
    weight_decay: f64,
    nesterov: bool,
}

impl Sgd {
    /// Optimises `vars`.
    pub fn new(vars: Vec<(String, Var)>, momentum: f64, weight_decay: f64, nesterov: bool) -> Self {
        let bufs = vec![None; vars.len()];
        Self {
            vars,
            bufs,
            momentum,
            weight_decay,
            nesterov,
        }
    }

    /// One update with learning rate `lr`.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let p = var.as_tensor();
            let mut d = if self.weight_decay != 0.0 {
                (g + (p * self.weight_decay)?)?
            } else {
                g.clone()
            };
            if self.momentum != 0.0 {
                let b = match &self.bufs[i] {
                    Some(b) => ((b * self.momentum)? + &d)?,
                    None => d.clone(),
                };
                d = if self.nesterov {
                    (&d + (&b * self.momentum)?)?
                } else {
                    b.clone()
                };
                self.bufs[i] = Some(b.detach());
            }
            var.set(&(p - (d * lr)?)?.detach())?;
        }
        Ok(())
    }

    /// Momentum buffers by variable name (for checkpoints).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        self.vars
            .iter()
            .zip(&self.bufs)
            .filter_map(|((n, _), b)| {
                b.as_ref()
                    .map(|b| (format!("train.momentum.{n}"), b.clone()))
            })
            .collect()
    }

    /// Restores momentum buffers saved by [`Sgd::state`].
    pub fn load_state(&mut self, extra: &std::collections::HashMap<String, Tensor>) {
        for (i, (n, _)) in self.vars.iter().enumerate() {
            self.bufs[i] = extra.get(&format!("train.momentum.{n}")).cloned();
        }
    }
}

/// The optimiser of `cfg` over `model`'s trainable variables, with empty momentum.
pub(super) fn fresh_sgd(cfg: &OptimConfig, model: &Model) -> Sgd {
    Sgd::new(
        model.trainable(),
        cfg.momentum,
        cfg.weight_decay,
        cfg.nesterov,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn nesterov_sgd_matches_hand_computation() {
        // One variable, loss = x²/2 ⇒ grad = x. With lr 0.1, μ 0.9, wd 1e-3, starting at 1:
        // d = 1 + 1e-3; b = d; p −= lr·(d + 0.9·b) = 1 − 0.1·1.9·1.001 = 0.80981. A second
        // step at p: d = 1.001·p, b = 0.9·b + d, p −= lr·(d + 0.9·b).
        let x = Var::new(&[1f32], &Device::Cpu).unwrap();
        let mut opt = Sgd::new(vec![("x".into(), x.clone())], 0.9, 1e-3, true);
        let grad_step = |opt: &mut Sgd| {
            let loss = (x.as_tensor().sqr().unwrap() * 0.5)
                .unwrap()
                .sum_all()
                .unwrap();
            opt.step(&loss.backward().unwrap(), 0.1).unwrap();
            x.as_tensor().to_vec1::<f32>().unwrap()[0] as f64
        };
        let p1 = grad_step(&mut opt);
        assert!((p1 - 0.80981).abs() < 1e-6, "{p1}");
        let d = 1.001 * p1;
        let b = 0.9 * 1.001 + d;
        let want = p1 - 0.1 * (d + 0.9 * b);
        let p2 = grad_step(&mut opt);
        assert!((p2 - want).abs() < 1e-6, "{p2} vs {want}");
    }
}
