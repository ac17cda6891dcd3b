//! The DDS-free heart of the node: input messages in, output messages out.
//!
//! [`NodeCore`] drives the one online [`Pipeline`] with each message in arrival order, as
//! the replay drives it with a bag's messages, so the same input gives the same decisions.
//! Around it: segments close through [`SegmentBuilder`], markers show the newest decision
//! over its skeleton, and the diagnostics report rates, rejects by reason, frames skipped by
//! back-pressure and inference latency. Nothing here stops on bad input: the assembler
//! rejects and counts malformed messages, and a failing inference is logged and counted.

use std::collections::VecDeque;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::layout::Layout;
use crate::msg::{ActionSegment, ActionSegmentation, Header, Objects, Point, Skeleton, Time};
use crate::stream::{actions_message, DecidedFrame, Pipeline, RejectCounts, SegmentBuilder};

use super::queue::{Input, QueueStats};
use crate::msg::std_msgs::{
    ColorRGBA, DiagnosticArray, DiagnosticStatus, KeyValue, Marker, MarkerArray, Pose, Vector3,
};
use super::NodeConfig;

/// What one step of the node publishes.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Outputs {
    /// Decisions for `/owas/actions` (`None` when no frame was decided).
    pub actions: Option<ActionSegmentation>,
    /// Segments that closed, for `/owas/segments`.
    pub segments: Vec<ActionSegment>,
    /// Markers for the newest decision.
    pub markers: Option<MarkerArray>,
    /// When the newest input behind these decisions was received (for latency figures).
    pub newest_input: Option<Instant>,
}

impl Outputs {
    fn merge(&mut self, o: Outputs) {
        match (&mut self.actions, o.actions) {
            (Some(a), Some(b)) => {
                a.header = b.header;
                a.frames.extend(b.frames);
            }
            (a @ None, b) => *a = b,
            _ => {}
        }
        self.segments.extend(o.segments);
        if o.markers.is_some() {
            self.markers = o.markers;
        }
        if o.newest_input.is_some() {
            self.newest_input = o.newest_input;
        }
    }
}

/// Counters of the node beyond the pipeline's own.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct NodeStats {
    /// Streams ended (publisher gone, stamp reset, shutdown).
    pub streams_ended: u64,
    /// Streams restarted because a skeleton stamp jumped far back.
    pub stamp_resets: u64,
    /// Inferences that failed (their frames may stay undecided).
    pub inference_errors: u64,
    /// Frames published on `/owas/actions`.
    pub frames_published: u64,
    /// `/owas/actions` messages.
    pub actions_messages: u64,
    /// Segments closed.
    pub segments_closed: u64,
}

/// Recent durations for percentiles, bounded.
#[derive(Debug, Clone, Default)]
struct Recent {
    values: VecDeque<f64>,
}

impl Recent {
    const CAP: usize = 512;
    fn push(&mut self, v: f64) {
        if self.values.len() == Self::CAP {
            self.values.pop_front();
        }
        self.values.push_back(v);
    }
    fn percentile(&self, p: f64) -> Option<f64> {
        if self.values.is_empty() {
            return None;
        }
        let mut v: Vec<f64> = self.values.iter().copied().collect();
        v.sort_by(f64::total_cmp);
        let k = ((p / 100.0) * (v.len() - 1) as f64).round() as usize;
        v.get(k.min(v.len() - 1)).copied()
    }
}

/// The node's logic without DDS (see the module docs).
pub struct NodeCore {
    cfg: NodeConfig,
    pipeline: Pipeline,
    segments: SegmentBuilder,
    layout_name: String,
    num_joints: usize,
    marker_scale: f64,
    /// Frame id of the latest skeleton (used when the config leaves it empty).
    input_frame_id: String,
    /// Skeleton joint positions of frames not decided yet, for the markers.
    recent_joints: VecDeque<(Time, Vec<Point>)>,
    last_skeleton_ns: Option<i64>,
    stream_open: bool,
    stats: NodeStats,
    infer_ms: Recent,
    latency_ms: Recent,
    skeleton_arrivals: VecDeque<Instant>,
    last_input: Option<Instant>,
    started: Instant,
}

