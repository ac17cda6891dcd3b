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

/// One input message of a take, borrowed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TakeMessage<'a> {
    /// A skeleton frame.
    Skeleton(&'a Skeleton),
    /// Object centres.
    Objects(&'a Objects),
    /// Ground truth.
    Label(&'a FrameLabel),
}

fn clamp_ns(ns: i64) -> u64 {
    // Log times are unsigned; stamps before the clock's epoch are clamped to it.
    u64::try_from(ns).unwrap_or(0)
}

/// A take's messages in arrival order, with the log time each gets in its bag: a merge by
/// stamp that keeps each topic's own order (so a stamp that goes backwards inside a topic
/// still reaches, and is counted by, the assembler), skeleton before objects before label on
/// equal stamps. Log times never decrease: a message whose stamp is earlier than the one
/// before it is logged at that earlier message's time, as a recorder would log it.
pub fn take_arrivals(take: &Take) -> Vec<(u64, TakeMessage<'_>)> {
    let n = take.skeletons.len() + take.objects.len() + take.labels.len();
    let mut out = Vec::with_capacity(n);
    let (mut i, mut j, mut k) = (0, 0, 0);
    let mut log = 0u64;
    loop {
        let heads = [
            take.skeletons.get(i).map(|m| m.header.stamp.to_nanos()),
            take.objects.get(j).map(|m| m.header.stamp.to_nanos()),
            take.labels.get(k).map(|m| m.stamp.to_nanos()),
        ];
        // The first of the smallest head stamps: ties go to the earlier topic.
        let Some((which, stamp)) = heads
            .iter()
            .enumerate()
            .filter_map(|(w, s)| s.map(|s| (w, s)))
            .min_by_key(|&(w, s)| (s, w))
        else {
            break;
        };
        log = log.max(clamp_ns(stamp));
        let msg = match which {
            0 => {
                i += 1;
                TakeMessage::Skeleton(&take.skeletons[i - 1])
            }
            1 => {
                j += 1;
                TakeMessage::Objects(&take.objects[j - 1])
            }
            _ => {
                k += 1;
                TakeMessage::Label(&take.labels[k - 1])
            }
        };
        out.push((log, msg));
    }
    out
}
