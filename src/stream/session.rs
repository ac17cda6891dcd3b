//! The one online path from input messages to output messages.
//!
//! A [`Session`] owns everything between the transport and the model: the log-time order of
//! the inputs ([`LogOrder`]), the frame assembly and decisions of the [`Pipeline`], the
//! ground truth of the stream ([`LabelTable`]), the segments ([`SegmentBuilder`]), the
//! `/owas/actions` messages and the markers. The node, the replay and the evaluation drive
//! it with the same messages in the same order and get the same [`Event`]s back; the node
//! adds DDS and timing, the replay adds bags and the report.
//!
//! A skeleton stamp far behind the newest one (`stamp_reset_ns`) means the source restarted
//! (a bag played again, a camera driver restarted): the stream ends there and a new one
//! starts, with pseudo-class ids kept. Ground truth is kept until the driver ends the stream
//! with [`Session::end_stream`], which hands it back with the stream's counts.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::layout::Layout;
use crate::msg::std_msgs::{ColorRGBA, Marker, MarkerArray, Pose, Vector3};
use crate::msg::{
    ActionSegment, ActionSegmentation, FrameLabel, Header, Objects, Point, Skeleton, Time,
};

use super::labels::LabelTable;
use super::order::LogOrder;
use super::{actions_message, DecidedFrame, Pipeline, RejectCounts, SegmentBuilder};

/// Markers of the newest decision (`/owas/markers`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MarkersConfig {
    /// Publish markers at all.
    pub enabled: bool,
    /// Factor from layout units to metres; `None` = from the layout's unit (mm → 0.001).
    pub scale: Option<f64>,
    /// Sphere diameter of the joints, metres.
    pub joint_size: f64,
    /// Text height, metres.
    pub text_size: f64,
}

impl Default for MarkersConfig {
    fn default() -> Self {
        MarkersConfig {
            enabled: true,
            scale: None,
            joint_size: 0.04,
            text_size: 0.08,
        }
    }
}

/// How a [`Session`] frames its stream.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionConfig {
    /// `frame_id` of the output headers; empty = the latest skeleton's.
    pub frame_id: String,
    /// Inputs held back to restore log-time order (0 = none: the arrival order is the order).
    pub reorder_window: usize,
    /// A skeleton stamp this far (ns) behind the newest one ends the stream and starts a
    /// new one; `None` = never (such a skeleton is rejected as going backwards).
    pub stamp_reset_ns: Option<i64>,
    /// Markers of the newest decision, when enabled.
    pub markers: MarkersConfig,
}

impl Default for SessionConfig {
    fn default() -> Self {
        SessionConfig {
            frame_id: String::new(),
            reorder_window: 0,
            stamp_reset_ns: None,
            markers: MarkersConfig {
                enabled: false,
                ..MarkersConfig::default()
            },
        }
    }
}

/// One input message.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    /// A skeleton frame.
    Skeleton(Skeleton),
    /// Object centres.
    Objects(Objects),
    /// Ground truth.
    Label(FrameLabel),
}

/// What a session emits, in order. Each output carries the log time of the input that
/// caused it: when the node publishes it, and when the replay logs it.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// An input, released in log-time order just before what it causes.
    Input {
        /// Its log time.
        log_ns: u64,
        /// The message.
        input: Input,
    },
    /// Frames decided, with their `/owas/actions` message.
    Actions {
        /// Log time of the deciding input (the stream's newest at its end).
        log_ns: u64,
        /// The message to publish.
        message: ActionSegmentation,
        /// The decided frames behind it (model output included).
        frames: Vec<DecidedFrame>,
    },
    /// A segment closed (`/owas/segments`).
    Segment {
        /// Log time of the input that closed it.
        log_ns: u64,
        /// The segment.
        segment: ActionSegment,
    },
    /// Markers of the newest decision (`/owas/markers`).
    Markers {
        /// Log time of the deciding input.
        log_ns: u64,
        /// The markers.
        markers: MarkerArray,
    },
}

/// Counters of a session beyond the pipeline's own.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SessionStats {
    /// Streams ended (by the driver or by a stamp reset).
    pub streams_ended: u64,
    /// Streams restarted because a skeleton stamp jumped far back.
    pub stamp_resets: u64,
    /// Inferences that failed (their frames may stay undecided).
    pub inference_errors: u64,
    /// Frames decided and emitted on `/owas/actions`.
    pub frames_published: u64,
    /// `/owas/actions` messages.
    pub actions_messages: u64,
    /// Segments closed.
    pub segments_closed: u64,
    /// Ground-truth label messages taken.
    pub label_messages: u64,
    /// Inputs that came later than the reorder window allows (fed late, counted).
    pub late_inputs: u64,
}

/// What a stream leaves when the driver ends it.
#[derive(Debug, Clone)]
pub struct StreamEnd {
    /// Its ground truth.
    pub labels: LabelTable,
    /// Its frame assembly counts, plus invalid labels.
    pub rejects: RejectCounts,
}

