//! The one path from messages to decisions, shared by the node, the replay and the trainer.
//!
//! - [`sync`]: approximate time sync of `Skeleton` and `Objects` messages into graph frames,
//!   with every rejected input counted ([`FrameAssembler`], [`assemble_take`]).
//! - [`pipeline`]: the ring-buffer window, inference every `hop` frames through a
//!   [`WindowModel`], and one open-world decision per frame ([`Pipeline`]).
//! - [`segments`]: closed action segments from the decided frames ([`SegmentBuilder`]).

pub mod pipeline;
pub mod segments;
pub mod sync;

pub use pipeline::{
    actions_message, DecidedFrame, Pipeline, PipelineConfig, PipelineStats, WindowModel,
    WindowOutput,
};
pub use segments::{segments_of, SegmentBuilder};
pub use sync::{
    assemble_take, take_inputs, AssembledTake, Frame, FrameAssembler, RejectCounts, StreamInput,
    SyncConfig,
};
