//! Figures as data: what a plot shows, not how it is drawn. The library decides the content
//! of its figures (the evaluation report's confusion matrix, score histograms, t-SNE and
//! timelines); the `owas` binary renders them as PNGs.

use std::path::PathBuf;

/// A colour by role, so that the renderer owns the palette.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Swatch {
    /// The colour of layout class `i`.
    Class(usize),
    /// A grey of this level (0 black, 255 white).
    Grey(u8),
}

/// One group of a scatter plot.
#[derive(Debug, Clone, PartialEq)]
pub struct ScatterGroup {
    /// Legend entry.
    pub name: String,
    /// Fill colour.
    pub colour: Swatch,
    /// Drawn as a larger marker on top (e.g. novel classes) instead of a dot.
    pub highlight: bool,
    /// Point coordinates.
    pub points: Vec<(f64, f64)>,
}

/// One lane of a timeline: runs of one label (`None` = unlabelled, drawn blank), so that a
/// lane's size is its number of segments, not of frames.
#[derive(Debug, Clone, PartialEq)]
pub struct Lane {
    /// Lane title (left of the lane).
    pub name: String,
    /// `(label, frames)` runs in order.
    pub runs: Vec<(Option<usize>, usize)>,
}

/// Appends one item to run-length `runs`: extends the last run when it holds the same value.
pub fn push_run<T: PartialEq>(runs: &mut Vec<(T, usize)>, value: T) {
    match runs.last_mut() {
        Some((v, n)) if *v == value => *n += 1,
        _ => runs.push((value, 1)),
    }
}

impl Lane {
    /// A lane of no frame yet.
    pub fn new(name: impl Into<String>) -> Self {
        Lane {
            name: name.into(),
            runs: Vec::new(),
        }
    }

    /// Appends one frame's label.
    pub fn push(&mut self, label: Option<usize>) {
        push_run(&mut self.runs, label);
    }

    /// Frames in the lane.
    pub fn len(&self) -> usize {
        self.runs.iter().map(|r| r.1).sum()
    }

    /// Whether the lane has no frame.
    pub fn is_empty(&self) -> bool {
        self.runs.is_empty()
    }
}

/// What one figure shows.
#[derive(Debug, Clone, PartialEq)]
pub enum Plot {
    /// Frame counts, one row per truth class and one column per prediction.
    Confusion {
        /// Title.
        title: String,
        /// Row names.
        rows: Vec<String>,
        /// Column names.
        cols: Vec<String>,
        /// `counts[row][col]`.
        counts: Vec<Vec<u64>>,
    },
    /// Overlaid normalised histograms of groups of values on shared bins.
    Histograms {
        /// Title.
        title: String,
        /// Axis label of the values.
        x_label: String,
        /// Named groups of values.
        groups: Vec<(String, Vec<f32>)>,
        /// A named vertical marker (e.g. the novelty threshold).
        marker: Option<(String, f64)>,
        /// Number of bins.
        bins: usize,
    },
    /// A 2-D scatter of labelled groups.
    Scatter {
        /// Title.
        title: String,
        /// The groups, drawn in order (highlighted ones last).
        groups: Vec<ScatterGroup>,
    },
    /// Label timelines (e.g. truth above prediction) as coloured runs.
    Timeline {
        /// Title.
        title: String,
        /// The lanes, top to bottom.
        lanes: Vec<Lane>,
        /// `names[i]` is label `i`'s legend entry.
        names: Vec<String>,
        /// `colours[i]` is label `i`'s colour.
        colours: Vec<Swatch>,
    },
}

/// A figure and the file it belongs in.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    /// The PNG's path, relative to the folder of the report that lists it.
    pub path: PathBuf,
    /// Its content.
    pub plot: Plot,
}
