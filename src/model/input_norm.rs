//! Input normalisation that a node without training variance cannot saturate.
//!
//! The input BatchNorm ([`names::data_bn`](super::names::data_bn)) divides every coordinate channel by its running
//! standard deviation. A node that never varied in training (an object that never appeared,
//! a joint that was never detected) has a running variance that has decayed to ~0, so any
//! value it shows at run time is multiplied by up to `1/sqrt(eps)` (or far more, when the
//! variance has not reached eps yet) and saturates the network.
//!
//! Such a channel is *pinned*: its eval-mode output is its BN bias, the value it had in every
//! training step. During training, batch statistics map a constant channel to exactly that
//! bias (`x − mean = 0`), so pinning reproduces the training regime bit for bit for the
//! channel; the weights after it never learned to read any other value of it. Channels that
//! did vary in training are untouched, so the normal path (and the golden parity) is the same.
//!
//! "Never varied" is relative, so that the rule holds in mm (Bimacs) and in m (H2O): a channel
//! is pinned when its running variance is at most [`UNTRAINED_REL_VAR`] times the median
//! running variance of the input channels.

use candle_core::{Result, Tensor};

/// A channel whose running variance is at most this fraction of the median channel variance
/// counts as untrained (its standard deviation is below 1 % of a typical channel's).
///
/// On the shipped Bimacs model the smallest trained channel sits at 9 % of the median and the
/// never-seen sponge at 1e-34, so the rule has three orders of magnitude of margin each way.
pub const UNTRAINED_REL_VAR: f64 = 1e-4;

/// Which channels are untrained, by the rule of the module docs.
pub fn untrained_channels(running_var: &[f32]) -> Vec<bool> {
    let mut sorted: Vec<f32> = running_var
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    if sorted.is_empty() {
        return vec![false; running_var.len()];
    }
    sorted.sort_by(f32::total_cmp);
    let median = sorted[sorted.len() / 2] as f64;
    let floor = UNTRAINED_REL_VAR * median;
    running_var
        .iter()
        .map(|&v| median > 0.0 && (v as f64) <= floor)
        .collect()
}

/// Pins the untrained channels of an eval-mode affine map `y = scale·x + shift` in place:
/// `scale = 0`, `shift = bias`.
pub fn pin_untrained(scale: &mut [f64], shift: &mut [f64], running_var: &[f32], bias: &[f32]) {
    for (i, pinned) in untrained_channels(running_var).into_iter().enumerate() {
        if pinned {
            scale[i] = 0.0;
            shift[i] = bias[i] as f64;
        }
    }
}

/// [`pin_untrained`] on tensors (`[C]` each), for the candle model.
pub fn pin_untrained_tensors(
    scale: &Tensor,
    shift: &Tensor,
    running_var: &Tensor,
    bias: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let mask = untrained_channels(&running_var.to_vec1::<f32>()?);
    if !mask.iter().any(|&m| m) {
        return Ok((scale.clone(), shift.clone()));
    }
    let keep: Vec<f32> = mask.iter().map(|&m| if m { 0.0 } else { 1.0 }).collect();
    let keep = Tensor::from_vec(keep, mask.len(), scale.device())?.to_dtype(scale.dtype())?;
    let drop = keep.affine(-1.0, 1.0)?;
    let scale = (scale * &keep)?;
    let shift = ((shift * &keep)? + (bias * &drop)?)?;
    Ok((scale, shift))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_dead_channels_are_pinned() {
        let var = [2.5e4f32, 5e-30, 3e3, 8e4, 0.0, 1.0];
        assert_eq!(
            untrained_channels(&var),
            vec![false, true, false, false, true, false]
        );
        // A fresh model (all variances 1) pins nothing.
        assert!(!untrained_channels(&[1.0; 9]).iter().any(|&m| m));
        let (mut sc, mut sh) = (vec![2.0; 6], vec![0.5; 6]);
        pin_untrained(&mut sc, &mut sh, &var, &[7.0; 6]);
        assert_eq!(sc, vec![2.0, 0.0, 2.0, 2.0, 0.0, 2.0]);
        assert_eq!(sh, vec![0.5, 7.0, 0.5, 0.5, 7.0, 0.5]);
    }
}
