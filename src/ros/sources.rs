//! Skeleton and object sources besides `owas_msgs`: what body trackers and detectors on a
//! robot actually publish.
//!
//! - Skeletons as `tf2_msgs/TFMessage` on `/tf` (one frame per joint, REP-155 /
//!   openni_tracker style, the child frame named by a pattern such as `{joint}_{body}`), as a
//!   body-tracking `visualization_msgs/MarkerArray` (the Azure Kinect ROS driver: one marker
//!   per joint, id = body id × 100 + joint index), or as `owas_msgs/Skeleton` named in the
//!   tracker's own joint names.
//! - Object centres as `geometry_msgs/PoseArray` with a label per pose, besides
//!   `owas_msgs/Objects`.
//!
//! A [`JointMap`] takes a tracker's joint names to the layout's joints; with several people
//! in view a [`BodyRule`] chooses the one to follow. TF, markers and poses are in metres (ROS's
//! REP-103) and are scaled to the layout's unit (millimetres for Bimacs); an owas skeleton is
//! in the layout's unit already, as the bags are. Everything here turns those messages into
//! the `owas_msgs` the stream already takes, before they are queued, so the rest of the node is
//! the same code whatever the source (and the same frames decide the same way). The
//! conversions are plain functions of the messages, without DDS.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::layout::{Layout, ObjectNodes};
use crate::msg::std_msgs::{Marker, MarkerArray, PoseArray, TFMessage};
use crate::msg::{Header, Object, Objects, Point, Skeleton, Time};

/// The joint maps shipped with owas, by name (`config/joint_maps/NAME.yaml`).
const SHIPPED_MAPS: [(&str, &str); 3] = [
    (
        "openpose_body25",
        include_str!("../../config/joint_maps/openpose_body25.yaml"),
    ),
    (
        "azure_kinect",
        include_str!("../../config/joint_maps/azure_kinect.yaml"),
    ),
    (
        "mediapipe_hands",
        include_str!("../../config/joint_maps/mediapipe_hands.yaml"),
    ),
];

/// The message type a skeleton arrives as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SkeletonFormat {
    /// `owas_msgs/Skeleton`.
    #[default]
    Owas,
    /// `tf2_msgs/TFMessage`: one transform per joint.
    Tf,
    /// `visualization_msgs/MarkerArray`: one marker per joint.
    Markers,
}

/// The message type objects arrive as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObjectsFormat {
    /// `owas_msgs/Objects`.
    #[default]
    Owas,
    /// `geometry_msgs/PoseArray`, pose `i` labelled `labels[i]`.
    PoseArray,
}

/// Which body to follow when a tracker reports several.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BodyRule {
    /// The body whose tracked joints are nearest the sensor (the frame's origin).
    #[default]
    Nearest,
    /// The body with the largest summed confidence over the layout's joints.
    MostConfident,
    /// The body with id `body_id`; frames without it have no skeleton.
    Fixed,
}

/// Where skeletons come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SkeletonSourceConfig {
    /// Message type on `topics.skeleton`.
    pub format: SkeletonFormat,
    /// Tracker joint names to layout joints: a shipped map (`openpose_body25`,
    /// `azure_kinect`, `mediapipe_hands`) or a YAML file in that format. Empty: the tracker
    /// uses the layout's own names (and order).
    pub joint_map: String,
    /// TF: only transforms whose parent is this frame are joints; empty = any parent.
    pub tf_parent_frame: String,
    /// TF: child frame name of a joint, with `{joint}` (a tracker joint name) and optionally
    /// `{body}` (an integer body id), e.g. `{joint}_{body}` for openni_tracker's `head_1`.
    pub tf_frame_pattern: String,
    /// TF: a frame whose transforms stopped arriving is complete after this long, s.
    pub tf_frame_timeout_s: f64,
    /// Markers: marker id = body id × this + joint index.
    pub marker_id_stride: i32,
    /// Which body to follow.
    pub body: BodyRule,
    /// The body id that [`BodyRule::Fixed`] follows.
    pub body_id: i32,
}

impl Default for SkeletonSourceConfig {
    fn default() -> Self {
        SkeletonSourceConfig {
            format: SkeletonFormat::Owas,
            joint_map: String::new(),
            tf_parent_frame: String::new(),
            tf_frame_pattern: "{joint}_{body}".into(),
            tf_frame_timeout_s: 0.1,
            marker_id_stride: 100,
            body: BodyRule::Nearest,
            body_id: 0,
        }
    }
}

/// Where objects come from.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObjectsSourceConfig {
    /// Message type on `topics.objects`.
    pub format: ObjectsFormat,
    /// PoseArray: the object class of pose `i` (layout class names); poses beyond the list
    /// are counted and dropped.
    pub labels: Vec<String>,
}

/// The node's input sources.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SourcesConfig {
    /// Skeleton source.
    pub skeleton: SkeletonSourceConfig,
    /// Objects source.
    pub objects: ObjectsSourceConfig,
}

