//! The model's parameter names, in one place for the candle layers (which use the segments
//! below as `VarBuilder` paths) and for code that reads parameters by their full names (the
//! fast engine's loader, checkpoints).
//!
//! The names are the reference PyTorch implementation's, one to one: that is what lets its
//! checkpoints and golden tensors map onto this model, so a segment here changes only together
//! with the reference.

use std::fmt;

// ------------------------------------------------------------------------------------------
// Tensor names inside a layer

/// A conv's or BatchNorm's weight (the BN scale).
pub const WEIGHT: &str = "weight";
/// A conv's or BatchNorm's bias (the BN shift).
pub const BIAS: &str = "bias";
/// A BatchNorm's running mean (a statistic, not trained).
pub const RUNNING_MEAN: &str = "running_mean";
/// A BatchNorm's running variance (a statistic, not trained).
pub const RUNNING_VAR: &str = "running_var";

/// The conv of a `Sequential(conv, bn)` ([`super::nn::ConvBn`], the TPP branches).
pub const SEQ_CONV: &str = "0";
/// The BatchNorm of a `Sequential(conv, bn)`.
pub const SEQ_BN: &str = "1";

// ------------------------------------------------------------------------------------------
// Top level

/// The encoder ([`super::encoder::Encoder`]).
pub const ENCODER: &str = "encoder";
/// The decoder on the encoder taps (TEU or JPU).
pub const DECODER: &str = "decoder";
/// The temporal pyramid pooling head ([`super::decoder::Tpp`]).
pub const TPP: &str = "tpp";
/// The classifier on the TPP output.
pub const CLS: &str = "cls";

// ------------------------------------------------------------------------------------------
// Encoder

/// The input BatchNorm over `V·C` channels, inside [`ENCODER`].
pub const DATA_BN: &str = "data_bn";

/// Encoder block `i` (0-based), inside [`ENCODER`].
pub fn block(i: usize) -> String {
    format!("blocks.{i}")
}

/// A block's adaptive graph conv.
pub const GCN: &str = "gcn";
/// A block's temporal conv, a `unit_tcn` ([`CONV`] then [`BN`]).
pub const TCN: &str = "tcn";
/// A block's residual where shape or stride change, also a `unit_tcn`.
pub const RES: &str = "res";

/// The graph conv's embedding whose transpose meets [`PHI`] in the attention.
pub const THETA: &str = "theta";
/// The graph conv's second embedding.
pub const PHI: &str = "phi";
/// The graph conv's per-subset attention scale `[K]`.
pub const ATT_SCALE: &str = "s";
/// The graph conv's learned additive adjacency `[K, V, V]`.
pub const PA: &str = "PA";
/// The graph conv's 1×1 conv weight over the stacked subsets `[Cout, K·Cin, 1, 1]`.
pub const GCN_WEIGHT: &str = "w";
/// The graph conv's per-subset biases `[K, Cout]`.
pub const GCN_BIAS: &str = "b";
/// The BatchNorm after a graph conv or a `unit_tcn` conv.
pub const BN: &str = "bn";
/// The conv of the graph conv's down path (where `Cin ≠ Cout`).
pub const DOWN_CONV: &str = "down.0";
/// The BatchNorm of the graph conv's down path.
pub const DOWN_BN: &str = "down.1";
/// The conv of a `unit_tcn`, and ST-GCN's graph conv (`[K·Cout, Cin, 1, 1]`, subset-major
/// output channels, as ST-GCN's `ConvTemporalGraphical.conv`).
pub const CONV: &str = "conv";
/// CTR-GCN's refinement weight `α` `[1]` (its `unit_gcn.alpha`).
pub const CTR_ALPHA: &str = "alpha";
/// ST-GCN's learned edge importance `[K, V, V]` that scales the partition (ST-GCN keeps it
/// in a model-level list, `edge_importance.{i}`; here it sits in block `i`'s graph conv).
pub const EDGE_IMPORTANCE: &str = "edge_importance";

// ------------------------------------------------------------------------------------------
// Decoders

/// TEU's attention logits over the coarse time axis.
pub const TEU_CONV_A: &str = "conv_a";
/// TEU's gated values.
pub const TEU_CONV_B: &str = "conv_b";
/// TEU's fine map over the upsampled taps.
pub const TEU_CONV_D: &str = "conv_d";
/// TEU's query map.
pub const TEU_CONV_DT: &str = "conv_dt";

/// JPU's projection of tap `i` (G4, G7, G10).
pub fn jpu_proj(i: usize) -> String {
    format!("proj.{i}")
}

/// JPU's separable branch `i`.
pub fn jpu_sep(i: usize) -> String {
    format!("sep.{i}")
}

/// A separable branch's depthwise conv.
pub const SEP_DW: &str = "dw";
/// The BatchNorm after the depthwise conv.
pub const SEP_DW_BN: &str = "dw_bn";
/// A separable branch's pointwise conv (followed by [`BN`]).
pub const SEP_PW: &str = "pw";

/// TPP's pooling branch `i` (bins 1, 2, 3, 6), a `Sequential(node conv, bn)`.
pub fn tpp_branch(i: usize) -> String {
    format!("branches.{i}")
}

/// TPP's fusion conv.
pub const TPP_FUSE: &str = "fuse";

// ------------------------------------------------------------------------------------------
// Full names

/// A dotted parameter path, built one segment at a time as `VarBuilder::pp` builds its prefix.
#[derive(Debug, Clone, Default, PartialEq, Eq, Hash)]
pub struct Path(String);

impl Path {
    /// The empty path (the model itself).
    pub fn root() -> Self {
        Self::default()
    }

    /// This path extended by `segment` (which may itself hold dots).
    pub fn pp(&self, segment: impl AsRef<str>) -> Self {
        let s = segment.as_ref();
        if self.0.is_empty() {
            Self(s.to_string())
        } else {
            Self(format!("{}.{s}", self.0))
        }
    }

    /// The full name of tensor `name` under this path.
    pub fn leaf(&self, name: &str) -> String {
        self.pp(name).0
    }

    /// The path as a string.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for Path {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// The encoder.
pub fn encoder() -> Path {
    Path::root().pp(ENCODER)
}

/// The input BatchNorm.
pub fn data_bn() -> Path {
    encoder().pp(DATA_BN)
}

/// Encoder block `i`.
pub fn encoder_block(i: usize) -> Path {
    encoder().pp(block(i))
}

/// The decoder.
pub fn decoder() -> Path {
    Path::root().pp(DECODER)
}

/// The TPP head.
pub fn tpp() -> Path {
    Path::root().pp(TPP)
}

/// The classifier.
pub fn cls() -> Path {
    Path::root().pp(CLS)
}

/// True for a BatchNorm statistic (a buffer, not a trained parameter).
pub fn is_statistic(name: &str) -> bool {
    name.rsplit_once('.').is_some_and(|(_, leaf)| {
        leaf == RUNNING_MEAN
            || leaf == RUNNING_VAR
            || leaf == super::tfgcn::SN_U
            || leaf == super::tfgcn::SN_V
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_join_like_var_builder() {
        assert_eq!(data_bn().leaf(RUNNING_VAR), "encoder.data_bn.running_var");
        assert_eq!(
            encoder_block(4).pp(GCN).pp(DOWN_BN).leaf(WEIGHT),
            "encoder.blocks.4.gcn.down.1.weight"
        );
        assert_eq!(cls().leaf(BIAS), "cls.bias");
        assert!(is_statistic("tpp.fuse.1.running_mean"));
        assert!(!is_statistic("tpp.fuse.1.weight"));
        assert!(!is_statistic("running_var"));
    }
}
