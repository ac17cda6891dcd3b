//! Offline replay: bags of skeleton / objects messages through the same [`Session`] the ROS 2
//! node runs, one decision per frame, written as an output bag next to the inputs.
//!
//! # What goes where
//! For each input bag `X.mcap` the replay writes `OUT/X.mcap` holding **a copy of the inputs**
//! (skeleton, objects and label messages, same log times, and the `owas` metadata record) plus
//! `/owas/actions` (one `ActionSegmentation` per batch of decided frames) and
//! `/owas/segments` (one `ActionSegment` per closed segment), so that Foxglove shows input,
//! ground truth and output in one file. An output message's log time is the log time of the
//! input message whose arrival decided it (the end of the bag for the final flush), which is
//! when the node would have published it. Messages of other types, and `/owas/actions` and
//! `/owas/segments` of an earlier replay, are not copied (they are counted).
//!
//! # Order and determinism
//! Messages are fed in log-time order: the bag is streamed ([`BagReader`], memory bounded by
//! one chunk) into the session, whose reorder buffer ([`REORDER_WINDOW`] messages) restores
//! log-time order, ties kept in file order. One session serves all bags of a run: each bag is
//! a new stream ([`Session::end_stream`]: window and time sync start afresh) while the novel-frame
//! clusterer keeps its state, so pseudo-class ids mean the same in every bag of the run, as
//! they would on a robot. The same bags in the same order therefore give byte-identical
//! outputs.
//!
//! # Damage
//! A message that does not decode is skipped and counted. A truncated or corrupt bag costs
//! only its damaged part: every message the reader salvages around the damage is replayed
//! (and copied to the output bag) like any other, the damage is logged once per bag and kept
//! in [`SequenceResult::health`], and the next bag is replayed as usual. A bag from which
//! nothing can be read is reported as unreadable and gets no output bag.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::bag::{
    same_file, BagHealth, BagReader, BagStatus, BagWriteOptions, BagWriter, Decoded, ACTIONS_TOPIC,
    LABELS_TOPIC, OBJECTS_TOPIC, OWAS_METADATA, SEGMENTS_TOPIC, SKELETON_TOPIC,
};
use crate::error::{Error, Result};
use crate::metrics::{FrameRecord, SequenceRecords};
use crate::progress::Progress;
use crate::runtime::Runtime;
use crate::stream::{
    DecidedFrame, Event, Input, MarkersConfig, RejectCounts, Session, SessionConfig, WindowModel,
};
use crate::take::Split;

mod ahead;

/// Labelled frames whose features `owas eval` keeps by default (about two hours of 30 fps
/// frames); beyond it the clustering metrics run on a sample of whole sequences.
pub const DEFAULT_FEATURE_FRAMES: usize = 200_000;

/// Messages held back to restore log-time order when a bag's file order differs from it.
pub const REORDER_WINDOW: usize = 4096;

/// The session a replay drives: the runtime's pipeline, the config's `frame_id`, the node's
/// stamp-reset rule (so a bag replays as the node would see it played), log-time reordering
/// within [`REORDER_WINDOW`] messages, no markers.
pub fn replay_session(rt: &Runtime) -> Result<Session> {
    replay_session_on(rt, rt.window_model())
}

/// [`replay_session`] around another model of the runtime's network (parallel replay).
fn replay_session_on(rt: &Runtime, model: Box<dyn WindowModel + Send>) -> Result<Session> {
    rt.session_on(
        model,
        SessionConfig {
            frame_id: rt.config.frame_id.clone(),
            reorder_window: REORDER_WINDOW,
            stamp_reset_ns: Some(rt.config.node.stamp_reset_ns()),
            markers: MarkersConfig {
                enabled: false,
                ..MarkersConfig::default()
            },
        },
    )
}

