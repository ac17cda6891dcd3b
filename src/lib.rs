//! owas: open-world action segmentation (EPGCN) for robots.
//!
//! A skeleton + object graph stream goes in; per-frame action labels, novelty scores and
//! stable pseudo-class ids for novel actions come out. The ROS 2 node, the offline replay and
//! the trainer all drive the same [`stream`] and [`model`] code.

pub mod bag;
pub mod calibrate;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod error;
pub mod figure;
pub mod fsutil;
pub mod layout;
pub mod loss;
pub mod metrics;
pub mod model;
pub mod msg;
pub mod novelty;
pub mod openworld;
pub mod progress;
pub mod replay;
pub mod report;
pub mod ros;
pub mod runtime;
pub mod stream;
pub mod take;
pub mod topics;
pub mod train;

pub use error::{Error, Result};
pub use layout::Layout;