impl NodeCore {
    /// A core around a ready pipeline for `layout`.
    pub fn new(cfg: &NodeConfig, layout: &Layout, pipeline: Pipeline) -> Self {
        let marker_scale =
            cfg.markers
                .scale
                .unwrap_or(if layout.unit == "mm" { 0.001 } else { 1.0 });
        let frame_id = cfg.frame_id.clone();
        NodeCore {
            cfg: cfg.clone(),
            pipeline,
            segments: SegmentBuilder::new(frame_id),
            layout_name: layout.name.clone(),
            num_joints: layout.num_joints,
            marker_scale,
            input_frame_id: String::new(),
            recent_joints: VecDeque::new(),
            last_skeleton_ns: None,
            stream_open: false,
            stats: NodeStats::default(),
            infer_ms: Recent::default(),
            latency_ms: Recent::default(),
            skeleton_arrivals: VecDeque::new(),
            last_input: None,
            started: Instant::now(),
        }
    }

    /// The pipeline (for its counters).
    pub fn pipeline(&self) -> &Pipeline {
        &self.pipeline
    }

    /// The node's own counters.
    pub fn stats(&self) -> NodeStats {
        self.stats
    }

    /// Whether a stream is running (input seen since the last end of stream).
    pub fn stream_open(&self) -> bool {
        self.stream_open
    }

    /// When the last input arrived.
    pub fn last_input(&self) -> Option<Instant> {
        self.last_input
    }

    fn frame_id(&self) -> String {
        if self.cfg.frame_id.is_empty() {
            self.input_frame_id.clone()
        } else {
            self.cfg.frame_id.clone()
        }
    }

    /// Takes one input message; returns what to publish because of it.
    pub fn handle(&mut self, input: &Input) -> Outputs {
        let mut out = Outputs::default();
        let received = input.received();
        self.last_input = Some(received);
        match input {
            Input::Skeleton(s, _) => {
                let ns = s.header.stamp.to_nanos();
                let reset_ns = (self.cfg.stamp_reset_s * 1e9) as i64;
                if let Some(last) = self.last_skeleton_ns {
                    if ns < last.saturating_sub(reset_ns) {
                        tracing::info!(
                            from = last,
                            to = ns,
                            "skeleton stamps jumped back: starting a new stream"
                        );
                        self.stats.stamp_resets += 1;
                        out.merge(self.end_stream());
                    }
                }
                self.skeleton_arrivals.push_back(received);
                while self.skeleton_arrivals.len() > 256 {
                    self.skeleton_arrivals.pop_front();
                }
                self.stream_open = true;
                if self.last_skeleton_ns.is_none_or(|l| ns > l) {
                    self.last_skeleton_ns = Some(ns);
                }
                if !s.header.frame_id.is_empty() {
                    self.input_frame_id = s.header.frame_id.clone();
                }
                if self.cfg.markers.enabled && s.positions.len() == self.num_joints {
                    self.recent_joints
                        .push_back((s.header.stamp, s.positions.clone()));
                    let cap = self.pipeline.config().window + 8;
                    while self.recent_joints.len() > cap {
                        self.recent_joints.pop_front();
                    }
                }
                let t0 = Instant::now();
                let r = self.pipeline.push_skeleton(s);
                out.merge(self.decided(r, t0, received));
            }
            Input::Objects(o, _) => {
                self.stream_open = true;
                let t0 = Instant::now();
                let r = self.pipeline.push_objects(o);
                out.merge(self.decided(r, t0, received));
            }
        }
        out
    }

    /// Ends the current stream: decides every pending frame, closes the open segment, and
    /// starts afresh (stamps may restart; pseudo-class ids stay stable).
    pub fn end_stream(&mut self) -> Outputs {
        let mut out = Outputs::default();
        if !self.stream_open {
            return out;
        }
        let t0 = Instant::now();
        let r = self.pipeline.new_stream();
        let newest = self.last_input.unwrap_or(t0);
        out.merge(self.decided(r, t0, newest));
        if let Some(seg) = self.segments.finish() {
            out.segments.push(self.with_frame_id(seg));
            self.stats.segments_closed += 1;
        }
        self.stream_open = false;
        self.last_skeleton_ns = None;
        self.recent_joints.clear();
        self.stats.streams_ended += 1;
        out
    }

    fn with_frame_id(&self, mut seg: ActionSegment) -> ActionSegment {
        if seg.header.frame_id.is_empty() {
            seg.header.frame_id = self.frame_id();
        }
        seg
    }