impl SourcesConfig {
    /// Checks what can be checked without a layout.
    pub fn validate(&self) -> Result<()> {
        let s = &self.skeleton;
        if s.marker_id_stride < 1 {
            return Err(Error::Config(format!(
                "node sources.skeleton.marker_id_stride must be >= 1, got {}",
                s.marker_id_stride
            )));
        }
        if !(s.tf_frame_timeout_s.is_finite() && s.tf_frame_timeout_s > 0.0) {
            return Err(Error::Config(format!(
                "node sources.skeleton.tf_frame_timeout_s must be > 0, got {}",
                s.tf_frame_timeout_s
            )));
        }
        if s.format == SkeletonFormat::Tf {
            FramePattern::parse(&s.tf_frame_pattern)?;
        }
        if self.objects.format == ObjectsFormat::PoseArray && self.objects.labels.is_empty() {
            return Err(Error::Config(
                "node sources.objects.format pose_array needs sources.objects.labels, the class of each pose".into(),
            ));
        }
        Ok(())
    }
}

/// A map file as written (see `config/joint_maps/`).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct JointMapFile {
    name: String,
    #[serde(default)]
    joints: Vec<String>,
    layouts: BTreeMap<String, BTreeMap<String, OneOrMany>>,
}

#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum OneOrMany {
    One(String),
    Many(Vec<String>),
}

/// A tracker's joints, resolved against one layout.
#[derive(Debug, Clone, PartialEq)]
pub struct JointMap {
    name: String,
    /// Tracker joint names, in the tracker's index order.
    tracker: Vec<String>,
    index: HashMap<String, usize>,
    /// Per layout joint, the tracker joints whose mean it is (empty: not tracked).
    sources: Vec<Vec<usize>>,
}

impl JointMap {
    /// The map of a tracker that uses the layout's own joint names, in layout order.
    pub fn identity(layout: &Layout) -> JointMap {
        let tracker: Vec<String> = layout.node_names[..layout.num_joints].to_vec();
        JointMap {
            name: "layout".into(),
            index: tracker
                .iter()
                .enumerate()
                .map(|(i, n)| (n.clone(), i))
                .collect(),
            sources: (0..tracker.len()).map(|i| vec![i]).collect(),
            tracker,
        }
    }

    /// A shipped map by name, or a map file; resolved for `layout`.
    pub fn load(spec: &str, layout: &Layout) -> Result<JointMap> {
        if let Some((_, text)) = SHIPPED_MAPS.iter().find(|(n, _)| *n == spec) {
            return Self::parse(text, spec, layout);
        }
        let path = Path::new(spec);
        if !path.exists() {
            let names: Vec<&str> = SHIPPED_MAPS.iter().map(|(n, _)| *n).collect();
            return Err(Error::Config(format!(
                "joint map `{spec}` is neither a shipped map ({}) nor a file",
                names.join(", ")
            )));
        }
        let text = std::fs::read_to_string(path).map_err(|e| Error::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        Self::parse(&text, spec, layout)
    }

    /// A map from its YAML text; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str, layout: &Layout) -> Result<JointMap> {
        let bad = |why: String| Error::Config(format!("joint map {origin}: {why}"));
        let file: JointMapFile = serde_norway::from_str(text).map_err(|e| bad(e.to_string()))?;
        let Some(entries) = file.layouts.get(&layout.name) else {
            return Err(bad(format!(
                "no mapping for layout `{}` (it maps: {})",
                layout.name,
                file.layouts.keys().cloned().collect::<Vec<_>>().join(", ")
            )));
        };
        let mut tracker = file.joints.clone();
        let listed = !tracker.is_empty();
        let mut index: HashMap<String, usize> = HashMap::new();
        for (i, n) in tracker.iter().enumerate() {
            if index.insert(n.clone(), i).is_some() {
                return Err(bad(format!("tracker joint `{n}` listed twice")));
            }
        }
        let joints = &layout.node_names[..layout.num_joints];
        let mut sources = vec![Vec::new(); joints.len()];
        for (target, from) in entries {
            let Some(slot) = joints.iter().position(|j| j == target) else {
                return Err(bad(format!(
                    "`{target}` is not a joint of layout `{}`",
                    layout.name
                )));
            };
            let names: Vec<&String> = match from {
                OneOrMany::One(n) => vec![n],
                OneOrMany::Many(v) if !v.is_empty() => v.iter().collect(),
                OneOrMany::Many(_) => return Err(bad(format!("`{target}` maps to no joint"))),
            };
            for n in names {
                let i = match index.get(n.as_str()) {
                    Some(&i) => i,
                    None if listed => {
                        return Err(bad(format!(
                            "`{target}` maps to `{n}`, which is not in its joints list"
                        )))
                    }
                    None => {
                        tracker.push(n.clone());
                        index.insert(n.clone(), tracker.len() - 1);
                        tracker.len() - 1
                    }
                };
                sources[slot].push(i);
            }
        }
        Ok(JointMap {
            name: file.name,
            tracker,
            index,
            sources,
        })
    }

    /// The map's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Tracker joint names in the tracker's index order.
    pub fn tracker_joints(&self) -> &[String] {
        &self.tracker
    }

    /// The tracker index of a tracker joint name.
    pub fn tracker_index(&self, name: &str) -> Option<usize> {
        self.index.get(name).copied()
    }

    /// Whether the layout reads tracker joint `i` at all.
    fn is_used(&self, i: usize) -> bool {
        self.sources.iter().any(|s| s.contains(&i))
    }

