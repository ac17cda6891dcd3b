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
    /// One message of a bag does not decode (or its channel is missing); reading goes on
    /// with the next one, unlike [`Error::BagDamaged`].
    #[error(
        "bag {path}: message #{number} on {topic} (byte offset {offset}) does not decode: {reason}"
    )]
    MessageUndecodable {
        path: PathBuf,
        offset: u64,
        /// The message's number in the file, from 1.
        number: u64,
        /// Its topic, or `unknown channel N`.
        topic: String,
        reason: String,
    },
    #[error("ROS 2: {0}")]
    Ros(String),
    /// A ROS 2 / DDS call failed; the underlying error is kept as the source.
    #[error("ROS 2: {what}")]
    RosCall {
        what: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// Result with the library's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// A failed ROS 2 / DDS call: what was being done, and the error (kept as the source).
    pub fn ros(
        what: impl Into<String>,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        Error::RosCall {
            what: what.into(),
            source: Box::new(source),
        }
    }

    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}
