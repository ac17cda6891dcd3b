//! Offline replay: bags of skeleton / objects messages through the same [`Pipeline`] the ROS 2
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
//! one chunk) through a bounded reorder buffer ([`REORDER_WINDOW`] messages), ties kept in file
//! order. One pipeline serves all bags of a run: each bag is a new stream
//! ([`Pipeline::new_stream`]: window and time sync start afresh) while the novel-frame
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

use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::Device;
use serde::{Deserialize, Serialize};

use crate::bag::{
    is_message_error, same_file, BagHealth, BagMessage, BagReader, BagStatus, BagWriter, Decoded,
    TmpGuard, ACTIONS_TOPIC, LABELS_TOPIC, OBJECTS_TOPIC, OWAS_METADATA, SEGMENTS_TOPIC,
    SKELETON_TOPIC,
};
use crate::checkpoint::{self, ModelMeta};
use crate::config::Engine;
use crate::config::{class_sets, RuntimeConfig};
use crate::take::Split;
use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::metrics::{ClassSets, FrameRecord, SequenceRecords};
use crate::model::fast::FastEpgcn;
use crate::model::runner::{batch_input, Runner};
use crate::model::Epgcn;
use crate::msg::FrameLabel;
use crate::novelty::{FeatureStats, Novelty};
use crate::openworld::{ClusterConfig, NoveltyDetector};
use crate::stream::{
    actions_message, DecidedFrame, Pipeline, RejectCounts, SegmentBuilder, StreamInput,
    WindowModel, WindowOutput,
};

/// Messages held back to restore log-time order when a bag's file order differs from it.
pub const REORDER_WINDOW: usize = 4096;

/// A loaded model with everything the pipeline needs, resolved from a [`RuntimeConfig`].
pub struct Runtime {
    /// The configuration as given (with the model path in effect).
    pub config: RuntimeConfig,
    /// The model file.
    pub model_path: PathBuf,
    /// The model file's metadata.
    pub meta: ModelMeta,
    /// The model's layout.
    pub layout: Layout,
    /// Known (model order) and novel layout classes.
    pub classes: ClassSets,
    /// Names of the model's classes, in model order.
    pub class_names: Vec<String>,
    /// The novelty decision in effect.
    pub detector: NoveltyDetector,
    /// Clusterer settings in effect (`m` resolved).
    pub cluster: ClusterConfig,
    /// The model's feature statistics, when it has them.
    pub stats: Option<Arc<FeatureStats>>,
    net: Epgcn,
    fast: Option<Arc<FastEpgcn>>,
    device: Device,
}

/// [`FastEpgcn`] (the GEMM eval path, same function as the candle model) as a
/// [`WindowModel`]; pipelines of one [`Runtime`] share its weights.
struct FastRunner {
    net: Arc<FastEpgcn>,
    v: usize,
    k: usize,
    cd: usize,
}

impl WindowModel for FastRunner {
    fn infer(&mut self, coords: &[f32], t: usize) -> Result<WindowOutput> {
        let x = batch_input(&[coords], t, self.v, &Device::Cpu)?;
        let out = self.net.forward(&x)?;
        Ok(WindowOutput {
            logits: out.logits.squeeze(0)?.flatten_all()?.to_vec1::<f32>()?,
            feat: out.feat.squeeze(0)?.flatten_all()?.to_vec1::<f32>()?,
        })
    }

    fn num_classes(&self) -> usize {
        self.k
    }

    fn feat_dim(&self) -> usize {
        self.cd
    }
}

impl Runtime {
    /// Loads the model named by `model` (or else by the config) for the config's layout.
    pub fn load(config: &RuntimeConfig, model: Option<&Path>) -> Result<Self> {
        let path = model
            .map(Path::to_path_buf)
            .or_else(|| config.model.clone())
            .ok_or_else(|| {
                Error::Config("no model given (use --model or `model:` in the config)".into())
            })?;
        let device = Device::Cpu;
        let loaded = match &config.layout {
            Some(l) => checkpoint::load_for_layout(&path, l, &device)?,
            None => checkpoint::load(&path, &device)?,
        };
        let meta = loaded.meta;
        let layout = meta.layout()?;
        let classes = class_sets(&layout, &meta)?;
        let detector = config.detector(&meta, &path)?;
        let stats = loaded.stats.map(Arc::new);
        // Refuses a feature score for a model without statistics before anything runs.
        Novelty::new(detector.clone(), stats.clone())?;
        let cluster = config.cluster_for(&classes);
        let fast = match config.engine {
            Engine::Fast => Some(Arc::new(FastEpgcn::from_model(&loaded.model)?)),
            Engine::Candle => None,
        };
        let mut config = config.clone();
        config.model = Some(path.clone());
        tracing::info!(
            model = %path.display(),
            layout = %layout.name,
            known = classes.known.len(),
            novel = classes.novel.len(),
            score = ?detector.kind,
            threshold = detector.threshold,
            "model loaded"
        );
        Ok(Runtime {
            class_names: meta.model.classes.clone(),
            config,
            model_path: path,
            layout,
            classes,
            detector,
            cluster,
            stats,
            net: loaded.model.net,
            fast,
            device,
            meta,
        })
    }