/// Options of [`replay_bags`] and [`replay_each`].
#[derive(Debug, Clone, Default)]
pub struct ReplayOptions {
    /// Folder for the output bags; `None` = no output bags (evaluation only).
    pub out_dir: Option<PathBuf>,
    /// Keep each frame's feature vector (for ACC_OOD and the t-SNE plot; only for labelled
    /// frames).
    pub keep_features: bool,
    /// Keep each labelled frame's logits (for calibration).
    pub keep_logits: bool,
    /// With `keep_features`, in [`replay_bags`]: keep them for at most this many labelled
    /// frames, over a sample of whole sequences (see [`FeatureSample`]); the other sequences'
    /// features are dropped as soon as their bag is done. `None` keeps every sequence's.
    /// [`replay_each`] leaves this to its caller (e.g. [`crate::report::ReportBuilder::new`]).
    pub feature_frames: Option<usize>,
    /// Where to report the bags replayed; `None` reports nothing.
    pub progress: Option<Arc<dyn Progress>>,
    /// Write each output bag as a rosbag2 directory (`NAME/NAME_0.mcap` and
    /// `metadata.yaml`) instead of a bare `.mcap` file.
    pub rosbag2: bool,
    /// Worker threads that compute the model's windows ahead of the in-order replay, each on
    /// whole bags (0 or 1: none, all in one thread). The results are the same for any number;
    /// see the `ahead` module.
    pub jobs: usize,
}

/// One decided frame of a replayed sequence, with its ground truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRow {
    /// Frame number within the sequence (0-based, assembly order).
    pub frame: u64,
    /// The frame's stamp in nanoseconds.
    pub stamp_ns: i64,
    /// Ground truth as a layout class id; −1 = unlabelled.
    pub truth: i64,
    /// Published label id (model class, or `C_known + pseudo_class` for novel frames).
    pub label_id: i32,
    /// Closed-set prediction: arg-max model class.
    pub closed_set: usize,
    /// Whether the frame was flagged novel.
    pub novel: bool,
    /// Novelty score (higher = more novel).
    pub score: f32,
    /// Max softmax probability over the known classes.
    pub known_confidence: f32,
    /// Pseudo-class of a novel frame, −1 otherwise.
    pub pseudo_class: i32,
}

/// The outcome of replaying one bag.
#[derive(Debug, Clone)]
pub struct SequenceResult {
    /// Sequence name (the take name from the bag's metadata, else the file stem).
    pub name: String,
    /// The input bag.
    pub bag: PathBuf,
    /// The output bag, when written.
    pub output_bag: Option<PathBuf>,
    /// The take's split from the bag's metadata.
    pub split: Option<Split>,
    /// The task (scene) the take records, from the bag's metadata (`task`, written by the
    /// synthetic benchmark and the importers); the report groups the ID recall by it.
    pub task: Option<String>,
    /// Decided frames in order.
    pub frames: Vec<FrameRow>,
    /// Feature vectors of the labelled frames when kept (`[n, feat_dim]`, in frame order;
    /// unlabelled frames have none), else empty.
    pub features: Vec<f32>,
    /// Logits of the labelled frames when kept (`[n, K]`, like `features`), else empty.
    pub logits: Vec<f32>,
    /// Closed segments published.
    pub segments: usize,
    /// `/owas/actions` messages published.
    pub action_messages: usize,
    /// Frame assembly counts, plus label matching (`invalid_labels`, `frames_unlabelled`).
    pub rejects: RejectCounts,
    /// Messages whose payload did not decode (skipped).
    pub undecodable_messages: u64,
    /// Messages of other topics or types (not fed, not copied).
    pub other_messages: u64,
    /// Messages that were still out of log-time order after the reorder buffer.
    pub out_of_order_messages: u64,
    /// Ground-truth label messages seen.
    pub label_messages: usize,
    /// Whether the bag was read in full, salvaged around damage, or unreadable.
    pub health: BagHealth,
}

impl SequenceResult {
    fn empty(name: String, bag: &Path, split: Option<Split>) -> Self {
        SequenceResult {
            name,
            bag: bag.to_path_buf(),
            output_bag: None,
            split,
            task: None,
            frames: Vec::new(),
            features: Vec::new(),
            logits: Vec::new(),
            segments: 0,
            action_messages: 0,
            rejects: RejectCounts::default(),
            undecodable_messages: 0,
            other_messages: 0,
            out_of_order_messages: 0,
            label_messages: 0,
            health: BagHealth::default(),
        }
    }

    /// Whether the sequence may end early or have a gap: its bag was damaged and messages
    /// were lost or may have been.
    pub fn cut_short(&self) -> bool {
        self.health.status != BagStatus::Ok && self.health.messages_lost != Some(0)
    }

