//! Rust mirrors of the `owas_msgs` ROS 2 interfaces (see `msg/msg/*.msg`) and of the standard
//! messages they use. Field order follows the `.msg` files exactly: CDR is positional.

use serde::{Deserialize, Serialize};

/// `builtin_interfaces/Time`.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize,
)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// Time from nanoseconds since the epoch of the clock.
    pub fn from_nanos(ns: i64) -> Self {
        let sec = ns.div_euclid(1_000_000_000);
        let nanosec = ns.rem_euclid(1_000_000_000);
        Time {
            sec: sec as i32,
            nanosec: nanosec as u32,
        }
    }
    /// Nanoseconds since the epoch of the clock.
    pub fn to_nanos(self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }
    /// Seconds as a float, for logs and reports.
    pub fn as_secs_f64(self) -> f64 {
        self.sec as f64 + self.nanosec as f64 * 1e-9
    }
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `geometry_msgs/Point`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `owas_msgs/Skeleton`: the tracked body or hand joints of one frame.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Skeleton {
    pub header: Header,
    /// Joint names in layout order (may be empty when the publisher uses layout order).
    pub joint_names: Vec<String>,
    pub positions: Vec<Point>,
    /// Per-joint confidence in [0, 1]; 0 marks a joint that was not found.
    pub confidence: Vec<f32>,
}

/// `owas_msgs/Object`: one detected object.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Object {
    /// Class label as named in the layout (e.g. `knife`, `milk`).
    pub label: String,
    pub instance_id: i32,
    pub center: Point,
    /// Either empty or the 8 box corners, corner k at bits ((k>>2)&1, (k>>1)&1, k&1).
    pub corners: Vec<Point>,
    pub confidence: f32,
}

/// `owas_msgs/Objects`: all objects seen in one frame.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Objects {
    pub header: Header,
    pub objects: Vec<Object>,
}

/// `owas_msgs/FrameAction`: the decision for one frame.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FrameAction {
    pub stamp: Time,
    /// Known class id; for a novel frame, the number of known classes + `pseudo_class`, or −1
    /// while it belongs to no pseudo-class yet (`cluster.m: auto`).
    pub label_id: i32,
    pub label_name: String,
    pub novel: bool,
    /// Higher means more likely novel, under the model's novelty score.
    pub novelty_score: f32,
    /// Max softmax probability over the known classes.
    pub known_confidence: f32,
    /// Pseudo-class id for a novel frame in a pseudo-class, −1 otherwise.
    pub pseudo_class: i32,
}

/// `owas_msgs/ActionSegmentation`: the type of `/owas/actions`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ActionSegmentation {
    pub header: Header,
    pub frames: Vec<FrameAction>,
}

/// `owas_msgs/FrameLabel`: ground truth for one frame in a bag.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FrameLabel {
    pub stamp: Time,
    /// Class id, −1 = unlabelled.
    pub label_id: i32,
    pub label_name: String,
}

/// `owas_msgs/ActionSegment`: a closed segment, published on `/owas/segments`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ActionSegment {
    pub header: Header,
    pub start: Time,
    pub end: Time,
    pub label_id: i32,
    pub label_name: String,
    pub novel: bool,
    pub pseudo_class: i32,
    pub num_frames: u32,
    pub mean_novelty_score: f32,
}

pub mod cdr;
pub mod std_msgs;

/// A message type that can travel over ROS 2 and into ROS 2 bags.
///
/// `TYPE_NAME` is the ROS name (`owas_msgs/msg/Skeleton`); [`RosMessage::schema_text`] is the
/// `ros2msg` schema stored in MCAP bags: the type's own definition followed by every type it
/// depends on, each after a line of 80 `=` and `MSG: pkg/msg/Type` (the rosbag2 convention).
pub trait RosMessage: Serialize + serde::de::DeserializeOwned {
    /// Full ROS type name, `pkg/msg/Type`.
    const TYPE_NAME: &'static str;
    /// The `ros2msg` schema text including dependencies.
    fn schema_text() -> String {
        schema_text(Self::TYPE_NAME).unwrap_or_default()
    }
}

