//! The unit of data: one recording as the ROS messages a robot would see ([`Take`]), and the
//! part of the evaluation protocol it belongs to ([`Split`]). A leaf module, so that the
//! stream, the bags and the data sources can all speak of takes without depending on each
//! other.

use std::collections::BTreeMap;

use crate::msg::{FrameLabel, Objects, Skeleton};

/// Which part of the evaluation protocol a take belongs to.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    /// Lower-case name used in folders and bag metadata.
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
    /// Parses `train`, `val` or `test`.
    pub fn parse(s: &str) -> Option<Split> {
        match s {
            "train" => Some(Split::Train),
            "val" | "validation" => Some(Split::Val),
            "test" => Some(Split::Test),
            _ => None,
        }
    }
}

/// One recording: per-frame skeleton and object messages, with optional ground truth.
///
/// `skeletons[i]`, `objects[i]` and `labels[i]` need not share stamps (real sensors do not);
/// the stream's time sync pairs them. `labels` may be empty (no ground truth).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Take {
    /// Stable name, unique within a data set (used for file names and reports).
    pub name: String,
    /// Layout name (`bimacs`, `h2o`).
    pub layout: String,
    pub split: Option<Split>,
    pub subject: Option<String>,
    /// Free-form provenance written to the bag's metadata (seed, knobs, source paths).
    pub meta: BTreeMap<String, String>,
    pub skeletons: Vec<Skeleton>,
    pub objects: Vec<Objects>,
    pub labels: Vec<FrameLabel>,
}
