//! The one path from messages to decisions, shared by the node, the replay and the trainer.
//!
//! - [`sync`]: approximate time sync of `Skeleton` and `Objects` messages into graph frames,
//!   with every rejected input counted ([`FrameAssembler`], [`assemble_take`]).

pub mod sync;

pub use sync::{assemble_take, AssembledTake, Frame, FrameAssembler, RejectCounts, SyncConfig};
