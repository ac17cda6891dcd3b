//! Data sources: the synthetic benchmark and the importers for the real datasets.
//!
//! Both produce [`Take`]s — one recording as the ROS messages a robot would see — which the
//! `bag` module writes to MCAP. Training, replay and the node all read those messages back
//! through `stream`, so there is exactly one path from messages to model input.

pub mod baseline;
pub mod import;
pub mod separation;
pub mod synth;

pub use crate::take::{Split, Take};