    /// Whether the bag carried ground truth.
    pub fn has_truth(&self) -> bool {
        self.label_messages > 0
    }

    /// The sequence as metric records (features attached to labelled frames when kept).
    pub fn records(&self, feat_dim: usize) -> SequenceRecords {
        let mut feats = self.features.chunks(feat_dim.max(1));
        let frames = self
            .frames
            .iter()
            .map(|f| {
                let feat = if f.truth >= 0 && !self.features.is_empty() {
                    feats.next().map(<[f32]>::to_vec).unwrap_or_default()
                } else {
                    Vec::new()
                };
                FrameRecord {
                    truth: f.truth,
                    pred: f.closed_set,
                    label: (!f.novel && f.label_id >= 0 && f.label_id as usize != f.closed_set)
                        .then_some(f.label_id as usize),
                    novelty: f.score,
                    novel: f.novel,
                    feat,
                    pseudo: (f.novel && f.pseudo_class >= 0).then_some(f.pseudo_class as usize),
                }
            })
            .collect();
        SequenceRecords {
            name: self.name.clone(),
            frames,
        }
    }
}

/// Output bag being written to a temporary file beside its path, which it replaces only when
/// [`Output::commit`] finishes it (a failed replay leaves no half-written bag).
struct Output {
    writer: BagWriter,
    path: PathBuf,
    rosbag2: bool,
}

impl Output {
    /// The finished bag: the file, or its rosbag2 directory.
    fn commit(self) -> Result<PathBuf> {
        self.writer.finish()?;
        if self.rosbag2 {
            crate::bag::rosbag2::write_directory_metadata(&self.path)?;
            if let Some(dir) = self.path.parent() {
                return Ok(dir.to_path_buf());
            }
        }
        Ok(self.path)
    }
}

