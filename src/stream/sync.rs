//! Frame assembly: approximate time sync of `Skeleton` and `Objects` messages into graph frames.
//!
//! One frame is made per accepted skeleton message. Its object nodes come from the objects
//! message nearest in time within [`SyncConfig::slop_ns`] (ties: the earlier one); with none in
//! reach the object nodes are zeros. Every input that is not used as it came is counted in
//! [`RejectCounts`] under a named reason and logged; nothing is dropped silently and bad input
//! never panics.
//!
//! # When a pending skeleton is resolved
//! Messages may arrive in any interleaving, so a skeleton waits until its pairing is certain:
//! it is resolved as soon as
//! 1. an objects message later than `stamp + slop` has been seen (objects stamps increase, so
//!    no better partner can come), or
//! 2. a skeleton later than `stamp + max_wait_ns` has been seen (the objects stream is late or
//!    absent; bounds the latency), or
//! 3. more than `max_pending` skeletons wait (bounds memory), or
//! 4. [`FrameAssembler::flush`] is called.
//!
//! The result therefore depends only on the stamps, not on the arrival order, as long as the
//! objects stream lags the skeleton stream by less than `max_wait_ns − slop_ns`.

use std::collections::{HashMap, VecDeque};

use serde::{Deserialize, Serialize};

use crate::take::Take;

use super::labels::LabelTable;
use crate::error::{Error, Result};
use crate::layout::{Layout, ObjectNodes};
use crate::msg::{Objects, Skeleton, Time};
use crate::take::{take_arrivals, TakeMessage};

/// Time-sync and buffering knobs of the frame assembler.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SyncConfig {
    /// Largest |skeleton stamp − objects stamp| (and label stamp) that still pairs, in ns.
    pub slop_ns: i64,
    /// How far the skeleton stream may run ahead of a pending skeleton before that skeleton is
    /// resolved without waiting any longer for objects, in ns. Must be ≥ `slop_ns`.
    pub max_wait_ns: i64,
    /// Most skeletons that may wait for their objects at once.
    pub max_pending: usize,
    /// Most objects messages kept for pairing at once.
    pub max_objects_buffer: usize,
}

impl Default for SyncConfig {
    fn default() -> Self {
        SyncConfig {
            slop_ns: 20_000_000,
            max_wait_ns: 250_000_000,
            max_pending: 64,
            max_objects_buffer: 256,
        }
    }
}

impl SyncConfig {
    /// Checks that the knobs are consistent.
    pub fn validate(&self) -> Result<()> {
        if self.slop_ns < 0 {
            return Err(Error::Config(format!(
                "sync slop_ns must be >= 0, got {}",
                self.slop_ns
            )));
        }
        if self.max_wait_ns < self.slop_ns {
            return Err(Error::Config(format!(
                "sync max_wait_ns ({}) must be >= slop_ns ({})",
                self.max_wait_ns, self.slop_ns
            )));
        }
        if self.max_pending == 0 || self.max_objects_buffer == 0 {
            return Err(Error::Config(
                "sync max_pending and max_objects_buffer must be >= 1".into(),
            ));
        }
        Ok(())
    }
}

/// One assembled graph frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// The skeleton message's stamp.
    pub stamp: Time,
    /// Node coordinates in layout order (V entries); missing nodes are zeros.
    pub nodes: Vec<[f32; 3]>,
}