    fn decided(
        &mut self,
        r: crate::Result<Vec<DecidedFrame>>,
        t0: Instant,
        received: Instant,
    ) -> Outputs {
        let mut out = Outputs::default();
        let frames = match r {
            Ok(f) => f,
            Err(e) => {
                self.stats.inference_errors += 1;
                if self.stats.inference_errors <= 3 {
                    tracing::error!("inference failed: {e}");
                } else {
                    tracing::debug!("inference failed: {e}");
                }
                return out;
            }
        };
        if frames.is_empty() {
            return out;
        }
        let done = Instant::now();
        self.infer_ms.push((done - t0).as_secs_f64() * 1e3);
        self.latency_ms.push((done - received).as_secs_f64() * 1e3);
        let frame_id = self.frame_id();
        for f in &frames {
            if let Some(seg) = self.segments.push(&f.action) {
                out.segments.push(self.with_frame_id(seg));
                self.stats.segments_closed += 1;
            }
        }
        out.actions = actions_message(&frame_id, &frames);
        self.stats.frames_published += frames.len() as u64;
        self.stats.actions_messages += 1;
        if self.cfg.markers.enabled {
            out.markers = frames.last().and_then(|f| self.markers_for(f, &frame_id));
        }
        out.newest_input = Some(received);
        out
    }

    /// Joint spheres coloured by the decision and a text label above the highest joint.
    fn markers_for(&mut self, f: &DecidedFrame, frame_id: &str) -> Option<MarkerArray> {
        let stamp = f.action.stamp;
        while self.recent_joints.front().is_some_and(|(t, _)| *t < stamp) {
            self.recent_joints.pop_front();
        }
        let (_, joints) = self.recent_joints.front().filter(|(t, _)| *t == stamp)?;
        let k = self.marker_scale;
        let points: Vec<Point> = joints
            .iter()
            .filter(|p| p.x.is_finite() && p.y.is_finite() && p.z.is_finite())
            .map(|p| Point {
                x: p.x * k,
                y: p.y * k,
                z: p.z * k,
            })
            .collect();
        let top = points
            .iter()
            .copied()
            .max_by(|a, b| a.y.total_cmp(&b.y))
            .unwrap_or_default();
        let color = if f.action.novel {
            ColorRGBA {
                r: 1.0,
                g: 0.45,
                b: 0.0,
                a: 1.0,
            }
        } else {
            ColorRGBA {
                r: 0.1,
                g: 0.8,
                b: 0.2,
                a: 1.0,
            }
        };
        let header = Header {
            stamp,
            frame_id: frame_id.to_string(),
        };
        let s = self.cfg.markers.joint_size;
        let joints_marker = Marker {
            header: header.clone(),
            ns: "owas/joints".into(),
            id: 0,
            type_: Marker::SPHERE_LIST,
            action: Marker::ADD,
            pose: Pose::default(),
            scale: Vector3 { x: s, y: s, z: s },
            color,
            points,
            ..Default::default()
        };
        let text = Marker {
            header,
            ns: "owas/label".into(),
            id: 1,
            type_: Marker::TEXT_VIEW_FACING,
            action: Marker::ADD,
            pose: Pose {
                position: Point {
                    x: top.x,
                    y: top.y + 2.0 * self.cfg.markers.text_size,
                    z: top.z,
                },
                ..Default::default()
            },
            scale: Vector3 {
                x: 0.0,
                y: 0.0,
                z: self.cfg.markers.text_size,
            },
            color,
            text: format!(
                "{}{} (novelty {:.2})",
                f.action.label_name,
                if f.action.novel { " [novel]" } else { "" },
                f.action.novelty_score
            ),
            ..Default::default()
        };
        Some(MarkerArray {
            markers: vec![joints_marker, text],
        })
    }

    /// Inference time (one pipeline step that decided frames), p50 and p99 in ms, over the
    /// recent steps; `None` before the first.
    pub fn inference_ms(&self) -> Option<(f64, f64)> {
        Some((
            self.infer_ms.percentile(50.0)?,
            self.infer_ms.percentile(99.0)?,
        ))
    }

    /// Records an end-to-end latency (input received → output published), in ms.
    pub fn record_publish_latency(&mut self, ms: f64) {
        self.latency_ms.push(ms);
    }