    /// The layout-order skeleton of one body: a layout joint is present when each of its
    /// tracker joints is, at their mean, with the smallest of their confidences.
    pub fn to_skeleton(&self, header: Header, body: &Body) -> Skeleton {
        let mut positions = Vec::with_capacity(self.sources.len());
        let mut confidence = Vec::with_capacity(self.sources.len());
        for from in &self.sources {
            let got: Option<Vec<(Point, f32)>> = if from.is_empty() {
                None
            } else {
                from.iter()
                    .map(|&i| body.joints.get(i).copied().flatten())
                    .collect()
            };
            match got {
                Some(js) => {
                    let n = js.len() as f64;
                    let mean = js.iter().fold(Point::default(), |a, (p, _)| Point {
                        x: a.x + p.x / n,
                        y: a.y + p.y / n,
                        z: a.z + p.z / n,
                    });
                    positions.push(mean);
                    confidence.push(js.iter().map(|(_, c)| *c).fold(f32::INFINITY, f32::min));
                }
                None => {
                    positions.push(Point::default());
                    confidence.push(0.0);
                }
            }
        }
        Skeleton {
            header,
            joint_names: Vec::new(),
            positions,
            confidence,
        }
    }

    /// Summed confidence over the layout's joints (the `most_confident` rule).
    fn confidence(&self, body: &Body) -> f32 {
        let sk = self.to_skeleton(Header::default(), body);
        sk.confidence.iter().sum()
    }

    /// Distance of the body's tracked layout joints' mean from the origin (`nearest`).
    fn distance(&self, body: &Body) -> f64 {
        let sk = self.to_skeleton(Header::default(), body);
        let present: Vec<&Point> = sk
            .positions
            .iter()
            .zip(&sk.confidence)
            .filter(|(_, &c)| c > 0.0)
            .map(|(p, _)| p)
            .collect();
        if present.is_empty() {
            return f64::INFINITY;
        }
        let n = present.len() as f64;
        let (x, y, z) = present.iter().fold((0.0, 0.0, 0.0), |a, p| {
            (a.0 + p.x / n, a.1 + p.y / n, a.2 + p.z / n)
        });
        (x * x + y * y + z * z).sqrt()
    }
}

/// One tracked body of one frame, in the tracker's joint order.
#[derive(Debug, Clone, PartialEq)]
pub struct Body {
    /// The tracker's body id.
    pub id: i32,
    /// Per tracker joint, its position and confidence when it was reported.
    pub joints: Vec<Option<(Point, f32)>>,
}

/// A TF child-frame pattern: literal text around `{joint}` and an optional `{body}`.
#[derive(Debug, Clone, PartialEq)]
struct FramePattern(Vec<Piece>);

#[derive(Debug, Clone, PartialEq)]
enum Piece {
    Text(String),
    Joint,
    Body,
}

impl FramePattern {
    fn parse(pattern: &str) -> Result<FramePattern> {
        let bad = |why: &str| {
            Error::Config(format!(
                "node sources.skeleton.tf_frame_pattern `{pattern}`: {why}"
            ))
        };
        let mut pieces = Vec::new();
        let mut rest = pattern;
        while !rest.is_empty() {
            if let Some(r) = rest.strip_prefix("{joint}") {
                pieces.push(Piece::Joint);
                rest = r;
            } else if let Some(r) = rest.strip_prefix("{body}") {
                pieces.push(Piece::Body);
                rest = r;
            } else {
                let end = rest[1..].find('{').map_or(rest.len(), |i| i + 1);
                match pieces.last_mut() {
                    Some(Piece::Text(t)) => t.push_str(&rest[..end]),
                    _ => pieces.push(Piece::Text(rest[..end].to_string())),
                }
                rest = &rest[end..];
            }
        }
        let count = |p: &Piece| pieces.iter().filter(|q| *q == p).count();
        if count(&Piece::Joint) != 1 {
            return Err(bad("needs {joint} exactly once"));
        }
        if count(&Piece::Body) > 1 {
            return Err(bad("has {body} more than once"));
        }
        if pieces
            .windows(2)
            .any(|w| !matches!(w[0], Piece::Text(_)) && !matches!(w[1], Piece::Text(_)))
        {
            return Err(bad("{joint} and {body} need text between them"));
        }
        Ok(FramePattern(pieces))
    }

    /// The tracker joint and body id a child frame names (body 0 when the pattern has none).
    fn matches(&self, frame: &str, map: &JointMap) -> Option<(usize, i32)> {
        fn go(
            pieces: &[Piece],
            s: &str,
            map: &JointMap,
            joint: Option<usize>,
            body: i32,
        ) -> Option<(usize, i32)> {
            let Some((first, rest)) = pieces.split_first() else {
                return if s.is_empty() {
                    joint.map(|j| (j, body))
                } else {
                    None
                };
            };
            match first {
                Piece::Text(t) => go(rest, s.strip_prefix(t.as_str())?, map, joint, body),
                Piece::Body => {
                    let digits = s
                        .char_indices()
                        .take_while(|&(i, c)| c.is_ascii_digit() || (i == 0 && c == '-'))
                        .count();
                    (1..=digits).rev().find_map(|n| {
                        let id: i32 = s[..n].parse().ok()?;
                        go(rest, &s[n..], map, joint, id)
                    })
                }
                Piece::Joint => map.tracker.iter().enumerate().find_map(|(i, name)| {
                    go(rest, s.strip_prefix(name.as_str())?, map, Some(i), body)
                }),
            }
        }
        go(&self.0, frame, map, None, 0)
    }
}