/// Counts of everything the assembler did not use as it came, by reason.
///
/// Message-level counts add up: `skeletons_in = frames_out + skeletons_rejected()` and
/// `objects_in = objects_paired + objects_skipped + objects_rejected()`. Item-level counts
/// (joints, objects inside a message, labels) are extra detail.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RejectCounts {
    /// Skeleton messages received.
    pub skeletons_in: u64,
    /// Objects messages received.
    pub objects_in: u64,
    /// Frames emitted (one per accepted skeleton).
    pub frames_out: u64,
    /// Skeleton rejected: position count differs from the layout's joint count, or the
    /// joint-name list has another length than the positions.
    pub wrong_joint_count: u64,
    /// Skeleton rejected: a joint name the layout does not have, or a name given twice.
    pub unknown_joint_names: u64,
    /// Skeleton rejected: the confidence list is neither empty nor one per joint.
    pub bad_confidence_len: u64,
    /// Skeleton rejected: NaN or Inf in a found joint (or in a confidence).
    pub non_finite_skeleton: u64,
    /// Skeleton rejected: stamp earlier than the previous accepted skeleton.
    pub skeleton_stamp_backwards: u64,
    /// Skeleton rejected: stamp equal to the previous accepted skeleton.
    pub skeleton_stamp_repeated: u64,
    /// Objects message rejected: stamp earlier than the previous accepted objects message.
    pub objects_stamp_backwards: u64,
    /// Objects message rejected: stamp equal to the previous accepted objects message.
    pub objects_stamp_repeated: u64,
    /// Objects messages used by at least one frame.
    pub objects_paired: u64,
    /// Objects messages no skeleton was paired with: a frame skipped for a missing skeleton.
    pub objects_skipped: u64,
    /// Frames made with zero object nodes because no objects message was within the slop.
    pub frames_without_objects: u64,
    /// Joints with confidence 0 (not found), set to zeros.
    pub zero_confidence_joints: u64,
    /// Objects whose label the layout does not know (ignored, rest of the message used).
    pub unknown_object_labels: u64,
    /// Objects with confidence 0, ignored.
    pub zero_confidence_objects: u64,
    /// Objects with NaN or Inf in centre, corners or confidence, ignored.
    pub non_finite_objects: u64,
    /// Box-corner layouts: objects without exactly 8 corners, ignored.
    pub bad_corners: u64,
    /// Known-label objects not used because a more confident instance of the same node won.
    pub duplicate_objects: u64,
    /// Ground-truth labels with an id outside −1..num_classes (frame treated as unlabelled).
    pub invalid_labels: u64,
    /// Frames without a ground-truth label within the slop (label −1).
    pub frames_unlabelled: u64,
}

/// Calls `$m!` with every field of [`RejectCounts`], so that summing and differencing cannot
/// miss one.
macro_rules! for_each_count {
    ($m:ident) => {
        $m!(
            skeletons_in,
            objects_in,
            frames_out,
            wrong_joint_count,
            unknown_joint_names,
            bad_confidence_len,
            non_finite_skeleton,
            skeleton_stamp_backwards,
            skeleton_stamp_repeated,
            objects_stamp_backwards,
            objects_stamp_repeated,
            objects_paired,
            objects_skipped,
            frames_without_objects,
            zero_confidence_joints,
            unknown_object_labels,
            zero_confidence_objects,
            non_finite_objects,
            bad_corners,
            duplicate_objects,
            invalid_labels,
            frames_unlabelled
        )
    };
}

impl RejectCounts {
    /// Skeleton messages rejected, all reasons together.
    pub fn skeletons_rejected(&self) -> u64 {
        self.wrong_joint_count
            + self.unknown_joint_names
            + self.bad_confidence_len
            + self.non_finite_skeleton
            + self.skeleton_stamp_backwards
            + self.skeleton_stamp_repeated
    }
    /// Objects messages rejected, all reasons together.
    pub fn objects_rejected(&self) -> u64 {
        self.objects_stamp_backwards + self.objects_stamp_repeated
    }
    /// Adds another set of counts (e.g. over takes).
    pub fn add(&mut self, o: &RejectCounts) {
        macro_rules! sum {
            ($($f:ident),*) => { $( self.$f += o.$f; )* };
        }
        for_each_count!(sum);
    }

    /// The counts since `earlier` (counts only grow, so `self` is at least `earlier`).
    pub fn since(&self, earlier: &RejectCounts) -> RejectCounts {
        let mut d = self.clone();
        macro_rules! diff {
            ($($f:ident),*) => { $( d.$f = self.$f.saturating_sub(earlier.$f); )* };
        }
        for_each_count!(diff);
        d
    }
}

/// A whole take turned into model input, with ground truth matched to the frames.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AssembledTake {
    /// Frame stamps, one per frame.
    pub stamps: Vec<Time>,
    /// Coordinates `[T, V, 3]`, row-major.
    pub coords: Vec<f32>,
    /// Layout class id per frame, −1 = no label.
    pub labels: Vec<i64>,
    /// What was rejected or skipped on the way.
    pub rejects: RejectCounts,
}

impl AssembledTake {
    /// Number of frames T.
    pub fn num_frames(&self) -> usize {
        self.stamps.len()
    }
}

struct PendingSkeleton {
    stamp_ns: i64,
    stamp: Time,
    joints: Vec<[f32; 3]>,
}

struct BufferedObjects {
    stamp_ns: i64,
    nodes: Vec<[f32; 3]>,
    used: bool,
}