/// The online session (see the module docs).
pub struct Session {
    cfg: SessionConfig,
    pipeline: Pipeline,
    order: LogOrder<Input>,
    segments: SegmentBuilder,
    labels: LabelTable,
    /// Reject counts when the driver's stream began, and label counts of that stream.
    rejects_at_start: RejectCounts,
    label_rejects: RejectCounts,
    num_joints: usize,
    marker_scale: f64,
    input_frame_id: String,
    stream_name: String,
    recent_joints: VecDeque<(Time, Vec<Point>)>,
    last_skeleton_ns: Option<i64>,
    newest_log: u64,
    open: bool,
    stats: SessionStats,
}

impl Session {
    /// A session around a pipeline built for `layout`.
    pub fn new(layout: &Layout, pipeline: Pipeline, cfg: SessionConfig) -> Self {
        let marker_scale =
            cfg.markers
                .scale
                .unwrap_or(if layout.unit == "mm" { 0.001 } else { 1.0 });
        let slop = pipeline.config().sync.slop_ns;
        Session {
            order: LogOrder::new(cfg.reorder_window),
            segments: SegmentBuilder::new(cfg.frame_id.clone()),
            labels: LabelTable::new(layout.num_classes(), slop),
            rejects_at_start: pipeline.total_rejects(),
            label_rejects: RejectCounts::default(),
            num_joints: layout.num_joints,
            marker_scale,
            input_frame_id: String::new(),
            stream_name: "stream".into(),
            recent_joints: VecDeque::new(),
            last_skeleton_ns: None,
            newest_log: 0,
            open: false,
            stats: SessionStats::default(),
            pipeline,
            cfg,
        }
    }

    /// The pipeline (for its counters and settings).
    pub fn pipeline(&self) -> &Pipeline {
        &self.pipeline
    }

    /// The pipeline, to change its live settings (threshold, smoothing).
    pub fn pipeline_mut(&mut self) -> &mut Pipeline {
        &mut self.pipeline
    }

    /// The session's counters.
    pub fn stats(&self) -> SessionStats {
        SessionStats {
            late_inputs: self.order.late(),
            ..self.stats
        }
    }

    /// Names the current stream in log messages (the replay names it after its bag).
    pub fn set_stream_name(&mut self, name: &str) {
        self.stream_name = name.to_string();
    }

    /// Whether a stream is running (input taken since the last end of stream).
    pub fn stream_open(&self) -> bool {
        self.open
    }

    /// Input and assembly counts over all streams, labels included.
    pub fn total_rejects(&self) -> RejectCounts {
        let mut r = self.pipeline.total_rejects();
        r.invalid_labels += self.label_rejects.invalid_labels;
        r
    }

    /// Takes one input logged at `log_ns`, appending what it causes to `out`.
    ///
    /// A failing inference does not stop the session: it is counted, the rest is processed,
    /// and the first such error is returned after everything else is in `out`.
    pub fn push(&mut self, log_ns: u64, input: Input, out: &mut Vec<Event>) -> Result<()> {
        self.open = true;
        let due = self.order.push(log_ns, input);
        let mut first_err = None;
        for (t, input) in due {
            if let Err(e) = self.take(t, input, out) {
                first_err.get_or_insert(e);
            }
        }
        first_err.map_or(Ok(()), Err)
    }

    /// Ends the stream: releases held inputs, decides every pending frame, closes the open
    /// segment, and starts afresh (stamps may restart; pseudo-class ids stay). Returns the
    /// stream's ground truth and counts. Errors as [`Session::push`].
    pub fn end_stream(&mut self, out: &mut Vec<Event>) -> Result<StreamEnd> {
        let mut first_err = None;
        for (t, input) in self.order.restart() {
            if let Err(e) = self.take(t, input, out) {
                first_err.get_or_insert(e);
            }
        }
        if let Err(e) = self.finish_stream(out) {
            first_err.get_or_insert(e);
        }
        let total = self.pipeline.total_rejects();
        let mut rejects = total.since(&self.rejects_at_start);
        rejects.invalid_labels += self.label_rejects.invalid_labels;
        self.rejects_at_start = total;
        self.label_rejects = RejectCounts::default();
        let fresh = LabelTable::new(self.labels.num_classes(), self.labels.slop_ns());
        let end = StreamEnd {
            labels: std::mem::replace(&mut self.labels, fresh),
            rejects,
        };
        first_err.map_or(Ok(end), Err)
    }

    fn frame_id(&self) -> &str {
        if self.cfg.frame_id.is_empty() {
            &self.input_frame_id
        } else {
            &self.cfg.frame_id
        }
    }