/// What the sources did, for `/diagnostics` and the node's report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct SourceStats {
    /// Skeletons made from tracker messages (TF, markers, or renamed owas skeletons).
    pub skeletons_made: u64,
    /// Bodies in the newest tracker frame.
    pub bodies_in_view: u64,
    /// The body followed in the newest frame that had one; −1 before any.
    pub body_followed: i64,
    /// Times the followed body changed.
    pub body_switches: u64,
    /// Tracker frames in which no body met the rule (no skeleton for them).
    pub frames_without_body: u64,
    /// Transforms on the TF topic that are not joints (other frames of the robot's tree).
    pub tf_transforms_ignored: u64,
    /// Joint transforms older than a frame already made, dropped.
    pub tf_transforms_late: u64,
    /// Markers that are not joints (another action, an index past the tracker's joints).
    pub markers_ignored: u64,
    /// Tracker joint names in owas skeletons that the joint map does not know.
    pub joint_names_unknown: u64,
    /// Poses beyond the label list, dropped.
    pub poses_unlabelled: u64,
}

impl SourceStats {
    /// `(key, value)` pairs for a diagnostic status.
    pub fn key_values(&self) -> Vec<(&'static str, String)> {
        vec![
            ("source_skeletons_made", self.skeletons_made.to_string()),
            ("bodies_in_view", self.bodies_in_view.to_string()),
            ("body_followed", self.body_followed.to_string()),
            ("body_switches", self.body_switches.to_string()),
            (
                "source_frames_without_body",
                self.frames_without_body.to_string(),
            ),
            (
                "tf_transforms_ignored",
                self.tf_transforms_ignored.to_string(),
            ),
            ("tf_transforms_late", self.tf_transforms_late.to_string()),
            ("markers_ignored", self.markers_ignored.to_string()),
            (
                "source_joint_names_unknown",
                self.joint_names_unknown.to_string(),
            ),
            ("poses_unlabelled", self.poses_unlabelled.to_string()),
        ]
    }
}

/// A TF frame being gathered: one stamp, each body's joints so far.
#[derive(Debug)]
struct PendingFrame {
    frame_id: String,
    bodies: BTreeMap<i32, Vec<Option<(Point, f32)>>>,
    last_arrival: Instant,
}

/// Turns tracker messages into the layout's skeletons and labelled objects.
#[derive(Debug)]
pub struct Sources {
    cfg: SourcesConfig,
    /// `None`: owas skeletons pass unchanged (the stream maps layout names itself).
    map: Option<JointMap>,
    pattern: Option<FramePattern>,
    pending: BTreeMap<i64, PendingFrame>,
    /// Stamp of the newest TF frame made.
    last_made: Option<i64>,
    followed: Option<i32>,
    /// Layout units per metre.
    scale: f64,
    stats: SourceStats,
}

impl Sources {
    /// The sources of `cfg` for `layout`; a joint map that does not fit the layout, or a
    /// source the layout cannot take, is an error.
    pub fn new(cfg: &SourcesConfig, layout: &Layout) -> Result<Sources> {
        cfg.validate()?;
        let s = &cfg.skeleton;
        let map = match (s.joint_map.is_empty(), s.format) {
            (false, _) => Some(JointMap::load(&s.joint_map, layout)?),
            (true, SkeletonFormat::Owas) => None,
            (true, _) => Some(JointMap::identity(layout)),
        };
        if s.format == SkeletonFormat::Markers {
            let n = map.as_ref().map_or(0, |m| m.tracker.len());
            if n as i64 > s.marker_id_stride as i64 {
                return Err(Error::Config(format!(
                    "node sources.skeleton.marker_id_stride {} is smaller than the tracker's {n} joints",
                    s.marker_id_stride
                )));
            }
        }
        let o = &cfg.objects;
        if o.format == ObjectsFormat::PoseArray {
            match &layout.objects {
                ObjectNodes::Centres { classes } => {
                    if let Some(l) = o.labels.iter().find(|l| !classes.contains(l)) {
                        return Err(Error::Config(format!(
                            "node sources.objects.labels: `{l}` is not an object class of layout `{}` ({})",
                            layout.name,
                            classes.join(", ")
                        )));
                    }
                }
                ObjectNodes::BoxCorners { .. } => {
                    return Err(Error::Config(format!(
                        "node sources.objects.format pose_array gives object centres; layout `{}` needs 3D box corners (owas_msgs/Objects)",
                        layout.name
                    )))
                }
            }
        }
        Ok(Sources {
            pattern: match s.format {
                SkeletonFormat::Tf => Some(FramePattern::parse(&s.tf_frame_pattern)?),
                _ => None,
            },
            cfg: cfg.clone(),
            map,
            pending: BTreeMap::new(),
            last_made: None,
            followed: None,
            scale: units_per_metre(layout),
            stats: SourceStats {
                body_followed: -1,
                ..Default::default()
            },
        })
    }

    /// What the sources did so far.
    pub fn stats(&self) -> SourceStats {
        self.stats
    }

    /// An `owas_msgs/Skeleton`: renamed into the layout's order when a joint map is set and
    /// the message names its joints; otherwise unchanged.
    pub fn skeleton(&mut self, m: Skeleton) -> Skeleton {
        let Some(map) = &self.map else { return m };
        if m.joint_names.is_empty() || m.joint_names.len() != m.positions.len() {
            // Layout order already, or malformed: the stream checks and counts it.
            return m;
        }
        let mut joints = vec![None; map.tracker.len()];
        for (k, name) in m.joint_names.iter().enumerate() {
            match map.tracker_index(name) {
                Some(i) => {
                    let c = m.confidence.get(k).copied().unwrap_or(1.0);
                    if c > 0.0 {
                        joints[i] = Some((m.positions[k], c));
                    }
                }
                None => self.stats.joint_names_unknown += 1,
            }
        }
        self.stats.skeletons_made += 1;
        map.to_skeleton(m.header, &Body { id: 0, joints })
    }