/// Logs the first few occurrences of a reason as warnings and the rest at debug level, so a
/// broken sensor does not flood the log while every case stays visible in the counts.
fn report(count: u64, what: std::fmt::Arguments<'_>) {
    if count <= 3 {
        tracing::warn!("{what}");
    } else {
        tracing::debug!("{what}");
    }
}

/// Streaming frame assembler for one layout (see the module docs for the sync rule).
pub struct FrameAssembler {
    cfg: SyncConfig,
    num_joints: usize,
    num_nodes: usize,
    objects: ObjectNodes,
    joint_names: Vec<String>,
    joint_index: HashMap<String, usize>,
    object_index: HashMap<String, usize>,
    pending: VecDeque<PendingSkeleton>,
    buffer: VecDeque<BufferedObjects>,
    last_skeleton_ns: Option<i64>,
    last_objects_ns: Option<i64>,
    counts: RejectCounts,
}

impl FrameAssembler {
    /// An assembler for `layout` with the given sync knobs.
    pub fn new(layout: &Layout, cfg: &SyncConfig) -> Result<Self> {
        cfg.validate()?;
        let num_joints = layout.num_joints;
        let num_nodes = layout.num_nodes();
        if num_joints + layout.objects.num_nodes() != num_nodes {
            return Err(Error::Config(format!(
                "layout {} has {} nodes but {} joints + {} object nodes",
                layout.name,
                num_nodes,
                num_joints,
                layout.objects.num_nodes()
            )));
        }
        let joint_names: Vec<String> = layout.node_names[..num_joints].to_vec();
        let joint_index = joint_names
            .iter()
            .enumerate()
            .map(|(i, n)| (n.clone(), i))
            .collect();
        let object_index = layout
            .objects
            .classes()
            .iter()
            .enumerate()
            .map(|(i, n)| (n.clone(), i))
            .collect();
        Ok(FrameAssembler {
            cfg: cfg.clone(),
            num_joints,
            num_nodes,
            objects: layout.objects.clone(),
            joint_names,
            joint_index,
            object_index,
            pending: VecDeque::new(),
            buffer: VecDeque::new(),
            last_skeleton_ns: None,
            last_objects_ns: None,
            counts: RejectCounts::default(),
        })
    }

    /// A fresh assembler with the same layout and knobs as `other` (a new stream).
    pub fn new_like(other: &FrameAssembler) -> Result<Self> {
        other.cfg.validate()?;
        Ok(FrameAssembler {
            cfg: other.cfg.clone(),
            num_joints: other.num_joints,
            num_nodes: other.num_nodes,
            objects: other.objects.clone(),
            joint_names: other.joint_names.clone(),
            joint_index: other.joint_index.clone(),
            object_index: other.object_index.clone(),
            pending: VecDeque::new(),
            buffer: VecDeque::new(),
            last_skeleton_ns: None,
            last_objects_ns: None,
            counts: RejectCounts::default(),
        })
    }

    /// Counts so far.
    pub fn rejects(&self) -> &RejectCounts {
        &self.counts
    }

    /// The sync knobs in use.
    pub fn config(&self) -> &SyncConfig {
        &self.cfg
    }

    /// Number of graph nodes V of the frames.
    pub fn num_nodes(&self) -> usize {
        self.num_nodes
    }

    /// Skeletons waiting for their objects.
    pub fn num_pending(&self) -> usize {
        self.pending.len()
    }

    /// Takes one skeleton message; returns the frames that became final.
    pub fn push_skeleton(&mut self, msg: &Skeleton) -> Vec<Frame> {
        self.counts.skeletons_in += 1;
        let stamp_ns = msg.header.stamp.to_nanos();
        if let Some(last) = self.last_skeleton_ns {
            if stamp_ns < last {
                self.counts.skeleton_stamp_backwards += 1;
                report(
                    self.counts.skeleton_stamp_backwards,
                    format_args!(
                        "skeleton rejected: stamp {} ns goes backwards (previous {} ns)",
                        stamp_ns, last
                    ),
                );
                return Vec::new();
            }
            if stamp_ns == last {
                self.counts.skeleton_stamp_repeated += 1;
                report(
                    self.counts.skeleton_stamp_repeated,
                    format_args!(
                        "skeleton rejected: stamp {} ns repeats the previous one",
                        stamp_ns
                    ),
                );
                return Vec::new();
            }
        }
        let joints = match self.skeleton_joints(msg) {
            Some(j) => j,
            None => return Vec::new(),
        };
        self.last_skeleton_ns = Some(stamp_ns);
        self.pending.push_back(PendingSkeleton {
            stamp_ns,
            stamp: msg.header.stamp,
            joints,
        });
        self.drain(false)
    }