/// Replays one bag through `session` (a new stream of it) — see the module docs.
pub fn replay_bag(
    rt: &Runtime,
    session: &mut Session,
    bag: &Path,
    opts: &ReplayOptions,
) -> Result<SequenceResult> {
    let stem = || {
        bag.file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let mut reader = match BagReader::open(bag) {
        Ok(r) => r,
        Err(e) => {
            let mut res = SequenceResult::empty(stem(), bag, None);
            res.health = BagHealth::unreadable(e.to_string());
            res.health.log(bag);
            return Ok(res);
        }
    };
    let meta = reader.owas_metadata().cloned().unwrap_or_default();
    if let Some(l) = meta.get("layout") {
        if l != &rt.layout.name {
            return Err(Error::Input(format!(
                "bag {} holds layout `{l}`, but the model {} is for `{}`",
                bag.display(),
                rt.model_path.display(),
                rt.layout.name
            )));
        }
    }
    let name = meta
        .get("name")
        .filter(|n| !n.is_empty())
        .cloned()
        .unwrap_or_else(stem);
    let split = meta.get("split").and_then(|s| Split::parse(s));

    let mut out = match &opts.out_dir {
        Some(dir) => {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
            let path = if opts.rosbag2 {
                let d = dir.join(&name);
                std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
                crate::bag::rosbag2::directory_file(&d)
            } else {
                dir.join(
                    bag.file_name()
                        .map(PathBuf::from)
                        .unwrap_or_else(|| PathBuf::from(format!("{name}.mcap"))),
                )
            };
            if same_file(&path, bag) {
                return Err(Error::Input(format!(
                    "output bag {} would overwrite its input; choose another --out",
                    path.display()
                )));
            }
            let mut writer = BagWriter::create_atomic(&path, &BagWriteOptions::default())?;
            let mut md = meta.clone();
            if md.is_empty() {
                md.insert("name".into(), name.clone());
                md.insert("layout".into(), rt.layout.name.clone());
            }
            writer.write_metadata(OWAS_METADATA, &md)?;
            writer.write_metadata("owas.replay", &replay_metadata(rt))?;
            Some(Output {
                writer,
                path,
                rosbag2: opts.rosbag2,
            })
        }
        None => None,
    };

    session.set_stream_name(&name);
    let late_before = session.stats().late_inputs;
    let mut res = SequenceResult::empty(name.clone(), bag, split);
    res.task = meta
        .get(&format!("{}task", crate::bag::META_PREFIX))
        .filter(|t| !t.is_empty())
        .cloned();
    let mut sink = Sink {
        opts,
        out: &mut out,
        res: &mut res,
        feats: Vec::new(),
        logit_rows: Vec::new(),
        first_index: None,
    };
    let mut events = Vec::new();
    while let Some(item) = reader.next() {
        let m = match item {
            Ok(m) => m,
            Err(e @ Error::MessageUndecodable { .. }) => {
                sink.res.undecodable_messages += 1;
                if sink.res.undecodable_messages <= 3 {
                    tracing::warn!("skipping a message: {e}");
                }
                continue;
            }
            // Damage to the bag is not an error here: the reader goes on after it and keeps
            // the account ([`BagReader::salvage`]).
            Err(e) => {
                tracing::debug!("{e}");
                continue;
            }
        };
        let input = match m.msg {
            Decoded::Skeleton(s) => Input::Skeleton(s),
            Decoded::Objects(o) => Input::Objects(o),
            Decoded::Label(l) => Input::Label(l),
            _ => {
                sink.res.other_messages += 1;
                continue;
            }
        };
        session.push(m.log_time_ns, input, &mut events)?;
        sink.take(&mut events)?;
    }
    let end = session.end_stream(&mut events)?;
    sink.take(&mut events)?;
    let Sink {
        feats, logit_rows, ..
    } = sink;
    res.out_of_order_messages = session.stats().late_inputs - late_before;
    res.health = reader.salvage().health();
    res.health.log(bag);
    if res.out_of_order_messages > 0 {
        tracing::warn!(
            bag = %bag.display(),
            late = res.out_of_order_messages,
            "messages out of log-time order beyond the reorder window were fed late"
        );
    }
    res.rejects = end.rejects;
    let truth = end.labels.label_frames(
        res.frames.iter().map(|f| f.stamp_ns),
        &mut res.rejects,
        &name,
    );
    for (f, t) in res.frames.iter_mut().zip(truth) {
        f.truth = t;
    }
    if opts.keep_features && res.has_truth() {
        for (f, v) in res.frames.iter().zip(&feats) {
            if f.truth >= 0 {
                res.features.extend_from_slice(v);
            }
        }
    }
    if opts.keep_logits && res.has_truth() {
        for (f, v) in res.frames.iter().zip(&logit_rows) {
            if f.truth >= 0 {
                res.logits.extend_from_slice(v);
            }
        }
    }
    if let Some(o) = out
        .as_mut()
        .filter(|_| res.health.status == BagStatus::Salvaged)
    {
        // The output of a salvaged bag says what its input lost.
        let mut md = BTreeMap::new();
        md.insert("status".into(), res.health.short());
        md.insert(
            "damage".into(),
            serde_json::to_string(&res.health.damage).unwrap_or_default(),
        );
        o.writer.write_metadata("owas.input", &md)?;
    }
    // An unreadable bag gives no output bag (dropping the writer removes the partial one).
    if let Some(o) = out.filter(|_| res.health.status != BagStatus::Unreadable) {
        res.output_bag = Some(o.commit()?);
    }
    Ok(res)
}

/// Where a replayed bag's session events go: the output bag and the sequence's rows.
struct Sink<'a> {
    opts: &'a ReplayOptions,
    out: &'a mut Option<Output>,
    res: &'a mut SequenceResult,
    /// Features (and logits) of all frames until the labels are matched at the end; only
    /// then is it known which frames are labelled.
    feats: Vec<Vec<f32>>,
    logit_rows: Vec<Vec<f32>>,
    first_index: Option<u64>,
}

