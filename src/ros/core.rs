//! The DDS-free heart of the node: input messages in, output messages out.
//!
//! [`NodeCore`] drives the one online [`Session`] with each message in arrival order, as
//! the replay drives it with a bag's messages, so the same input gives the same decisions,
//! segments and markers. Around it the node adds timing: input rate, inference and latency
//! percentiles, and the diagnostics (rejects by reason, frames skipped by back-pressure).
//! Nothing here stops on bad input: the assembler rejects and counts malformed messages,
//! and a failing inference is logged and counted.

use std::collections::VecDeque;
use std::time::Instant;

use crate::layout::Layout;
use crate::msg::{ActionSegment, ActionSegmentation, Header, Objects, Skeleton, Time};
use crate::stream::{Event, Input as SessionInput, Pipeline, RejectCounts, Session, SessionStats};

use super::queue::{Input, QueueStats};
use super::NodeConfig;
use crate::msg::std_msgs::{DiagnosticArray, DiagnosticStatus, KeyValue, MarkerArray};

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

/// Counters of the node beyond the pipeline's own: its session's.
pub type NodeStats = SessionStats;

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
    session: Session,
    layout_name: String,
    infer_ms: Recent,
    latency_ms: Recent,
    skeleton_arrivals: VecDeque<Instant>,
    last_input: Option<Instant>,
    started: Instant,
    events: Vec<Event>,
}

impl NodeCore {
    /// A core around a ready pipeline for `layout`.
    pub fn new(cfg: &NodeConfig, layout: &Layout, pipeline: Pipeline) -> Self {
        NodeCore {
            cfg: cfg.clone(),
            session: Session::new(layout, pipeline, cfg.session_config()),
            layout_name: layout.name.clone(),
            infer_ms: Recent::default(),
            latency_ms: Recent::default(),
            skeleton_arrivals: VecDeque::new(),
            last_input: None,
            started: Instant::now(),
            events: Vec::new(),
        }
    }

    /// The pipeline (for its counters).
    pub fn pipeline(&self) -> &Pipeline {
        self.session.pipeline()
    }

    /// The pipeline, to change its live settings (threshold, smoothing).
    pub fn pipeline_mut(&mut self) -> &mut Pipeline {
        self.session.pipeline_mut()
    }

    /// Changes how long a stream may go without input before it is ended.
    pub fn set_stream_gap_s(&mut self, s: f64) {
        self.cfg.stream_gap_s = s;
    }

    /// The node's own counters.
    pub fn stats(&self) -> NodeStats {
        self.session.stats()
    }

    /// Input and assembly counts over all streams, labels included.
    pub fn total_rejects(&self) -> RejectCounts {
        self.session.total_rejects()
    }

    /// Whether a stream is running (input seen since the last end of stream).
    pub fn stream_open(&self) -> bool {
        self.session.stream_open()
    }

    /// When the last input arrived.
    pub fn last_input(&self) -> Option<Instant> {
        self.last_input
    }

    /// Takes one input message; returns what to publish because of it.
    pub fn handle(&mut self, input: Input) -> Outputs {
        let received = input.received();
        self.last_input = Some(received);
        // The log time only orders the session's inputs, and the node feeds them in arrival
        // order: the time since the node started is enough.
        let log_ns = received.saturating_duration_since(self.started).as_nanos() as u64;
        let input = match input {
            Input::Skeleton(s, _) => {
                self.skeleton_arrivals.push_back(received);
                while self.skeleton_arrivals.len() > 256 {
                    self.skeleton_arrivals.pop_front();
                }
                SessionInput::Skeleton(s)
            }
            Input::Objects(o, _) => SessionInput::Objects(o),
        };
        let t0 = Instant::now();
        let mut events = std::mem::take(&mut self.events);
        // A failed inference is counted by the session and logged there; the node goes on.
        let _ = self.session.push(log_ns, input, &mut events);
        let out = self.outputs(&mut events, t0, received);
        self.events = events;
        out
    }

    /// Ends the current stream: decides every pending frame, closes the open segment, and
    /// starts afresh (stamps may restart; pseudo-class ids stay stable).
    pub fn end_stream(&mut self) -> Outputs {
        if !self.session.stream_open() {
            return Outputs::default();
        }
        let t0 = Instant::now();
        let newest = self.last_input.unwrap_or(t0);
        let mut events = std::mem::take(&mut self.events);
        // Ground truth is not the node's business; failed inferences are counted.
        let _ = self.session.end_stream(&mut events);
        let out = self.outputs(&mut events, t0, newest);
        self.events = events;
        out
    }

    /// What the session's events publish, with the inference and latency figures.
    fn outputs(&mut self, events: &mut Vec<Event>, t0: Instant, received: Instant) -> Outputs {
        let mut out = Outputs::default();
        for ev in events.drain(..) {
            match ev {
                Event::Input { .. } => {}
                // One input may decide frames twice (the end of a stream a stamp reset
                // closes, then the new one): one message carries them all.
                Event::Actions { message, .. } => match &mut out.actions {
                    Some(a) => {
                        a.header = message.header;
                        a.frames.extend(message.frames);
                    }
                    None => out.actions = Some(message),
                },
                Event::Segment { segment, .. } => out.segments.push(segment),
                Event::Markers { markers, .. } => out.markers = Some(markers),
            }
        }
        if out.actions.is_some() {
            let done = Instant::now();
            self.infer_ms.push((done - t0).as_secs_f64() * 1e3);
            self.latency_ms.push((done - received).as_secs_f64() * 1e3);
            out.newest_input = Some(received);
        }
        out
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
        let rejects: RejectCounts = self.session.total_rejects();
        let ps = self.session.pipeline().stats();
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
        kv(
            "inference_errors",
            self.session.stats().inference_errors.to_string(),
        );
        kv(
            "streams_ended",
            self.session.stats().streams_ended.to_string(),
        );
        kv(
            "stamp_resets",
            self.session.stats().stamp_resets.to_string(),
        );
        let cl = self.session.pipeline().clusterer();
        kv("cluster_m", cl.config().m.to_string());
        kv("pseudo_classes_open", cl.open_classes().to_string());
        if let Some(o) = cl.open_stats() {
            kv("pseudo_classes_opened", o.opened.to_string());
            kv("pseudo_classes_merged", o.merged.to_string());
            kv("pseudo_classes_closed", o.closed.to_string());
            kv("novel_frames_ungrouped", o.ungrouped.to_string());
        }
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
        kv("input_rejected", rejected.to_string());
        let skipped = queue.frames_skipped_backpressure + queue.objects_skipped_backpressure;
        let idle = self
            .last_input
            .is_none_or(|t| t.elapsed().as_secs_f64() > self.cfg.stream_gap_s);
        let (level, message) = if self.session.stats().inference_errors > 0 {
            (
                DiagnosticStatus::ERROR,
                format!(
                    "{} inferences failed",
                    self.session.stats().inference_errors
                ),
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
