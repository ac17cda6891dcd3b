//! The library's error type.

use std::path::PathBuf;

/// Everything that can go wrong inside the library. The CLI wraps these with `anyhow`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("unknown layout `{0}` (known: bimacs, h2o)")]
    UnknownLayout(String),
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("I/O error on {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is not an owas model: {reason}")]
    NotAModel { path: PathBuf, reason: String },
    #[error("model {path} was trained for layout `{model}`, but `{wanted}` was requested")]
    LayoutMismatch {
        path: PathBuf,
        model: String,
        wanted: String,
    },
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("invalid input: {0}")]
    Input(String),
    #[error("{0}")]
    Other(String),
    #[error("bad dataset file {path}: {reason}")]
    Dataset { path: PathBuf, reason: String },
    #[error("CDR error: {0}")]
    Cdr(String),
    #[error("bag {path}: {what}")]
    Bag { path: PathBuf, what: String },
    #[error("bag {path} is damaged at byte offset {offset} ({record}): {reason}")]
    BagDamaged {
        path: PathBuf,
        offset: u64,
        record: String,
        reason: String,
    },
    #[error("ROS 2: {0}")]
    Ros(String),
}

/// Result with the library's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}