impl Sink<'_> {
    fn take(&mut self, events: &mut Vec<Event>) -> Result<()> {
        for ev in events.drain(..) {
            match ev {
                Event::Input { log_ns, input } => {
                    if let Input::Label(_) = &input {
                        self.res.label_messages += 1;
                    }
                    if let Some(o) = self.out.as_mut() {
                        match &input {
                            Input::Skeleton(s) => o.writer.write(SKELETON_TOPIC, log_ns, s)?,
                            Input::Objects(m) => o.writer.write(OBJECTS_TOPIC, log_ns, m)?,
                            Input::Label(l) => o.writer.write(LABELS_TOPIC, log_ns, l)?,
                        }
                    }
                }
                Event::Actions {
                    log_ns,
                    message,
                    frames,
                } => {
                    if let Some(o) = self.out.as_mut() {
                        o.writer.write(ACTIONS_TOPIC, log_ns, &message)?;
                    }
                    self.res.action_messages += 1;
                    for d in frames {
                        let first = *self.first_index.get_or_insert(d.index);
                        self.res.frames.push(row_of(&d, first));
                        if self.opts.keep_features {
                            self.feats.push(d.feat);
                        }
                        if self.opts.keep_logits {
                            self.logit_rows.push(d.logits);
                        }
                    }
                }
                Event::Segment { log_ns, segment } => {
                    self.res.segments += 1;
                    if let Some(o) = self.out.as_mut() {
                        o.writer.write(SEGMENTS_TOPIC, log_ns, &segment)?;
                    }
                }
                Event::Markers { .. } => {}
            }
        }
        Ok(())
    }
}

fn row_of(d: &DecidedFrame, first: u64) -> FrameRow {
    let closed_set =
        crate::openworld::score_frame(&d.logits, crate::openworld::ScoreKind::MaxSoftmax).class;
    FrameRow {
        frame: d.index - first,
        stamp_ns: d.action.stamp.to_nanos(),
        truth: -1,
        label_id: d.action.label_id,
        closed_set,
        novel: d.action.novel,
        score: d.action.novelty_score,
        known_confidence: d.action.known_confidence,
        pseudo_class: d.action.pseudo_class,
    }
}

/// What produced an output bag: model, detector and pipeline settings.
fn replay_metadata(rt: &Runtime) -> BTreeMap<String, String> {
    let mut md = BTreeMap::new();
    md.insert(
        "tool".into(),
        concat!("owas ", env!("CARGO_PKG_VERSION")).into(),
    );
    md.insert("model".into(), rt.model_path.display().to_string());
    md.insert(
        "detector".into(),
        serde_json::to_string(&rt.detector).unwrap_or_default(),
    );
    md.insert(
        "pipeline".into(),
        serde_json::to_string(&rt.config.pipeline).unwrap_or_default(),
    );
    md.insert(
        "cluster".into(),
        serde_json::to_string(&rt.cluster).unwrap_or_default(),
    );
    md.insert("frame_id".into(), rt.config.frame_id.clone());
    md
}

/// `jobs` for [`ReplayOptions::jobs`], 0 meaning one per core.
pub fn jobs_or_cores(jobs: usize) -> usize {
    if jobs > 0 {
        jobs
    } else {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    }
}

/// Replays `bags` in order through one pipeline (see the module docs), and collects the
/// results; with a feature budget only a sample of them keeps its features
/// ([`FeatureSample`]).
pub fn replay_bags(
    rt: &Runtime,
    bags: &[PathBuf],
    opts: &ReplayOptions,
) -> Result<Vec<SequenceResult>> {
    let mut out = Vec::with_capacity(bags.len());
    let mut sample = opts
        .feature_frames
        .filter(|_| opts.keep_features)
        .map(FeatureSample::new);
    replay_each(rt, bags, opts, |r| {
        out.push(r);
        if let Some(s) = sample.as_mut() {
            s.offer(&mut out);
        }
        Ok(())
    })?;
    if let Some(s) = sample {
        s.log();
    }
    Ok(out)
}

/// Replays `bags` in order through one pipeline (see the module docs), handing each bag's
/// result to `each` as soon as it is done, so that a caller that digests them
/// ([`crate::report::ReportBuilder`]) holds one bag's frames at a time.
/// `opts.feature_frames` is the caller's to apply.
pub fn replay_each(
    rt: &Runtime,
    bags: &[PathBuf],
    opts: &ReplayOptions,
    mut each: impl FnMut(SequenceResult) -> Result<()>,
) -> Result<()> {
    if opts.jobs > 1 && bags.len() > 1 {
        return ahead::replay_each_parallel(rt, bags, opts, opts.jobs.min(bags.len()), &mut each);
    }
    let mut session = replay_session(rt)?;
    replay_in_order(rt, &mut session, bags, opts, &mut each, &mut |_| {})
}