    /// The model as a [`WindowModel`] for the configured engine (weights shared, not copied).
    pub fn window_model(&self) -> Box<dyn WindowModel + Send> {
        match &self.fast {
            Some(net) => Box::new(FastRunner {
                net: net.clone(),
                v: self.layout.num_nodes(),
                k: self.class_names.len(),
                cd: self.meta.model.feat_dim(),
            }),
            None => Box::new(Runner::new(self.net.clone(), self.device.clone())),
        }
    }

    /// A fresh pipeline around this model (weights are shared, not copied).
    pub fn pipeline(&self) -> Result<Pipeline> {
        Pipeline::with_novelty(
            &self.layout,
            self.window_model(),
            self.class_names.clone(),
            Novelty::new(self.detector.clone(), self.stats.clone())?,
            &self.cluster,
            &self.config.pipeline,
        )
    }
}

/// Runs `inputs` through `pipeline` in order and flushes it at the end: every frame the
/// messages make, decided exactly as the node decides it (for node-versus-replay parity).
pub fn decide_messages<'a>(
    pipeline: &mut Pipeline,
    inputs: impl IntoIterator<Item = StreamInput<'a>>,
) -> Result<Vec<DecidedFrame>> {
    let mut out = pipeline.push_all(inputs)?;
    out.extend(pipeline.flush()?);
    Ok(out)
}

/// Options of [`replay_bags`].
#[derive(Debug, Clone, Default)]
pub struct ReplayOptions {
    /// Folder for the output bags; `None` = no output bags (evaluation only).
    pub out_dir: Option<PathBuf>,
    /// Keep each frame's feature vector (for ACC_OOD and the t-SNE plot; only for labelled
    /// frames).
    pub keep_features: bool,
    /// Keep each labelled frame's logits (for calibration).
    pub keep_logits: bool,
    /// Show a progress bar on stderr (hidden when stderr is not a terminal).
    pub progress: bool,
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

/// Streams a bag's messages in log-time order (see the module docs): decoded messages, with
/// undecodable ones reported as `Ok(None)`-like skips through [`Ordered::Undecodable`].
enum Ordered {
    Message(BagMessage),
    Undecodable(Error),
}

struct LogOrder {
    reader: BagReader,
    heap: BinaryHeap<Reverse<(u64, u64, usize)>>,
    slots: Vec<Option<BagMessage>>,
    free: Vec<usize>,
    seq: u64,
    last_out: Option<u64>,
    late: u64,
    done: bool,
}

impl LogOrder {
    fn new(reader: BagReader) -> Self {
        LogOrder {
            reader,
            heap: BinaryHeap::new(),
            slots: Vec::new(),
            free: Vec::new(),
            seq: 0,
            last_out: None,
            late: 0,
            done: false,
        }
    }

    fn hold(&mut self, m: BagMessage) {
        let key = (m.log_time_ns, self.seq);
        self.seq += 1;
        let slot = match self.free.pop() {
            Some(s) => {
                self.slots[s] = Some(m);
                s
            }
            None => {
                self.slots.push(Some(m));
                self.slots.len() - 1
            }
        };
        self.heap.push(Reverse((key.0, key.1, slot)));
    }

    fn pop(&mut self) -> Option<BagMessage> {
        let Reverse((t, _, slot)) = self.heap.pop()?;
        self.free.push(slot);
        if self.last_out.is_some_and(|l| t < l) {
            self.late += 1;
        }
        self.last_out = Some(self.last_out.map_or(t, |l| l.max(t)));
        self.slots[slot].take()
    }

