//! The node's log messages on `/rosout`, where `ros2 topic echo /rosout`, rqt_console and
//! Foxglove read them.
//!
//! The running node installs its logging handle here; the binary's tracing layer hands each
//! owas event at info level or above to [`publish`]. With no node running, nothing is sent.

use std::sync::Mutex;

use ros2_client::log::LogLevel;
use ros2_client::rosout::{NodeLoggingHandle, RosoutRaw};

static SINK: Mutex<Option<NodeLoggingHandle>> = Mutex::new(None);

/// While alive, owas's log events go to this node's `/rosout`.
pub struct Installed(());

impl Installed {
    /// Routes owas's log events to the node of `handle` until the value is dropped.
    pub fn new(handle: NodeLoggingHandle) -> Self {
        if let Ok(mut s) = SINK.lock() {
            *s = Some(handle);
        }
        Installed(())
    }
}

impl Drop for Installed {
    fn drop(&mut self) {
        if let Ok(mut s) = SINK.lock() {
            *s = None;
        }
    }
}

/// Publishes one log event on `/rosout`, if a node is running. `level` is tracing's.
pub fn publish(level: tracing::Level, msg: &str, file: &str, function: &str, line: u32) {
    // try_lock: an event logged while publishing (by rustdds, on this thread) is not sent.
    let Ok(sink) = SINK.try_lock() else { return };
    let Some(handle) = sink.as_ref() else { return };
    let level = match level {
        tracing::Level::ERROR => LogLevel::Error,
        tracing::Level::WARN => LogLevel::Warn,
        tracing::Level::INFO => LogLevel::Info,
        _ => LogLevel::Debug,
    };
    let name = handle.base_name().to_string();
    let stamp =
        ros2_client::builtin_interfaces::Time::from_nanos(crate::ros::core::wall_time().to_nanos());
    handle.rosout_raw(stamp, level, &name, msg, file, function, line);
}