    /// One input in log-time order.
    fn take(&mut self, log_ns: u64, input: Input, out: &mut Vec<Event>) -> Result<()> {
        self.newest_log = self.newest_log.max(log_ns);
        let mut reset_err = Ok(());
        if let Input::Skeleton(s) = &input {
            let ns = s.header.stamp.to_nanos();
            if let (Some(reset), Some(last)) = (self.cfg.stamp_reset_ns, self.last_skeleton_ns) {
                if ns < last.saturating_sub(reset) {
                    tracing::info!(
                        from = last,
                        to = ns,
                        "skeleton stamps jumped back: starting a new stream"
                    );
                    self.stats.stamp_resets += 1;
                    reset_err = self.finish_stream(out);
                }
            }
        }
        let decided = match &input {
            Input::Skeleton(s) => {
                let ns = s.header.stamp.to_nanos();
                self.open = true;
                if self.last_skeleton_ns.is_none_or(|l| ns > l) {
                    self.last_skeleton_ns = Some(ns);
                }
                if !s.header.frame_id.is_empty() && s.header.frame_id != self.input_frame_id {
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
                self.pipeline.push_skeleton(s)
            }
            Input::Objects(o) => {
                self.open = true;
                self.pipeline.push_objects(o)
            }
            Input::Label(l) => {
                self.stats.label_messages += 1;
                self.labels
                    .push(l, &mut self.label_rejects, &self.stream_name);
                Ok(Vec::new())
            }
        };
        out.push(Event::Input { log_ns, input });
        let r = self.emit(log_ns, decided, out);
        reset_err.and(r)
    }

    /// Decides what is pending and closes the segment; the window and the sync restart.
    fn finish_stream(&mut self, out: &mut Vec<Event>) -> Result<()> {
        if !self.open {
            return Ok(());
        }
        let log_ns = self.newest_log;
        let decided = self.pipeline.new_stream();
        let r = self.emit(log_ns, decided, out);
        if let Some(seg) = self.segments.finish() {
            let segment = self.with_frame_id(seg);
            out.push(Event::Segment { log_ns, segment });
            self.stats.segments_closed += 1;
        }
        self.open = false;
        self.last_skeleton_ns = None;
        self.recent_joints.clear();
        self.stats.streams_ended += 1;
        r
    }

    fn with_frame_id(&self, mut seg: ActionSegment) -> ActionSegment {
        if seg.header.frame_id.is_empty() {
            seg.header.frame_id = self.frame_id().to_string();
        }
        seg
    }

    fn emit(
        &mut self,
        log_ns: u64,
        decided: Result<Vec<DecidedFrame>>,
        out: &mut Vec<Event>,
    ) -> Result<()> {
        let frames = match decided {
            Ok(f) => f,
            Err(e) => {
                self.stats.inference_errors += 1;
                if self.stats.inference_errors <= 3 {
                    tracing::error!("inference failed: {e}");
                } else {
                    tracing::debug!("inference failed: {e}");
                }
                return Err(e);
            }
        };
        let frame_id = self.frame_id().to_string();
        let Some(message) = actions_message(&frame_id, &frames) else {
            return Ok(());
        };
        self.stats.frames_published += frames.len() as u64;
        self.stats.actions_messages += 1;
        let mut closed = Vec::new();
        for f in &frames {
            if let Some(seg) = self.segments.push(&f.action) {
                closed.push(self.with_frame_id(seg));
            }
        }
        let markers = if self.cfg.markers.enabled {
            frames.last().and_then(|f| self.markers_for(f, &frame_id))
        } else {
            None
        };
        out.push(Event::Actions {
            log_ns,
            message,
            frames,
        });
        for segment in closed {
            self.stats.segments_closed += 1;
            out.push(Event::Segment { log_ns, segment });
        }
        if let Some(markers) = markers {
            out.push(Event::Markers { log_ns, markers });
        }
        Ok(())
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
        let m = &self.cfg.markers;
        let s = m.joint_size;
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
                    y: top.y + 2.0 * m.text_size,
                    z: top.z,
                },
                ..Default::default()
            },
            scale: Vector3 {
                x: 0.0,
                y: 0.0,
                z: m.text_size,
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
}

/// Runs `inputs` (log time, message) through a fresh stream of `session` and ends it: every
/// event, and the stream's ground truth and counts. What the evaluation of a take, the tests
/// and the replay's parity checks use.
pub fn run_stream(
    session: &mut Session,
    inputs: impl IntoIterator<Item = (u64, Input)>,
) -> Result<(Vec<Event>, StreamEnd)> {
    let mut out = Vec::new();
    for (t, input) in inputs {
        session.push(t, input, &mut out)?;
    }
    let end = session.end_stream(&mut out)?;
    Ok((out, end))
}

/// A take's messages as session inputs, in arrival order with the log times its bag has
/// ([`crate::take::take_arrivals`]).
pub fn take_session_inputs(take: &crate::take::Take) -> impl Iterator<Item = (u64, Input)> + '_ {
    crate::take::take_arrivals(take)
        .into_iter()
        .map(|(t, m)| (t, Input::from(m)))
}

/// The decided frames among `events`, in order.
pub fn decided_frames(events: &[Event]) -> impl Iterator<Item = &DecidedFrame> {
    events.iter().flat_map(|e| match e {
        Event::Actions { frames, .. } => frames.as_slice(),
        _ => &[],
    })
}

impl From<crate::take::TakeMessage<'_>> for Input {
    fn from(m: crate::stream::order::TakeMessage<'_>) -> Self {
        use crate::take::TakeMessage;
        match m {
            TakeMessage::Skeleton(s) => Input::Skeleton(s.clone()),
            TakeMessage::Objects(o) => Input::Objects(o.clone()),
            TakeMessage::Label(l) => Input::Label(l.clone()),
        }
    }
}