    /// Takes one objects message; returns the frames that became final.
    pub fn push_objects(&mut self, msg: &Objects) -> Vec<Frame> {
        self.counts.objects_in += 1;
        let stamp_ns = msg.header.stamp.to_nanos();
        if let Some(last) = self.last_objects_ns {
            if stamp_ns < last {
                self.counts.objects_stamp_backwards += 1;
                report(
                    self.counts.objects_stamp_backwards,
                    format_args!(
                        "objects message rejected: stamp {} ns goes backwards (previous {} ns)",
                        stamp_ns, last
                    ),
                );
                return Vec::new();
            }
            if stamp_ns == last {
                self.counts.objects_stamp_repeated += 1;
                report(
                    self.counts.objects_stamp_repeated,
                    format_args!(
                        "objects message rejected: stamp {} ns repeats the previous one",
                        stamp_ns
                    ),
                );
                return Vec::new();
            }
        }
        self.last_objects_ns = Some(stamp_ns);
        let nodes = self.object_nodes(msg);
        self.buffer.push_back(BufferedObjects {
            stamp_ns,
            nodes,
            used: false,
        });
        self.drain(false)
    }

    /// Takes one message of either kind; returns the frames that became final.
    pub fn push(&mut self, input: StreamInput<'_>) -> Vec<Frame> {
        match input {
            StreamInput::Skeleton(s) => self.push_skeleton(s),
            StreamInput::Objects(o) => self.push_objects(o),
        }
    }

    /// Resolves every pending skeleton (end of stream); returns the remaining frames.
    /// Unpaired buffered objects messages are counted as skipped.
    pub fn flush(&mut self) -> Vec<Frame> {
        let out = self.drain(true);
        while let Some(b) = self.buffer.pop_front() {
            self.retire(b);
        }
        out
    }

    fn retire(&mut self, b: BufferedObjects) {
        if b.used {
            self.counts.objects_paired += 1;
        } else {
            self.counts.objects_skipped += 1;
            report(
                self.counts.objects_skipped,
                format_args!(
                    "frame skipped: objects message at {} ns has no skeleton within {} ns",
                    b.stamp_ns, self.cfg.slop_ns
                ),
            );
        }
    }

    /// Resolves the pending skeletons whose pairing is final, then forgets objects messages
    /// no future skeleton can use.
    fn drain(&mut self, all: bool) -> Vec<Frame> {
        let mut out = Vec::new();
        while let Some(front) = self.pending.front() {
            let t = front.stamp_ns;
            let objects_passed = self
                .last_objects_ns
                .is_some_and(|o| o > t.saturating_add(self.cfg.slop_ns));
            let waited_enough = self
                .last_skeleton_ns
                .is_some_and(|s| s > t.saturating_add(self.cfg.max_wait_ns));
            if !(all
                || objects_passed
                || waited_enough
                || self.pending.len() > self.cfg.max_pending)
            {
                break;
            }
            if let Some(p) = self.pending.pop_front() {
                out.push(self.resolve(p));
            }
        }
        // A future skeleton is later than the last accepted one, so objects older than
        // (oldest pending or next skeleton) − slop can never pair again.
        let horizon = match (self.pending.front(), self.last_skeleton_ns) {
            (Some(p), _) => Some(p.stamp_ns),
            (None, Some(s)) => Some(s.saturating_add(1)),
            (None, None) => None,
        };
        if let Some(h) = horizon {
            let limit = h.saturating_sub(self.cfg.slop_ns);
            while self.buffer.front().is_some_and(|b| b.stamp_ns < limit) {
                if let Some(b) = self.buffer.pop_front() {
                    self.retire(b);
                }
            }
        }
        while self.buffer.len() > self.cfg.max_objects_buffer {
            if let Some(b) = self.buffer.pop_front() {
                self.retire(b);
            }
        }
        out
    }

    fn resolve(&mut self, p: PendingSkeleton) -> Frame {
        let slop = self.cfg.slop_ns;
        let mut best: Option<(usize, i64)> = None;
        for (i, b) in self.buffer.iter().enumerate() {
            let d = (b.stamp_ns - p.stamp_ns).abs();
            // Strict < keeps the earlier message on ties.
            if d <= slop && best.is_none_or(|(_, bd)| d < bd) {
                best = Some((i, d));
            }
        }
        let mut nodes = p.joints;
        nodes.reserve(self.num_nodes - self.num_joints);
        match best {
            Some((i, _)) => {
                let b = &mut self.buffer[i];
                b.used = true;
                nodes.extend_from_slice(&b.nodes);
            }
            None => {
                self.counts.frames_without_objects += 1;
                nodes.resize(self.num_nodes, [0.0; 3]);
            }
        }
        self.counts.frames_out += 1;
        Frame {
            stamp: p.stamp,
            nodes,
        }
    }

