//! Terminal progress bars for the library's progress reports.

use std::sync::{Arc, Mutex, MutexGuard};

use indicatif::{ProgressBar, ProgressStyle};

use owas::progress::Progress;

/// Draws each task as a bar on stderr; indicatif draws nothing when stderr is not a terminal,
/// so logs and pipes stay clean.
#[derive(Debug, Default)]
pub struct Bars {
    bar: Mutex<Option<ProgressBar>>,
}

impl Bars {
    /// Bars as the progress report of a library call's options.
    pub fn shared() -> Option<Arc<dyn Progress>> {
        Some(Arc::new(Self::default()))
    }

    fn lock(&self) -> MutexGuard<'_, Option<ProgressBar>> {
        // A panic while drawing leaves nothing half-updated that matters.
        self.bar.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl Progress for Bars {
    fn start(&self, len: u64, unit: &str, label: &str) {
        let bar = ProgressBar::new(len);
        // Braces in the unit would read as template keys.
        let unit = unit.replace('{', "{{").replace('}', "}}");
        let template = format!(
            "{{prefix}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{elapsed_precise}} eta {{eta}} {{msg}}"
        );
        let style = ProgressStyle::with_template(&template)
            .map(|s| s.progress_chars("=> "))
            .unwrap_or_else(|_| ProgressStyle::default_bar());
        bar.set_style(style);
        bar.set_prefix(label.to_string());
        if let Some(old) = self.lock().replace(bar) {
            old.finish_and_clear();
        }
    }

    fn inc(&self, n: u64) {
        if let Some(b) = &*self.lock() {
            b.inc(n);
        }
    }

    fn message(&self, msg: &str) {
        if let Some(b) = &*self.lock() {
            b.set_message(msg.to_string());
        }
    }

    fn finish(&self) {
        if let Some(b) = self.lock().take() {
            b.finish_and_clear();
        }
    }
}
