//! The default topic names of the node's inputs and outputs, which are also the topics of
//! owas bags (a bag replays on the node's own topics).

/// Topic of `owas_msgs/Skeleton` input frames.
pub const SKELETON_TOPIC: &str = "/owas/skeleton";
/// Topic of `owas_msgs/Objects` input frames.
pub const OBJECTS_TOPIC: &str = "/owas/objects";
/// Topic of `owas_msgs/FrameLabel` ground truth.
pub const LABELS_TOPIC: &str = "/owas/labels";
/// Topic of `owas_msgs/ActionSegmentation` per-frame decisions.
pub const ACTIONS_TOPIC: &str = "/owas/actions";
/// Topic of `owas_msgs/ActionSegment` closed segments.
pub const SEGMENTS_TOPIC: &str = "/owas/segments";
/// Topic of `visualization_msgs/MarkerArray` markers of the newest decision.
pub const MARKERS_TOPIC: &str = "/owas/markers";