    /// The next message in log-time order. Damage to the bag is not an error here: the
    /// reader goes on after it and keeps the account ([`BagReader::salvage`]).
    fn next(&mut self) -> Option<Ordered> {
        while !self.done && self.heap.len() < REORDER_WINDOW {
            match self.reader.next() {
                None => self.done = true,
                Some(Ok(m)) => self.hold(m),
                Some(Err(e)) if is_message_error(&e) => return Some(Ordered::Undecodable(e)),
                Some(Err(e)) => tracing::debug!("{e}"),
            }
        }
        self.pop().map(Ordered::Message)
    }
}

/// A single message that failed to decode (reading goes on), as opposed to damage that ends
/// the bag. [`BagReader`] names such records `message #N on TOPIC`.
/// Matches ground truth to frame stamps: the label nearest in time within `slop_ns`, ties to
/// the earlier one, ids outside −1..num_classes read as −1 (the rule of
/// [`crate::stream::assemble_take`]).
fn match_labels(
    labels: &mut [FrameLabel],
    frames: &mut [FrameRow],
    num_classes: usize,
    slop_ns: i64,
    counts: &mut RejectCounts,
    name: &str,
) {
    if labels.is_empty() {
        return;
    }
    let mut table: Vec<(i64, i64)> = labels
        .iter()
        .map(|l| {
            let id = l.label_id as i64;
            let id = if (-1..num_classes as i64).contains(&id) {
                id
            } else {
                counts.invalid_labels += 1;
                if counts.invalid_labels <= 3 {
                    tracing::warn!(
                        "`{name}`: label id {id} at {} ns is outside -1..{num_classes}; treated as unlabelled",
                        l.stamp.to_nanos()
                    );
                }
                -1
            };
            (l.stamp.to_nanos(), id)
        })
        .collect();
    table.sort_by_key(|&(t, _)| t);
    for f in frames.iter_mut() {
        let k = table.partition_point(|&(s, _)| s < f.stamp_ns);
        let mut best: Option<(i64, i64)> = None;
        for &(s, id) in table.iter().skip(k.saturating_sub(1)).take(2) {
            let d = (s - f.stamp_ns).abs();
            if d <= slop_ns && best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, id));
            }
        }
        match best {
            Some((_, id)) => f.truth = id,
            None => counts.frames_unlabelled += 1,
        }
    }
    if counts.frames_unlabelled > 0 {
        tracing::warn!(
            "`{name}`: {} of {} frames have no label within {slop_ns} ns",
            counts.frames_unlabelled,
            frames.len()
        );
    }
}

/// Output bag being written to a temporary name, renamed into place by [`Output::commit`].
struct Output {
    writer: BagWriter,
    tmp: PathBuf,
    path: PathBuf,
}

impl Output {
    fn commit(self) -> Result<PathBuf> {
        self.writer.finish()?;
        std::fs::rename(&self.tmp, &self.path).map_err(|e| Error::io(&self.path, e))?;
        Ok(self.path)
    }
}