    /// One `/tf` message: the skeletons of the frames it completes, oldest first.
    pub fn tf(&mut self, m: &TFMessage, now: Instant) -> Vec<Skeleton> {
        let (Some(map), Some(pattern)) = (&self.map, &self.pattern) else {
            return Vec::new();
        };
        let parent = &self.cfg.skeleton.tf_parent_frame;
        let mut newest: Option<i64> = None;
        for t in &m.transforms {
            if !parent.is_empty() && t.header.frame_id.trim_start_matches('/') != parent {
                self.stats.tf_transforms_ignored += 1;
                continue;
            }
            let child = t.child_frame_id.trim_start_matches('/');
            let Some((joint, body)) = pattern.matches(child, map) else {
                self.stats.tf_transforms_ignored += 1;
                continue;
            };
            if !map.is_used(joint) {
                self.stats.tf_transforms_ignored += 1;
                continue;
            }
            let stamp = t.header.stamp.to_nanos();
            if self.last_made.is_some_and(|s| stamp <= s) {
                self.stats.tf_transforms_late += 1;
                continue;
            }
            let v = t.transform.translation;
            let scale = self.scale;
            let frame = self.pending.entry(stamp).or_insert_with(|| PendingFrame {
                frame_id: t.header.frame_id.clone(),
                bodies: BTreeMap::new(),
                last_arrival: now,
            });
            frame.last_arrival = now;
            frame
                .bodies
                .entry(body)
                .or_insert_with(|| vec![None; map.tracker.len()])[joint] = Some((
                Point {
                    x: v.x * scale,
                    y: v.y * scale,
                    z: v.z * scale,
                },
                1.0,
            ));
            newest = Some(newest.map_or(stamp, |n: i64| n.max(stamp)));
        }
        // A tracker sends its frames in time order: a newer stamp completes the older ones.
        // Nothing tells whether the newest is complete (another person's joints may follow in
        // the next message), so it waits for the next frame or the timeout: one frame of
        // latency, small beside the pipeline's lookahead.
        let Some(newest) = newest else {
            return Vec::new();
        };
        let older: Vec<i64> = self.pending.range(..newest).map(|(s, _)| *s).collect();
        older
            .into_iter()
            .filter_map(|s| self.make_tf_frame(s))
            .collect()
    }

    /// TF frames that stopped receiving transforms `tf_frame_timeout_s` ago (the last frame
    /// of a stream, or joints the tracker lost), oldest first.
    pub fn flush_tf(&mut self, now: Instant) -> Vec<Skeleton> {
        let timeout = Duration::from_secs_f64(self.cfg.skeleton.tf_frame_timeout_s);
        let due: Vec<i64> = self
            .pending
            .iter()
            .take_while(|(_, f)| now.duration_since(f.last_arrival) >= timeout)
            .map(|(s, _)| *s)
            .collect();
        due.into_iter()
            .flat_map(|s| self.make_tf_frame(s))
            .collect()
    }

    fn make_tf_frame(&mut self, stamp: i64) -> Option<Skeleton> {
        let f = self.pending.remove(&stamp)?;
        self.last_made = Some(stamp);
        let bodies: Vec<Body> = f
            .bodies
            .into_iter()
            .map(|(id, joints)| Body { id, joints })
            .collect();
        let header = Header {
            stamp: Time::from_nanos(stamp),
            frame_id: f.frame_id,
        };
        self.follow(header, &bodies)
    }

    /// One body-tracking `MarkerArray`: the skeleton of the followed body, if any.
    pub fn markers(&mut self, m: &MarkerArray) -> Option<Skeleton> {
        let map = self.map.as_ref()?;
        let stride = self.cfg.skeleton.marker_id_stride;
        let mut header: Option<Header> = None;
        let mut bodies: BTreeMap<i32, Vec<Option<(Point, f32)>>> = BTreeMap::new();
        for mk in &m.markers {
            let joint = mk.id.rem_euclid(stride) as usize;
            if mk.action != Marker::ADD || joint >= map.tracker.len() || !map.is_used(joint) {
                self.stats.markers_ignored += 1;
                continue;
            }
            header.get_or_insert_with(|| mk.header.clone());
            bodies
                .entry(mk.id.div_euclid(stride))
                .or_insert_with(|| vec![None; map.tracker.len()])[joint] =
                Some((scaled(mk.pose.position, self.scale), 1.0));
        }
        // An array with no joint is a tracker frame with nobody in view.
        let header = header.unwrap_or_default();
        let bodies: Vec<Body> = bodies
            .into_iter()
            .map(|(id, joints)| Body { id, joints })
            .collect();
        self.follow(header, &bodies)
    }

