//! The optimiser of training: SGD with momentum and weight decay, and its per-epoch learning
//! rate.

use std::collections::HashMap;

use candle_core::{backprop::GradStore, Tensor, Var};

use crate::error::Result;

use super::config::OptimConfig;

/// Hyper-parameters of [`Sgd`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SgdConfig {
    /// Learning rate of epoch 0.
    pub lr: f64,
    /// Learning rate factor per epoch (1: constant).
    pub lr_decay: f64,
    /// Momentum μ (0: none).
    pub momentum: f64,
    /// L2 weight decay added to every gradient.
    pub weight_decay: f64,
    /// Nesterov momentum instead of the classical one.
    pub nesterov: bool,
}

impl From<&OptimConfig> for SgdConfig {
    fn from(c: &OptimConfig) -> Self {
        Self {
            lr: c.lr,
            lr_decay: c.lr_decay,
            momentum: c.momentum,
            weight_decay: c.weight_decay,
            nesterov: c.nesterov,
        }
    }
}

impl SgdConfig {
    /// The learning rate of `epoch` (from 0): `lr · lr_decay^epoch`.
    pub fn lr_at(&self, epoch: usize) -> f64 {
        self.lr * self.lr_decay.powi(epoch as i32)
    }
}

/// SGD with (Nesterov) momentum and L2 weight decay, with PyTorch's update rule:
/// `d = g + wd·p; b = μ·b + d; p −= lr·(d + μ·b)` (Nesterov) or `lr·b`, and an exponential
/// learning rate decay per epoch. Written here because candle-nn's SGD has no momentum.
pub struct Sgd {
    vars: Vec<(String, Var)>,
    bufs: Vec<Option<Tensor>>,
    cfg: SgdConfig,
    lr: f64,
}

impl Sgd {
    /// Optimises `vars`, with empty momentum, at the learning rate of epoch 0.
    pub fn new(vars: Vec<(String, Var)>, cfg: SgdConfig) -> Self {
        let bufs = vec![None; vars.len()];
        Self {
            vars,
            bufs,
            cfg,
            lr: cfg.lr_at(0),
        }
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &SgdConfig {
        &self.cfg
    }

    /// The learning rate the next update uses.
    pub fn lr(&self) -> f64 {
        self.lr
    }

    /// Moves the schedule to `epoch` (from 0).
    pub fn set_epoch(&mut self, epoch: usize) {
        self.lr = self.cfg.lr_at(epoch);
    }

    /// One update of every variable that has a gradient in `grads`.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        let SgdConfig {
            momentum,
            weight_decay,
            nesterov,
            ..
        } = self.cfg;
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let p = var.as_tensor();
            let mut d = if weight_decay != 0.0 {
                (g + (p * weight_decay)?)?
            } else {
                g.clone()
            };
            if momentum != 0.0 {
                let b = match &self.bufs[i] {
                    Some(b) => ((b * momentum)? + &d)?,
                    None => d.clone(),
                };
                d = if nesterov {
                    (&d + (&b * momentum)?)?
                } else {
                    b.clone()
                };
                self.bufs[i] = Some(b.detach());
            }
            var.set(&(p - (d * self.lr)?)?.detach())?;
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
    pub fn load_state(&mut self, extra: &HashMap<String, Tensor>) {
        for (i, (n, _)) in self.vars.iter().enumerate() {
            self.bufs[i] = extra.get(&format!("train.momentum.{n}")).cloned();
        }
    }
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
        let cfg = SgdConfig {
            lr: 0.1,
            lr_decay: 1.0,
            momentum: 0.9,
            weight_decay: 1e-3,
            nesterov: true,
        };
        let mut opt = Sgd::new(vec![("x".into(), x.clone())], cfg);
        let grad_step = |opt: &mut Sgd| {
            let loss = (x.as_tensor().sqr().unwrap() * 0.5)
                .unwrap()
                .sum_all()
                .unwrap();
            opt.step(&loss.backward().unwrap()).unwrap();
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

    #[test]
    fn learning_rate_decays_per_epoch() {
        let cfg = SgdConfig {
            lr: 0.05,
            lr_decay: 0.95,
            momentum: 0.9,
            weight_decay: 0.0,
            nesterov: false,
        };
        let mut opt = Sgd::new(Vec::new(), cfg);
        assert_eq!(opt.lr(), 0.05);
        opt.set_epoch(2);
        assert!((opt.lr() - 0.045125).abs() < 1e-15, "{}", opt.lr());
        opt.set_epoch(0);
        assert_eq!(opt.lr(), 0.05);
    }
}