/// The in-order replay both [`replay_each`] paths run: each bag through `session`, its result
/// to `each`; `serve(Some(i))` before bag `i` and `serve(None)` after it, also when it fails
/// (the parallel replay connects the bag's precomputed windows there).
fn replay_in_order(
    rt: &Runtime,
    session: &mut Session,
    bags: &[PathBuf],
    opts: &ReplayOptions,
    each: &mut dyn FnMut(SequenceResult) -> Result<()>,
    serve: &mut dyn FnMut(Option<usize>),
) -> Result<()> {
    let bar = crate::progress::or_quiet(&opts.progress);
    bar.start(bags.len() as u64, "bags", "replay");
    let mut frames = 0usize;
    for (i, bag) in bags.iter().enumerate() {
        bar.message(&format!(
            "{frames} frames, {}",
            bag.file_name()
                .map(|s| s.to_string_lossy())
                .unwrap_or_default()
        ));
        serve(Some(i));
        let r = replay_bag(rt, session, bag, opts);
        serve(None);
        let r = r?;
        frames += r.frames.len();
        tracing::debug!(bag = %bag.display(), frames = r.frames.len(), segments = r.segments, "replayed");
        each(r)?;
        bar.inc(1);
    }
    bar.finish();
    Ok(())
}

/// A sample of whole sequences whose features are kept, within a budget of labelled frames.
///
/// Each sequence gets a pseudo-random key from its name and bag path; the sample is the
/// sequences of smallest key whose frames fit the budget. That set does not depend on the
/// order the bags come in and is the same on every run; every take is equally likely to come
/// early in key order, though a long take is a little less likely to still fit. Whole
/// sequences, not frames, are sampled because the estimate of M works on runs of frames.
#[derive(Debug)]
pub struct FeatureSample {
    budget: usize,
    /// (key, caller's id, labelled frames) of the kept sequences.
    kept: Vec<(u64, usize, usize)>,
    /// Smallest key dropped so far: a sequence of larger key can never be kept again.
    min_dropped: Option<u64>,
    total: usize,
    dropped: usize,
}

/// What [`FeatureSample::offer_id`] decided.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Offered {
    /// Whether the offered sequence is in the sample.
    pub kept: bool,
    /// Ids of earlier sequences that fell out of it (their features are to be freed).
    pub evicted: Vec<usize>,
}

impl FeatureSample {
    /// An empty sample with room for `budget` labelled frames' features.
    pub fn new(budget: usize) -> Self {
        FeatureSample {
            budget,
            kept: Vec::new(),
            min_dropped: None,
            total: 0,
            dropped: 0,
        }
    }

    /// Offers the sequence the caller calls `id` (its `name`, `bag`, and `frames` labelled
    /// frames with features).
    pub fn offer_id(&mut self, id: usize, name: &str, bag: &Path, frames: usize) -> Offered {
        let key = sample_key(name, bag);
        let mut evicted = Vec::new();
        if self.min_dropped.is_some_and(|d| key >= d) {
            self.dropped += 1;
            return Offered {
                kept: false,
                evicted,
            };
        }
        self.kept.push((key, id, frames));
        self.total += frames;
        while self.total > self.budget {
            let Some(pos) = (0..self.kept.len()).max_by_key(|&i| self.kept[i].0) else {
                break;
            };
            let (k, i, n) = self.kept.swap_remove(pos);
            self.total -= n;
            self.dropped += 1;
            self.min_dropped = Some(self.min_dropped.map_or(k, |d| d.min(k)));
            evicted.push(i);
        }
        let kept = !evicted.contains(&id);
        evicted.retain(|&i| i != id);
        Offered { kept, evicted }
    }

    /// Offers the last sequence of `results` (its index the id) to the sample; the features
    /// of whatever falls out of it (that one, or earlier ones of larger key) are freed.
    pub fn offer(&mut self, results: &mut [SequenceResult]) {
        let Some(idx) = results.len().checked_sub(1) else {
            return;
        };
        let r = &results[idx];
        if r.features.is_empty() {
            return;
        }
        let n = r.frames.iter().filter(|f| f.truth >= 0).count();
        let o = self.offer_id(idx, &r.name, &r.bag, n);
        if !o.kept {
            results[idx].features = Vec::new();
        }
        for i in o.evicted {
            results[i].features = Vec::new();
        }
    }

    /// Labelled frames whose features are kept.
    pub fn frames(&self) -> usize {
        self.total
    }