    /// Chooses the body to follow among one frame's and makes its skeleton.
    fn follow(&mut self, header: Header, bodies: &[Body]) -> Option<Skeleton> {
        let map = self.map.as_ref()?;
        self.stats.bodies_in_view = bodies.len() as u64;
        let chosen = match self.cfg.skeleton.body {
            BodyRule::Fixed => bodies.iter().find(|b| b.id == self.cfg.skeleton.body_id),
            BodyRule::Nearest => bodies
                .iter()
                .filter(|b| map.distance(b).is_finite())
                .min_by(|a, b| map.distance(a).total_cmp(&map.distance(b))),
            BodyRule::MostConfident => bodies
                .iter()
                .filter(|b| map.confidence(b) > 0.0)
                // The first of equals: bodies come in id order.
                .fold(None::<&Body>, |best, b| match best {
                    Some(x) if map.confidence(x) >= map.confidence(b) => Some(x),
                    _ => Some(b),
                }),
        };
        let Some(body) = chosen else {
            self.stats.frames_without_body += 1;
            return None;
        };
        if self.followed.is_some_and(|f| f != body.id) {
            self.stats.body_switches += 1;
        }
        self.followed = Some(body.id);
        self.stats.body_followed = body.id as i64;
        self.stats.skeletons_made += 1;
        Some(map.to_skeleton(header, body))
    }

    /// A `PoseArray` of object centres: pose `i` is an object of class `labels[i]`. A pose
    /// whose position is NaN stands for an object not seen in this frame (a PoseArray has no
    /// other way to leave one out and keep the others' places).
    pub fn poses(&mut self, m: &PoseArray) -> Objects {
        let labels = &self.cfg.objects.labels;
        let extra = m.poses.len().saturating_sub(labels.len());
        self.stats.poses_unlabelled += extra as u64;
        Objects {
            header: m.header.clone(),
            objects: m
                .poses
                .iter()
                .zip(labels)
                .enumerate()
                .filter(|(_, (p, _))| !p.position.x.is_nan())
                .map(|(i, (p, label))| Object {
                    label: label.clone(),
                    instance_id: i as i32,
                    center: scaled(p.position, self.scale),
                    corners: Vec::new(),
                    confidence: 1.0,
                })
                .collect(),
        }
    }
}

/// Layout units per metre: 1000 for a layout in millimetres.
fn units_per_metre(layout: &Layout) -> f64 {
    if layout.unit == "mm" {
        1000.0
    } else {
        1.0
    }
}

