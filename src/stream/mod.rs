//! The one path from messages to decisions, shared by the node, the replay and the trainer.
//!
//! - [`sync`]: approximate time sync of `Skeleton` and `Objects` messages into graph frames,
//!   with every rejected input counted ([`FrameAssembler`], [`assemble_take`]).
//! - [`pipeline`]: the ring-buffer window, inference every `hop` frames through a
//!   [`WindowModel`], and one open-world decision per frame ([`Pipeline`]).
//! - [`segments`]: closed action segments from the decided frames ([`SegmentBuilder`]).
//! - [`labels`]: ground truth for frames ([`LabelTable`]).
//! - [`order`]: the log-time order of the inputs ([`LogOrder`], [`take_arrivals`]).
//! - [`session`]: the one online path from input messages to output messages ([`Session`]),
//!   driven by the node, the replay and the evaluation.

pub mod labels;
pub mod order;
pub mod pipeline;
pub mod segments;
pub mod session;
pub mod sync;

pub use labels::LabelTable;
pub use order::{take_arrivals, LogOrder, TakeMessage};
pub use session::{
    decided_frames, run_stream, take_session_inputs, Event, Input, MarkersConfig, Session,
    SessionConfig, SessionStats, StreamEnd,
};

pub use pipeline::{
    actions_message, pad_front, DecidedFrame, Fusion, Pipeline, PipelineConfig, PipelineStats,
    SmoothingConfig, StartPolicy, WindowModel, WindowOutput, OFFLINE_WINDOW,
};
pub use segments::{segments_of, SegmentBuilder};
pub use sync::{
    assemble_take, take_inputs, AssembledTake, Frame, FrameAssembler, RejectCounts, StreamInput,
    SyncConfig,
};