    /// Validates a skeleton and returns its joints in layout order, or counts the reason.
    fn skeleton_joints(&mut self, msg: &Skeleton) -> Option<Vec<[f32; 3]>> {
        let n = self.num_joints;
        let stamp = msg.header.stamp.to_nanos();
        if msg.positions.len() != n
            || (!msg.joint_names.is_empty() && msg.joint_names.len() != msg.positions.len())
        {
            self.counts.wrong_joint_count += 1;
            report(
                self.counts.wrong_joint_count,
                format_args!(
                    "skeleton at {stamp} ns rejected: {} positions and {} joint names, layout has {n} joints",
                    msg.positions.len(),
                    msg.joint_names.len()
                ),
            );
            return None;
        }
        if !msg.confidence.is_empty() && msg.confidence.len() != n {
            self.counts.bad_confidence_len += 1;
            report(
                self.counts.bad_confidence_len,
                format_args!(
                    "skeleton at {stamp} ns rejected: {} confidences for {n} joints",
                    msg.confidence.len()
                ),
            );
            return None;
        }
        // slot[k] = layout index of the k-th joint in the message.
        let slots: Vec<usize> = if msg.joint_names.is_empty()
            || msg
                .joint_names
                .iter()
                .zip(&self.joint_names)
                .all(|(a, b)| a == b)
        {
            (0..n).collect()
        } else {
            let mut seen = vec![false; n];
            let mut slots = Vec::with_capacity(n);
            for name in &msg.joint_names {
                match self.joint_index.get(name) {
                    Some(&i) if !seen[i] => {
                        seen[i] = true;
                        slots.push(i);
                    }
                    Some(_) => {
                        self.counts.unknown_joint_names += 1;
                        report(
                            self.counts.unknown_joint_names,
                            format_args!(
                                "skeleton at {stamp} ns rejected: joint `{name}` given twice"
                            ),
                        );
                        return None;
                    }
                    None => {
                        self.counts.unknown_joint_names += 1;
                        report(
                            self.counts.unknown_joint_names,
                            format_args!(
                                "skeleton at {stamp} ns rejected: unknown joint `{name}` for this layout"
                            ),
                        );
                        return None;
                    }
                }
            }
            slots
        };
        let mut joints = vec![[0f32; 3]; n];
        let mut zero_conf = 0u64;
        for (k, p) in msg.positions.iter().enumerate() {
            let conf = msg.confidence.get(k).copied().unwrap_or(1.0);
            if !conf.is_finite() {
                self.counts.non_finite_skeleton += 1;
                report(
                    self.counts.non_finite_skeleton,
                    format_args!(
                        "skeleton at {stamp} ns rejected: confidence of joint {k} is {conf}"
                    ),
                );
                return None;
            }
            if conf <= 0.0 {
                // Not found: zeros whatever the position says (trackers often put NaN there).
                zero_conf += 1;
                continue;
            }
            let v = [p.x as f32, p.y as f32, p.z as f32];
            if v.iter().any(|c| !c.is_finite()) {
                self.counts.non_finite_skeleton += 1;
                report(
                    self.counts.non_finite_skeleton,
                    format_args!(
                        "skeleton at {stamp} ns rejected: joint {k} at ({}, {}, {}) is not finite (as f32)",
                        p.x, p.y, p.z
                    ),
                );
                return None;
            }
            joints[slots[k]] = v;
        }
        self.counts.zero_confidence_joints += zero_conf;
        Some(joints)
    }

