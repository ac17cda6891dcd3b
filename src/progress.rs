//! Progress reports of long library calls (a replay, a training epoch), so that a front end
//! can show them without the library knowing how: the `owas` binary draws terminal bars.
//!
//! A caller passes an `Arc<dyn Progress>` in the call's options; without one, nothing is
//! reported. One task runs at a time: [`Progress::start`] begins it, [`Progress::finish`]
//! ends it, and the next `start` begins another.

use std::fmt::Debug;

/// Receives the progress of one task at a time. Every method does nothing by default.
pub trait Progress: Debug + Send + Sync {
    /// A task of `len` steps counted in `unit` (`bags`, `batches`) begins; `label` names it
    /// (`epoch 3/10`).
    fn start(&self, len: u64, unit: &str, label: &str) {
        let _ = (len, unit, label);
    }

    /// `n` more steps are done.
    fn inc(&self, n: u64) {
        let _ = n;
    }

    /// The task's latest state in a few words (`loss 0.412 acc 81.0%`).
    fn message(&self, msg: &str) {
        let _ = msg;
    }

    /// The task ended.
    fn finish(&self) {}
}

/// Reports nothing.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProgress;

impl Progress for NoProgress {}

/// The progress to report to: `p`, or [`NoProgress`].
pub fn or_quiet(p: &Option<std::sync::Arc<dyn Progress>>) -> &dyn Progress {
    match p {
        Some(p) => p.as_ref(),
        None => &NoProgress,
    }
}