    /// Logs what the budget left out, if anything.
    pub fn log(&self) {
        if self.dropped > 0 {
            tracing::info!(
                kept = self.kept.len(),
                dropped = self.dropped,
                frames = self.total,
                budget = self.budget,
                "features kept for a sample of the sequences (feature budget)"
            );
        }
    }
}

/// FNV-1a over the name and the path: stable across runs, platforms and Rust versions,
/// unlike `std`'s hasher.
fn sample_key(name: &str, bag: &Path) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.bytes().chain([0]).chain(bag.to_string_lossy().bytes()) {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The test-split bags among `bags` (by the `split` key of their `owas` metadata); all of them
/// when none says its split. A bag whose metadata cannot be read (it cannot be opened, or the
/// damage took its metadata) is kept, so that the evaluation reports it.
pub fn test_bags(bags: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut with_split = 0usize;
    let mut test = Vec::new();
    for b in bags {
        let r = match BagReader::open(b) {
            Ok(r) => r,
            Err(e) => {
                tracing::debug!("{e}");
                test.push(b.clone());
                continue;
            }
        };
        match r.owas_metadata().and_then(|m| m.get("split")) {
            Some(s) => {
                with_split += 1;
                if Split::parse(s) == Some(Split::Test) {
                    test.push(b.clone());
                }
            }
            None if r.salvage().is_damaged() => test.push(b.clone()),
            None => {}
        }
    }
    if with_split == 0 {
        tracing::warn!(
            "no bag states its split: evaluating all {} bags",
            bags.len()
        );
        return Ok(bags.to_vec());
    }
    Ok(test)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A replayed sequence of `n` labelled frames with (one-channel) features.
    fn seq(name: &str, n: usize) -> SequenceResult {
        let mut r =
            SequenceResult::empty(name.into(), Path::new("/bags").join(name).as_path(), None);
        r.frames = (0..n)
            .map(|i| FrameRow {
                frame: i as u64,
                stamp_ns: i as i64,
                truth: 0,
                label_id: 0,
                closed_set: 0,
                novel: false,
                score: 0.0,
                known_confidence: 1.0,
                pseudo_class: -1,
            })
            .collect();
        r.features = vec![1.0; n];
        r
    }

    fn kept(budget: usize, order: &[(&str, usize)]) -> (Vec<String>, usize) {
        let mut s = FeatureSample::new(budget);
        let mut out = Vec::new();
        for &(name, n) in order {
            out.push(seq(name, n));
            s.offer(&mut out);
        }
        let mut names: Vec<String> = out
            .iter()
            .filter(|r| !r.features.is_empty())
            .map(|r| r.name.clone())
            .collect();
        names.sort();
        let frames: usize = out.iter().map(|r| r.features.len()).sum();
        assert_eq!(frames, s.frames());
        (names, frames)
    }

    #[test]
    fn the_feature_sample_fits_the_budget_whatever_the_order_of_the_bags() {
        let seqs = [
            ("a", 30),
            ("b", 50),
            ("c", 20),
            ("d", 40),
            ("e", 10),
            ("f", 25),
            ("g", 35),
        ];
        let (names, frames) = kept(80, &seqs);
        assert!(frames <= 80 && !names.is_empty(), "{names:?} {frames}");
        let mut rev = seqs;
        rev.reverse();
        assert_eq!(kept(80, &rev), (names.clone(), frames));
        let mut mixed = seqs;
        mixed.swap(0, 5);
        mixed.swap(2, 6);
        assert_eq!(kept(80, &mixed), (names.clone(), frames));
        // The sample is the longest run of smallest keys that fits.
        let mut by_key: Vec<(u64, &str, usize)> = seqs
            .iter()
            .map(|&(n, k)| (sample_key(n, &Path::new("/bags").join(n)), n, k))
            .collect();
        by_key.sort();
        let mut want = Vec::new();
        let mut total = 0;
        for (_, n, k) in by_key {
            if total + k > 80 {
                break;
            }
            total += k;
            want.push(n.to_string());
        }
        want.sort();
        assert_eq!(names, want);
        // A budget above the corpus keeps everything; one below every sequence keeps nothing.
        assert_eq!(kept(1000, &seqs).0.len(), seqs.len());
        assert_eq!(kept(5, &seqs), (Vec::new(), 0));
    }
}