    /// The object nodes of one objects message (zeros where nothing usable was seen).
    fn object_nodes(&mut self, msg: &Objects) -> Vec<[f32; 3]> {
        let stamp = msg.header.stamp.to_nanos();
        let num = self.num_nodes - self.num_joints;
        let mut nodes = vec![[0f32; 3]; num];
        let box_corners = matches!(self.objects, ObjectNodes::BoxCorners { .. });
        // Best confidence per node group (one group per class for centres, one for the box).
        let groups = if box_corners { 1 } else { num };
        let mut best: Vec<Option<f32>> = vec![None; groups];
        for (k, o) in msg.objects.iter().enumerate() {
            let Some(&class) = self.object_index.get(&o.label) else {
                self.counts.unknown_object_labels += 1;
                report(
                    self.counts.unknown_object_labels,
                    format_args!(
                        "objects at {stamp} ns: object {k} has unknown label `{}`, ignored",
                        o.label
                    ),
                );
                continue;
            };
            let c = o.confidence;
            let pts: Vec<[f32; 3]> = if box_corners {
                if o.corners.len() != 8 {
                    self.counts.bad_corners += 1;
                    report(
                        self.counts.bad_corners,
                        format_args!(
                            "objects at {stamp} ns: `{}` has {} corners, 8 needed; ignored",
                            o.label,
                            o.corners.len()
                        ),
                    );
                    continue;
                }
                o.corners
                    .iter()
                    .map(|p| [p.x as f32, p.y as f32, p.z as f32])
                    .collect()
            } else {
                vec![[o.center.x as f32, o.center.y as f32, o.center.z as f32]]
            };
            if !c.is_finite() || pts.iter().flatten().any(|v| !v.is_finite()) {
                self.counts.non_finite_objects += 1;
                report(
                    self.counts.non_finite_objects,
                    format_args!(
                        "objects at {stamp} ns: `{}` has NaN or Inf values; ignored",
                        o.label
                    ),
                );
                continue;
            }
            if c <= 0.0 {
                self.counts.zero_confidence_objects += 1;
                continue;
            }
            let g = if box_corners { 0 } else { class };
            match best[g] {
                Some(b) if c <= b => {
                    self.counts.duplicate_objects += 1;
                    continue;
                }
                Some(_) => self.counts.duplicate_objects += 1,
                None => {}
            }
            best[g] = Some(c);
            if box_corners {
                nodes.copy_from_slice(&pts);
            } else {
                nodes[class] = pts[0];
            }
        }
        nodes
    }
}

/// Assembles a whole take through the same [`FrameAssembler`] the online pipeline uses, and
/// matches ground truth to the frames ([`LabelTable`]: nearest label stamp within the slop).
///
/// Messages are fed in the take's arrival order ([`take_arrivals`]), the order its bag
/// replays in.
pub fn assemble_take(layout: &Layout, take: &Take, cfg: &SyncConfig) -> Result<AssembledTake> {
    if !take.layout.is_empty() && take.layout != layout.name {
        return Err(Error::Input(format!(
            "take `{}` has layout `{}`, but layout `{}` was requested",
            take.name, take.layout, layout.name
        )));
    }
    let mut asm = FrameAssembler::new(layout, cfg)?;
    let mut labels = LabelTable::new(layout.num_classes(), cfg.slop_ns);
    let mut label_counts = RejectCounts::default();
    let mut frames = Vec::with_capacity(take.skeletons.len());
    for (_, m) in take_arrivals(take) {
        match m {
            TakeMessage::Skeleton(s) => frames.extend(asm.push_skeleton(s)),
            TakeMessage::Objects(o) => frames.extend(asm.push_objects(o)),
            TakeMessage::Label(l) => labels.push(l, &mut label_counts, &take.name),
        }
    }
    frames.extend(asm.flush());
    let mut counts = asm.rejects().clone();
    counts.invalid_labels += label_counts.invalid_labels;
    let truth = labels.label_frames(
        frames.iter().map(|f| f.stamp.to_nanos()),
        &mut counts,
        &take.name,
    );

    let v = layout.num_nodes();
    let mut out = AssembledTake {
        stamps: Vec::with_capacity(frames.len()),
        coords: Vec::with_capacity(frames.len() * v * 3),
        labels: truth,
        rejects: counts,
    };
    for f in &frames {
        out.stamps.push(f.stamp);
        out.coords.extend(f.nodes.iter().flatten());
    }
    Ok(out)
}

/// One input message of the stream, borrowed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StreamInput<'a> {
    /// A `Skeleton` message (one frame).
    Skeleton(&'a Skeleton),
    /// An `Objects` message.
    Objects(&'a Objects),
}

/// A take's skeleton and objects messages in arrival order ([`take_arrivals`] without the
/// labels).
pub fn take_inputs(take: &Take) -> Vec<StreamInput<'_>> {
    take_arrivals(take)
        .into_iter()
        .filter_map(|(_, m)| match m {
            TakeMessage::Skeleton(s) => Some(StreamInput::Skeleton(s)),
            TakeMessage::Objects(o) => Some(StreamInput::Objects(o)),
            TakeMessage::Label(_) => None,
        })
        .collect()
}