/// Removes a half-written output when replay of a bag fails.
/// Replays one bag through `pipeline` (a new stream of it) — see the module docs.
pub fn replay_bag(
    rt: &Runtime,
    pipeline: &mut Pipeline,
    bag: &Path,
    opts: &ReplayOptions,
) -> Result<SequenceResult> {
    let stem = || {
        bag.file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let reader = match BagReader::open(bag) {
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

    let mut guard = TmpGuard(None);
    let mut out = match &opts.out_dir {
        Some(dir) => {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
            let file = bag
                .file_name()
                .map(PathBuf::from)
                .unwrap_or_else(|| PathBuf::from(format!("{name}.mcap")));
            let path = dir.join(&file);
            if same_file(&path, bag) {
                return Err(Error::Input(format!(
                    "output bag {} would overwrite its input; choose another --out",
                    path.display()
                )));
            }
            let tmp = dir.join(format!(".{}.partial", file.display()));
            guard.0 = Some(tmp.clone());
            let mut writer = BagWriter::create(&tmp)?;
            let mut md = meta.clone();
            if md.is_empty() {
                md.insert("name".into(), name.clone());
                md.insert("layout".into(), rt.layout.name.clone());
            }
            writer.write_metadata(OWAS_METADATA, &md)?;
            writer.write_metadata("owas.replay", &replay_metadata(rt))?;
            Some(Output { writer, tmp, path })
        }
        None => None,
    };

    let frame_id = rt.config.frame_id.as_str();
    let mut segs = SegmentBuilder::new(frame_id);
    let mut res = SequenceResult::empty(name.clone(), bag, split);
    let mut labels: Vec<FrameLabel> = Vec::new();
    // Features of all frames until the labels are matched at the end; only then is it known
    // which frames are labelled.
    let mut feats: Vec<Vec<f32>> = Vec::new();
    let mut logit_rows: Vec<Vec<f32>> = Vec::new();
    let mut first_index: Option<u64> = None;
    let mut last_log = 0u64;

    let mut emit = |decided: Vec<DecidedFrame>,
                    log_ns: u64,
                    out: &mut Option<Output>,
                    res: &mut SequenceResult,
                    feats: &mut Vec<Vec<f32>>,
                    logit_rows: &mut Vec<Vec<f32>>|
     -> Result<()> {
        if decided.is_empty() {
            return Ok(());
        }
        if let Some(o) = out.as_mut() {
            if let Some(m) = actions_message(frame_id, &decided) {
                o.writer.write(ACTIONS_TOPIC, log_ns, &m)?;
            }
        }
        res.action_messages += 1;
        for d in decided {
            if let Some(seg) = segs.push(&d.action) {
                res.segments += 1;
                if let Some(o) = out.as_mut() {
                    o.writer.write(SEGMENTS_TOPIC, log_ns, &seg)?;
                }
            }
            let first = *first_index.get_or_insert(d.index);
            res.frames.push(row_of(&d, first));
            if opts.keep_features {
                feats.push(d.feat);
            }
            if opts.keep_logits {
                logit_rows.push(d.logits);
            }
        }
        Ok(())
    };

    let mut ordered = LogOrder::new(reader);
    while let Some(item) = ordered.next() {
        let m = match item {
            Ordered::Message(m) => m,
            Ordered::Undecodable(e) => {
                res.undecodable_messages += 1;
                if res.undecodable_messages <= 3 {
                    tracing::warn!("skipping a message: {e}");
                }
                continue;
            }
        };
        last_log = last_log.max(m.log_time_ns);
        let t = m.log_time_ns;
        let decided = match (&m.topic[..], &m.msg) {
            (_, Decoded::Skeleton(s)) => {
                if let Some(o) = out.as_mut() {
                    o.writer.write(SKELETON_TOPIC, t, s)?;
                }
                pipeline.push_skeleton(s)?
            }
            (_, Decoded::Objects(o_msg)) => {
                if let Some(o) = out.as_mut() {
                    o.writer.write(OBJECTS_TOPIC, t, o_msg)?;
                }
                pipeline.push_objects(o_msg)?
            }
            (_, Decoded::Label(l)) => {
                if let Some(o) = out.as_mut() {
                    o.writer.write(LABELS_TOPIC, t, l)?;
                }
                res.label_messages += 1;
                labels.push(l.clone());
                Vec::new()
            }
            _ => {
                res.other_messages += 1;
                Vec::new()
            }
        };
        emit(decided, t, &mut out, &mut res, &mut feats, &mut logit_rows)?;
    }
    res.out_of_order_messages = ordered.late;
    res.health = ordered.reader.salvage().health();
    res.health.log(bag);
    if res.out_of_order_messages > 0 {
        tracing::warn!(
            bag = %bag.display(),
            late = res.out_of_order_messages,
            "messages out of log-time order beyond the reorder window were fed late"
        );
    }
    let decided = pipeline.flush()?;
    emit(
        decided,
        last_log,
        &mut out,
        &mut res,
        &mut feats,
        &mut logit_rows,
    )?;
    res.rejects = pipeline.rejects().clone();
    // The window and the sync restart for the next bag; nothing is pending after the flush.
    let rest = pipeline.new_stream()?;
    debug_assert!(rest.is_empty());
    if let Some(seg) = segs.finish() {
        res.segments += 1;
        if let Some(o) = out.as_mut() {
            o.writer.write(SEGMENTS_TOPIC, last_log, &seg)?;
        }
    }

    match_labels(
        &mut labels,
        &mut res.frames,
        rt.layout.num_classes(),
        rt.config.pipeline.sync.slop_ns,
        &mut res.rejects,
        &name,
    );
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
    // An unreadable bag gives no output bag (the guard removes the partial one).
    if let Some(o) = out.filter(|_| res.health.status != BagStatus::Unreadable) {
        res.output_bag = Some(o.commit()?);
        guard.0 = None;
    }
    Ok(res)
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

/// Replays `bags` in order through one pipeline (see the module docs).
pub fn replay_bags(
    rt: &Runtime,
    bags: &[PathBuf],
    opts: &ReplayOptions,
) -> Result<Vec<SequenceResult>> {
    let mut pipeline = rt.pipeline()?;
    let bar = if opts.progress {
        indicatif::ProgressBar::new(bags.len() as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} bags  {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut out = Vec::with_capacity(bags.len());
    let mut frames = 0usize;
    for bag in bags {
        bar.set_message(format!(
            "{frames} frames, {}",
            bag.file_name()
                .map(|s| s.to_string_lossy())
                .unwrap_or_default()
        ));
        let r = replay_bag(rt, &mut pipeline, bag, opts)?;
        frames += r.frames.len();
        tracing::debug!(bag = %bag.display(), frames = r.frames.len(), segments = r.segments, "replayed");
        out.push(r);
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(out)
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