    /// The `/diagnostics` message now: input rate, rejected and skipped input by reason,
    /// inference latency, and the node's counters.
    pub fn diagnostics(&self, now: Time, queue: &QueueStats, hardware_id: &str) -> DiagnosticArray {
        let rejects: RejectCounts = self.pipeline.total_rejects();
        let ps = self.pipeline.stats();
        let rate = input_rate(&self.skeleton_arrivals);
        let mut values: Vec<KeyValue> = Vec::new();
        let mut kv = |k: &str, v: String| {
            values.push(KeyValue {
                key: k.to_string(),
                value: v,
            })
        };
        kv("layout", self.layout_name.clone());
        kv("input_rate_hz", format!("{rate:.2}"));
        kv(
            "uptime_s",
            format!("{:.1}", self.started.elapsed().as_secs_f64()),
        );
        kv("frames_in", ps.frames_in.to_string());
        kv("frames_decided", ps.frames_decided.to_string());
        kv("inferences", ps.inferences.to_string());
        kv(
            "frames_dropped_undecided",
            ps.frames_dropped_undecided.to_string(),
        );
        kv(
            "frames_skipped_backpressure",
            queue.frames_skipped_backpressure.to_string(),
        );
        kv(
            "objects_skipped_backpressure",
            queue.objects_skipped_backpressure.to_string(),
        );
        kv("max_frames_waiting", queue.max_frames_waiting.to_string());
        kv("decode_errors", queue.decode_errors.to_string());
        kv("inference_errors", self.stats.inference_errors.to_string());
        kv("streams_ended", self.stats.streams_ended.to_string());
        kv("stamp_resets", self.stats.stamp_resets.to_string());
        let ms = |r: &Recent, p: f64| r.percentile(p).map_or("n/a".into(), |v| format!("{v:.2}"));
        kv("inference_ms_p50", ms(&self.infer_ms, 50.0));
        kv("inference_ms_p99", ms(&self.infer_ms, 99.0));
        kv("latency_ms_p50", ms(&self.latency_ms, 50.0));
        kv("latency_ms_p99", ms(&self.latency_ms, 99.0));
        // Every reject reason, by its field name, so none can be missed.
        if let Ok(serde_json::Value::Object(m)) = serde_json::to_value(&rejects) {
            for (k, v) in m {
                kv(&format!("input.{k}"), v.to_string());
            }
        }
        let rejected = rejects.skeletons_rejected() + rejects.objects_rejected();
        let skipped = queue.frames_skipped_backpressure + queue.objects_skipped_backpressure;
        let idle = self
            .last_input
            .is_none_or(|t| t.elapsed().as_secs_f64() > self.cfg.stream_gap_s);
        let (level, message) = if self.stats.inference_errors > 0 {
            (
                DiagnosticStatus::ERROR,
                format!("{} inferences failed", self.stats.inference_errors),
            )
        } else if rejected > 0 || skipped > 0 {
            (
                DiagnosticStatus::WARN,
                format!("{rejected} input messages rejected, {skipped} skipped (back-pressure)"),
            )
        } else if idle {
            (DiagnosticStatus::STALE, "no recent input".to_string())
        } else {
            (DiagnosticStatus::OK, "running".to_string())
        };
        DiagnosticArray {
            header: Header {
                stamp: now,
                frame_id: String::new(),
            },
            status: vec![DiagnosticStatus {
                level,
                name: format!("{}: pipeline", self.cfg.name),
                message,
                hardware_id: hardware_id.to_string(),
                values,
            }],
        }
    }
}

/// Skeleton messages per second over the recent arrivals (0 with fewer than two).
fn input_rate(arrivals: &VecDeque<Instant>) -> f64 {
    match (arrivals.front(), arrivals.back()) {
        (Some(a), Some(b)) if arrivals.len() >= 2 && b > a => {
            (arrivals.len() - 1) as f64 / (*b - *a).as_secs_f64()
        }
        _ => 0.0,
    }
}

/// The wall clock as a ROS time (for diagnostics headers).
pub fn wall_time() -> Time {
    let ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0);
    Time::from_nanos(ns)
}

/// Helper for tests and the replay: a skeleton input received now.
pub fn skeleton_input(s: Skeleton) -> Input {
    Input::Skeleton(s, Instant::now())
}

/// Helper for tests and the replay: an objects input received now.
pub fn objects_input(o: Objects) -> Input {
    Input::Objects(o, Instant::now())
}
