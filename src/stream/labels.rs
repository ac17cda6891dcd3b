//! Ground truth for frames: the `FrameLabel` nearest in time within the slop.
//!
//! Labels and frames come from different messages with their own stamps, in any order (a
//! labelling tool may publish late, or all at the end), so a frame's truth is settled only
//! once the stream's labels are in: [`LabelTable`] collects them and is asked afterwards.
//! Training ([`super::assemble_take`]) and the replay use this one rule.

use crate::msg::FrameLabel;

use super::RejectCounts;

/// Logs the first few occurrences of a reason as warnings and the rest at debug level.
fn report(count: u64, what: std::fmt::Arguments<'_>) {
    if count <= 3 {
        tracing::warn!("{what}");
    } else {
        tracing::debug!("{what}");
    }
}

/// The ground-truth labels of one stream, sorted by stamp (see the module docs).
#[derive(Debug, Clone)]
pub struct LabelTable {
    /// (stamp ns, layout class id or −1), sorted by stamp; equal stamps in arrival order.
    entries: Vec<(i64, i64)>,
    num_classes: usize,
    slop_ns: i64,
}

impl LabelTable {
    /// An empty table for a layout of `num_classes` classes; a label pairs with a frame
    /// within `slop_ns`.
    pub fn new(num_classes: usize, slop_ns: i64) -> Self {
        LabelTable {
            entries: Vec::new(),
            num_classes,
            slop_ns,
        }
    }

    /// Adds a label. An id outside −1..num_classes is counted in `counts.invalid_labels` and
    /// kept as −1 (its frames are unlabelled); `origin` names the stream in the log.
    pub fn push(&mut self, label: &FrameLabel, counts: &mut RejectCounts, origin: &str) {
        let id = label.label_id as i64;
        let stamp = label.stamp.to_nanos();
        let id = if (-1..self.num_classes as i64).contains(&id) {
            id
        } else {
            counts.invalid_labels += 1;
            report(
                counts.invalid_labels,
                format_args!(
                    "`{origin}`: label id {id} at {stamp} ns is outside -1..{}; treated as unlabelled",
                    self.num_classes
                ),
            );
            -1
        };
        let at = self.entries.partition_point(|&(s, _)| s <= stamp);
        self.entries.insert(at, (stamp, id));
    }

    /// The number of layout classes a valid id is below.
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }

    /// Largest |label stamp − frame stamp| that pairs, in ns.
    pub fn slop_ns(&self) -> i64 {
        self.slop_ns
    }

    /// Whether no label was added.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Number of labels added.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// The label nearest to `stamp_ns` within the slop (ties: the earlier one); `None` when
    /// none is in reach.
    pub fn truth(&self, stamp_ns: i64) -> Option<i64> {
        let k = self.entries.partition_point(|&(s, _)| s < stamp_ns);
        let mut best: Option<(i64, i64)> = None;
        // The nearest is the last entry before the stamp or the first at or after it.
        for &(s, id) in self.entries.iter().skip(k.saturating_sub(1)).take(2) {
            let d = (s - stamp_ns).abs();
            if d <= self.slop_ns && best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, id));
            }
        }
        best.map(|(_, id)| id)
    }

    /// Truth for each frame stamp (−1 = none in reach). When the stream has labels, frames
    /// without one are counted in `counts.frames_unlabelled` and reported; a stream without
    /// any label is simply unlabelled.
    pub fn label_frames(
        &self,
        stamps: impl ExactSizeIterator<Item = i64>,
        counts: &mut RejectCounts,
        origin: &str,
    ) -> Vec<i64> {
        let total = stamps.len();
        if self.is_empty() {
            return vec![-1; total];
        }
        let before = counts.frames_unlabelled;
        let out: Vec<i64> = stamps
            .map(|t| {
                self.truth(t).unwrap_or_else(|| {
                    counts.frames_unlabelled += 1;
                    -1
                })
            })
            .collect();
        let missing = counts.frames_unlabelled - before;
        if missing > 0 {
            tracing::warn!(
                "`{origin}`: {missing} of {total} frames have no label within {} ns",
                self.slop_ns
            );
        }
        out
    }
}