macro_rules! ros_message {
    ($($t:ty => $name:literal),* $(,)?) => {
        $(impl RosMessage for $t { const TYPE_NAME: &'static str = $name; })*
    };
}

ros_message! {
    Time => "builtin_interfaces/msg/Time",
    Header => "std_msgs/msg/Header",
    Point => "geometry_msgs/msg/Point",
    Skeleton => "owas_msgs/msg/Skeleton",
    Object => "owas_msgs/msg/Object",
    Objects => "owas_msgs/msg/Objects",
    FrameAction => "owas_msgs/msg/FrameAction",
    ActionSegmentation => "owas_msgs/msg/ActionSegmentation",
    FrameLabel => "owas_msgs/msg/FrameLabel",
    ActionSegment => "owas_msgs/msg/ActionSegment",
}

/// The `.msg` definitions of the standard types the project's messages use, as shipped with ROS 2
/// Jazzy (comments dropped; parsers ignore them).
const TIME_MSG: &str = "int32 sec\nuint32 nanosec\n";
const HEADER_MSG: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
const POINT_MSG: &str = "float64 x\nfloat64 y\nfloat64 z\n";

/// The `.msg` text of one type (`pkg/msg/Type`), without dependencies; `None` if unknown.
///
/// The project's own definitions are compiled in from `msg/msg/*.msg`, so the schemas in bags
/// are always the ones the ROS package is built from.
pub fn definition(type_name: &str) -> Option<&'static str> {
    Some(match type_name {
        "builtin_interfaces/msg/Time" => TIME_MSG,
        "std_msgs/msg/Header" => HEADER_MSG,
        "geometry_msgs/msg/Point" => POINT_MSG,
        "owas_msgs/msg/Skeleton" => include_str!("../msg/msg/Skeleton.msg"),
        "owas_msgs/msg/Object" => include_str!("../msg/msg/Object.msg"),
        "owas_msgs/msg/Objects" => include_str!("../msg/msg/Objects.msg"),
        "owas_msgs/msg/FrameAction" => include_str!("../msg/msg/FrameAction.msg"),
        "owas_msgs/msg/ActionSegmentation" => include_str!("../msg/msg/ActionSegmentation.msg"),
        "owas_msgs/msg/FrameLabel" => include_str!("../msg/msg/FrameLabel.msg"),
        "owas_msgs/msg/ActionSegment" => include_str!("../msg/msg/ActionSegment.msg"),
        _ => return None,
    })
}

const PRIMITIVES: &[&str] = &[
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
    "uint32", "int64", "uint64", "string", "wstring",
];

/// The non-primitive field types of a `.msg` text, as full `pkg/msg/Type` names, in order of
/// first use. `package` resolves bare names (same-package types).
pub fn field_types(package: &str, text: &str) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for line in text.lines() {
        let line = line.split('#').next().unwrap_or("").trim();
        let Some(ty) = line.split_whitespace().next() else {
            continue;
        };
        // Strip array and bound suffixes: `Point[]`, `int32[3]`, `string<=10`, `Object[<=5]`.
        let base = ty.split(['[', '<']).next().unwrap_or(ty);
        if base.is_empty() || PRIMITIVES.contains(&base) {
            continue;
        }
        let full = match base.split_once('/') {
            Some((pkg, name)) => match name.split_once('/') {
                Some(_) => base.to_string(),
                None => format!("{pkg}/msg/{name}"),
            },
            None if base == "Header" => "std_msgs/msg/Header".to_string(),
            None => format!("{package}/msg/{base}"),
        };
        if !out.contains(&full) {
            out.push(full);
        }
    }
    out
}

/// The full `ros2msg` schema of `type_name` (rosbag2 convention); `None` if the type or one of
/// its dependencies is unknown.
pub fn schema_text(type_name: &str) -> Option<String> {
    schema_text_with(type_name, definition)
}

/// [`schema_text`] over another table of definitions (the ROS side adds the standard
/// visualization and diagnostic messages): the type's own text, then each dependency once,
/// depth-first in order of first appearance, after a line of 80 `=` and `MSG: pkg/msg/Type`.
pub fn schema_text_with(
    type_name: &str,
    definition: impl Fn(&str) -> Option<&'static str>,
) -> Option<String> {
    let root = definition(type_name)?;
    // Depth-first, each dependency once, in order of first appearance.
    let mut deps: Vec<String> = Vec::new();
    let mut stack: Vec<String> = vec![type_name.to_string()];
    let mut seen: Vec<String> = vec![type_name.to_string()];
    while let Some(t) = stack.pop() {
        let pkg = t.split('/').next().unwrap_or("");
        let text = definition(&t)?;
        if t != type_name {
            deps.push(t.clone());
        }
        for dep in field_types(pkg, text).into_iter().rev() {
            if !seen.contains(&dep) {
                seen.push(dep.clone());
                stack.push(dep);
            }
        }
    }
    let mut out = root.trim_end().to_string();
    out.push('\n');
    for dep in deps {
        out.push_str(&"=".repeat(80));
        out.push_str("\nMSG: ");
        out.push_str(&dep);
        out.push('\n');
        out.push_str(definition(&dep)?.trim_end());
        out.push('\n');
    }
    Some(out)
}
