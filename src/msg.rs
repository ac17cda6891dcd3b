//! Rust mirrors of the `owas_msgs` ROS 2 interfaces (see `msg/msg/*.msg`) and of the standard
//! messages they use. Field order follows the `.msg` files exactly: CDR is positional.

use serde::{Deserialize, Serialize};

/// `builtin_interfaces/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// Time from nanoseconds since the epoch of the clock.
    pub fn from_nanos(ns: i64) -> Self {
        let sec = ns.div_euclid(1_000_000_000);
        let nanosec = ns.rem_euclid(1_000_000_000);
        Time { sec: sec as i32, nanosec: nanosec as u32 }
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
    /// Known class id, or the pseudo-class id (>= number of known classes) for novel frames.
    pub label_id: i32,
    pub label_name: String,
    pub novel: bool,
    /// Higher means more likely novel (1 − max softmax probability by default).
    pub novelty_score: f32,
    /// Max softmax probability over the known classes.
    pub known_confidence: f32,
    /// Pseudo-class id for novel frames, −1 otherwise.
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