fn scaled(p: Point, s: f64) -> Point {
    Point {
        x: p.x * s,
        y: p.y * s,
        z: p.z * s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::std_msgs::{Pose, Transform, TransformStamped, Vector3};

    fn bimacs() -> Layout {
        Layout::bimacs()
    }

    fn p(x: f64) -> Point {
        Point { x, y: 0.0, z: 1.0 }
    }

    /// `p(x)` metres in Bimacs' millimetres.
    fn mm(x: f64) -> Point {
        Point {
            x: x * 1000.0,
            y: 0.0,
            z: 1000.0,
        }
    }

    #[test]
    fn shipped_maps_resolve_for_their_layouts_and_name_what_is_wrong() {
        for (name, layout, tracked) in [
            ("openpose_body25", Layout::bimacs(), 12),
            ("azure_kinect", Layout::bimacs(), 12),
            ("mediapipe_hands", Layout::h2o(), 42),
        ] {
            let m = JointMap::load(name, &layout).unwrap();
            assert_eq!(m.name(), name);
            let n = m.sources.iter().filter(|s| !s.is_empty()).count();
            assert_eq!(n, tracked, "{name}");
        }
        let e = JointMap::load("azure_kinect", &Layout::h2o()).unwrap_err();
        assert!(e.to_string().contains("no mapping for layout `h2o`"), "{e}");
        let e = JointMap::load("kinect_v9", &bimacs()).unwrap_err();
        assert!(e.to_string().contains("neither a shipped map"), "{e}");
        let e = JointMap::parse(
            "name: x\njoints: [a]\nlayouts: {bimacs: {Nose: b}}",
            "x",
            &bimacs(),
        )
        .unwrap_err();
        assert!(
            e.to_string()
                .contains("`b`, which is not in its joints list"),
            "{e}"
        );
        let e =
            JointMap::parse("name: x\nlayouts: {bimacs: {Knee: b}}", "x", &bimacs()).unwrap_err();
        assert!(e.to_string().contains("`Knee` is not a joint"), "{e}");
    }

    #[test]
    fn averaged_joints_need_all_their_parts() {
        let m = JointMap::load("azure_kinect", &bimacs()).unwrap();
        let mut joints = vec![None; m.tracker_joints().len()];
        let hl = m.tracker_index("HIP_LEFT").unwrap();
        let hr = m.tracker_index("HIP_RIGHT").unwrap();
        joints[hl] = Some((p(1.0), 0.9));
        let b = Body { id: 0, joints };
        let mid = 5; // MidHip
        assert_eq!(m.to_skeleton(Header::default(), &b).confidence[mid], 0.0);
        let mut b = b;
        b.joints[hr] = Some((p(3.0), 0.5));
        let s = m.to_skeleton(Header::default(), &b);
        assert_eq!(s.confidence[mid], 0.5);
        assert_eq!(s.positions[mid], p(2.0));
        assert_eq!(s.positions[7], p(1.0)); // LHip
        assert_eq!(s.confidence[0], 0.0); // Nose: not reported
    }

    #[test]
    fn frame_patterns_find_joint_and_body() {
        let map = JointMap::parse(
            "name: t\njoints: [left_hand, hand, head]\nlayouts: {bimacs: {Nose: head, RWrist: hand, Neck: left_hand}}",
            "t",
            &bimacs(),
        )
        .unwrap();
        let pat = FramePattern::parse("{joint}_{body}").unwrap();
        assert_eq!(pat.matches("head_1", &map), Some((2, 1)));
        assert_eq!(pat.matches("left_hand_12", &map), Some((0, 12)));
        assert_eq!(pat.matches("hand_3", &map), Some((1, 3)));
        assert_eq!(pat.matches("base_link", &map), None);
        assert_eq!(pat.matches("head_", &map), None);
        let pat = FramePattern::parse("body{body}/{joint}").unwrap();
        assert_eq!(pat.matches("body7/head", &map), Some((2, 7)));
        let pat = FramePattern::parse("tracker/{joint}").unwrap();
        assert_eq!(pat.matches("tracker/hand", &map), Some((1, 0)));
        for bad in ["{body}", "{joint}{body}", "{joint}_{joint}", ""] {
            assert!(FramePattern::parse(bad).is_err(), "{bad}");
        }
    }

    fn tf(stamp_ms: i64, items: &[(&str, &str, f64)]) -> TFMessage {
        TFMessage {
            transforms: items
                .iter()
                .map(|(parent, child, x)| TransformStamped {
                    header: Header {
                        stamp: Time::from_nanos(stamp_ms * 1_000_000),
                        frame_id: parent.to_string(),
                    },
                    child_frame_id: child.to_string(),
                    transform: Transform {
                        translation: Vector3 {
                            x: *x,
                            y: 0.0,
                            z: 1.0,
                        },
                        ..Default::default()
                    },
                })
                .collect(),
        }
    }

    fn tf_sources(body: BodyRule) -> Sources {
        let cfg = SourcesConfig {
            skeleton: SkeletonSourceConfig {
                format: SkeletonFormat::Tf,
                joint_map: "openpose_body25".into(),
                tf_parent_frame: "camera".into(),
                body,
                body_id: 2,
                ..Default::default()
            },
            ..Default::default()
        };
        Sources::new(&cfg, &bimacs()).unwrap()
    }

    #[test]
    fn tf_frames_are_gathered_by_stamp_and_other_frames_ignored() {
        let mut s = tf_sources(BodyRule::Nearest);
        let now = Instant::now();
        let joints = crate::layout::BIMACS_JOINTS;
        // Frame 0 in two messages, plus frames of the robot that are not joints.
        let first: Vec<(&str, String, f64)> = joints[..6]
            .iter()
            .map(|j| ("camera", format!("{j}_1"), 0.5))
            .collect();
        let m = tf(
            0,
            &first
                .iter()
                .map(|(a, b, c)| (*a, b.as_str(), *c))
                .chain([("base_link", "camera", 0.0), ("camera", "gripper", 0.0)])
                .collect::<Vec<_>>(),
        );
        assert!(s.tf(&m, now).is_empty());
        let rest: Vec<String> = joints[6..].iter().map(|j| format!("{j}_1")).collect();
        let m = tf(
            0,
            &rest
                .iter()
                .map(|c| ("camera", c.as_str(), 0.5))
                .collect::<Vec<_>>(),
        );
        assert!(s.tf(&m, now).is_empty(), "another body may follow");
        assert_eq!(s.stats().tf_transforms_ignored, 2);
        // Frame 1 misses a joint: its stamp completes frame 0, the next one frame 1, with
        // that joint missing.
        let part: Vec<String> = joints[1..].iter().map(|j| format!("{j}_1")).collect();
        let m = tf(
            33,
            &part
                .iter()
                .map(|c| ("camera", c.as_str(), 0.5))
                .collect::<Vec<_>>(),
        );
        let out = s.tf(&m, now);
        assert_eq!(out.len(), 1);
        assert!(out[0].confidence.iter().all(|&c| c == 1.0));
        assert_eq!(out[0].header.frame_id, "camera");
        assert_eq!(out[0].positions[0].x, 500.0, "metres to millimetres");
        let out = s.tf(&tf(66, &[("camera", "Nose_1", 0.5)]), now);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].header.stamp, Time::from_nanos(33_000_000));
        assert_eq!(out[0].confidence[0], 0.0);
        // A transform of a frame already made is late.
        assert!(s.tf(&tf(33, &[("camera", "Neck_1", 0.5)]), now).is_empty());
        assert_eq!(s.stats().tf_transforms_late, 1);
        // The stream's last frame is made once its transforms stop.
        let later = now + Duration::from_millis(200);
        let out = s.flush_tf(later);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].header.stamp, Time::from_nanos(66_000_000));
        assert_eq!(s.stats().skeletons_made, 3);
    }

    fn marker(id: i32, x: f64) -> Marker {
        Marker {
            header: Header {
                stamp: Time::from_nanos(5),
                frame_id: "depth_camera_link".into(),
            },
            id,
            action: Marker::ADD,
            pose: Pose {
                position: p(x),
                ..Default::default()
            },
            ..Default::default()
        }
    }

    fn kinect(body: BodyRule) -> Sources {
        let cfg = SourcesConfig {
            skeleton: SkeletonSourceConfig {
                format: SkeletonFormat::Markers,
                joint_map: "azure_kinect".into(),
                body,
                body_id: 2,
                ..Default::default()
            },
            ..Default::default()
        };
        Sources::new(&cfg, &bimacs()).unwrap()
    }

    /// Two people: body 1 at x = 3 m with low confidence joints missing, body 2 at 1 m.
    fn two_bodies() -> MarkerArray {
        let mut markers = Vec::new();
        for j in 0..32 {
            markers.push(marker(100 + j, 3.0));
            if j % 2 == 0 {
                markers.push(marker(200 + j, 1.0));
            }
        }
        markers.push(Marker {
            action: 3,
            ..marker(0, 0.0)
        });
        MarkerArray { markers }
    }

    #[test]
    fn marker_bodies_are_chosen_by_the_rule_and_switches_counted() {
        let mut s = kinect(BodyRule::Nearest);
        let sk = s.markers(&two_bodies()).unwrap();
        assert_eq!(s.stats().body_followed, 2);
        assert_eq!(s.stats().bodies_in_view, 2);
        // RShoulder is SHOULDER_RIGHT (index 12, which body 2 has); Nose is NOSE (27, which
        // it lacks).
        assert_eq!((sk.positions[2], sk.confidence[2]), (mm(1.0), 1.0));
        assert_eq!(sk.confidence[0], 0.0);
        // The deletion and the joints the layout does not read are ignored.
        let unread = 32 - 11
            + (0..32)
                .step_by(2)
                .filter(|&j| ![12, 14, 18, 22, 28, 30].contains(&j))
                .count();
        assert_eq!(s.stats().markers_ignored as usize, 1 + unread);

        let mut s = kinect(BodyRule::MostConfident);
        s.markers(&two_bodies()).unwrap();
        assert_eq!(s.stats().body_followed, 1, "body 1 has every joint");
        // Body 1 leaves: the rule follows body 2 and counts a switch.
        let only2 = MarkerArray {
            markers: two_bodies()
                .markers
                .into_iter()
                .filter(|m| m.id >= 200)
                .collect(),
        };
        s.markers(&only2).unwrap();
        assert_eq!((s.stats().body_followed, s.stats().body_switches), (2, 1));

        let mut s = kinect(BodyRule::Fixed);
        s.markers(&two_bodies()).unwrap();
        assert_eq!(s.stats().body_followed, 2);
        let only1 = MarkerArray {
            markers: two_bodies()
                .markers
                .into_iter()
                .filter(|m| m.id < 200)
                .collect(),
        };
        assert!(s.markers(&only1).is_none());
        assert_eq!(s.stats().frames_without_body, 1);
    }

    #[test]
    fn owas_skeletons_in_tracker_names_are_renamed() {
        let cfg = SourcesConfig {
            skeleton: SkeletonSourceConfig {
                joint_map: "azure_kinect".into(),
                ..Default::default()
            },
            ..Default::default()
        };
        let mut s = Sources::new(&cfg, &bimacs()).unwrap();
        let m = Skeleton {
            header: Header::default(),
            joint_names: vec!["NECK".into(), "NOSE".into(), "TAIL".into()],
            positions: vec![p(1.0), p(2.0), p(3.0)],
            confidence: vec![0.7, 0.8, 1.0],
        };
        let out = s.skeleton(m);
        assert!(out.joint_names.is_empty());
        assert_eq!(out.positions.len(), 12);
        assert_eq!((out.positions[0], out.confidence[0]), (p(2.0), 0.8));
        assert_eq!((out.positions[1], out.confidence[1]), (p(1.0), 0.7));
        assert_eq!(out.confidence[2], 0.0);
        assert_eq!(s.stats().joint_names_unknown, 1);
        // Without a map the message is the stream's to check.
        let mut plain = Sources::new(&SourcesConfig::default(), &bimacs()).unwrap();
        let m = Skeleton {
            joint_names: vec!["x".into()],
            ..Default::default()
        };
        assert_eq!(plain.skeleton(m.clone()), m);
    }

    #[test]
    fn pose_arrays_become_labelled_objects_and_bad_configs_are_named() {
        let cfg = SourcesConfig {
            objects: ObjectsSourceConfig {
                format: ObjectsFormat::PoseArray,
                labels: vec!["cup".into(), "bowl".into()],
            },
            ..Default::default()
        };
        let mut s = Sources::new(&cfg, &bimacs()).unwrap();
        let pose = |x| Pose {
            position: p(x),
            ..Default::default()
        };
        let o = s.poses(&PoseArray {
            header: Header::default(),
            poses: vec![pose(1.0), pose(2.0), pose(3.0)],
        });
        assert_eq!(o.objects.len(), 2);
        // Metres to Bimacs' millimetres; a NaN pose is an object not seen.
        let unseen = s.poses(&PoseArray {
            header: Header::default(),
            poses: vec![pose(f64::NAN), pose(2.0)],
        });
        assert_eq!(unseen.objects.len(), 1);
        assert_eq!(unseen.objects[0].label, "bowl");
        assert_eq!(
            (o.objects[1].label.as_str(), o.objects[1].center),
            ("bowl", mm(2.0))
        );
        assert_eq!(s.stats().poses_unlabelled, 1);

        let e = Sources::new(&cfg, &Layout::h2o()).unwrap_err();
        assert!(e.to_string().contains("box corners"), "{e}");
        let mut bad = cfg.clone();
        bad.objects.labels = vec!["teapot".into()];
        let e = Sources::new(&bad, &bimacs()).unwrap_err();
        assert!(
            e.to_string().contains("`teapot` is not an object class"),
            "{e}"
        );
        bad.objects.labels.clear();
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("needs sources.objects.labels"));
        let mut bad = SourcesConfig::default();
        bad.skeleton.format = SkeletonFormat::Markers;
        bad.skeleton.marker_id_stride = 10;
        bad.skeleton.joint_map = "azure_kinect".into();
        let e = Sources::new(&bad, &bimacs()).unwrap_err();
        assert!(e.to_string().contains("marker_id_stride 10"), "{e}");
    }
}
