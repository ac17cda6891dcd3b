//! Importers from the real datasets' on-disk formats into [`crate::data::Take`]s
//! (`owas import`).
//!
//! Three formats are read, each in the layout its distribution unpacks to:
//! - [`gcn_hau`]: the processed Bimacs files shipped with the GCN-HAU code (test `*.json`,
//!   train/val `*.npz` windows);
//! - [`kit`]: the KIT Bimanual Actions derived data plus ground truth, with the 2D body pose
//!   lifted to 3D through the RGB-D depth images;
//! - [`h2o`]: H2O's egocentric `cam4` annotations with the official splits.
//!
//! Every importer turns its node arrays back into the messages a robot would publish
//! (`Skeleton`, `Objects`, `FrameLabel`), so that imported data goes through exactly the same
//! message → frame path as live data. Importers work one source unit (a file or a recording)
//! at a time, so memory stays bounded by the largest unit, not by the data set.

pub mod gcn_hau;
pub mod h2o;
pub mod kit;

use std::path::{Path, PathBuf};

use crate::data::Take;
use crate::error::{Error, Result};
use crate::msg::{Header, Time};

/// The supported source formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// GCN-HAU processed Bimacs (`generated_data/`: test json, train/val npz).
    GcnHau,
    /// KIT Bimanual Actions derived data + ground truth (+ RGB-D depth for the body).
    Kit,
    /// H2O (two hands and objects), egocentric cam4.
    H2o,
}

impl Format {
    /// Name used on the command line and in bag metadata.
    pub fn as_str(self) -> &'static str {
        match self {
            Format::GcnHau => "gcn-hau",
            Format::Kit => "kit",
            Format::H2o => "h2o",
        }
    }
}

/// Options shared by the importers (each reads the ones that concern it).
#[derive(Debug, Clone, Default)]
pub struct ImportOptions {
    /// KIT: the `bimacs_rgbd_data` folder (depth images and `rgb/metadata.csv`). Defaults to
    /// `SRC/bimacs_rgbd_data` when that exists.
    pub rgbd: Option<PathBuf>,
    /// KIT: the subject whose recordings form the test split (leave-one-subject-out).
    pub test_subject: Option<u32>,
    /// KIT: the take index held out per task of the training subjects as validation.
    pub val_take: Option<u32>,
    /// H2O: express coordinates in the world frame via `cam_pose` instead of the cam4 frame.
    pub h2o_world: bool,
}

/// Reads `src` in `format` and hands every take to `sink`, one at a time.
///
/// Returns the number of takes produced. Stops at the first error, which names the file.
pub fn for_each_take(
    format: Format,
    src: &Path,
    opts: &ImportOptions,
    sink: &mut dyn FnMut(Take) -> Result<()>,
) -> Result<usize> {
    if !src.exists() {
        return Err(Error::Dataset {
            path: src.to_path_buf(),
            reason: "does not exist".into(),
        });
    }
    match format {
        Format::GcnHau => gcn_hau::for_each_take(src, sink),
        Format::Kit => kit::for_each_take(src, opts, sink),
        Format::H2o => h2o::for_each_take(src, opts, sink),
    }
}

/// Reads every take of `src` into memory (convenient for small data and tests).
pub fn import_all(format: Format, src: &Path, opts: &ImportOptions) -> Result<Vec<Take>> {
    let mut takes = Vec::new();
    for_each_take(format, src, opts, &mut |t| {
        takes.push(t);
        Ok(())
    })?;
    Ok(takes)
}

/// A dataset error about `path`.
pub(crate) fn bad(path: &Path, reason: impl Into<String>) -> Error {
    Error::Dataset {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Reads a whole file, naming it in the error.
pub(crate) fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

/// Parses a JSON file into `T`, naming the file and the serde position on failure.
pub(crate) fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = read_text(path)?;
    serde_json::from_str(&text).map_err(|e| bad(path, format!("malformed JSON: {e}")))
}

/// Stamp of output frame `i` at `fps`, counted from the clock's zero.
pub(crate) fn frame_stamp(i: usize, fps: f64) -> Time {
    Time::from_nanos((i as f64 * 1e9 / fps).round() as i64)
}

/// A header for frame `i` in `frame_id`.
pub(crate) fn header(i: usize, fps: f64, frame_id: &str) -> Header {
    Header {
        stamp: frame_stamp(i, fps),
        frame_id: frame_id.to_string(),
    }
}

/// Sorted subdirectories of `dir` (names only), naming `dir` on failure.
pub(crate) fn subdirs(dir: &Path) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        if entry.path().is_dir() {
            if let Some(name) = entry.file_name().to_str() {
                out.push(name.to_string());
            }
        }
    }
    out.sort_by_key(|a| natural_key(a));
    Ok(out)
}

/// Sort key that orders embedded numbers numerically (`take_2` before `take_10`).
pub(crate) fn natural_key(s: &str) -> Vec<(String, u64)> {
    let mut out = Vec::new();
    let mut text = String::new();
    let mut num: Option<u64> = None;
    for ch in s.chars() {
        if let Some(d) = ch.to_digit(10) {
            num = Some(num.unwrap_or(0).saturating_mul(10).saturating_add(d as u64));
        } else {
            if let Some(n) = num.take() {
                out.push((std::mem::take(&mut text), n));
            }
            text.push(ch);
        }
    }
    out.push((text, num.unwrap_or(0)));
    out
}

/// Number of consecutive frame files `dir/{prefix}{i}{suffix}` for i = 0, 1, ...; with
/// `width` > 0 the index is zero-padded to that many digits. Errors if `dir` is missing or
/// holds frame files after a gap (a truncated copy), naming the first missing file.
pub(crate) fn count_frames(dir: &Path, prefix: &str, suffix: &str, width: usize) -> Result<usize> {
    let name = |i: usize| format!("{prefix}{i:0width$}{suffix}");
    if !dir.is_dir() {
        return Err(bad(dir, "folder is missing"));
    }
    let mut max_index: Option<usize> = None;
    let mut files = 0usize;
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let fname = entry.file_name();
        let Some(fname) = fname.to_str() else {
            continue;
        };
        let Some(mid) = fname
            .strip_prefix(prefix)
            .and_then(|r| r.strip_suffix(suffix))
        else {
            continue;
        };
        if mid.is_empty() || !mid.bytes().all(|b| b.is_ascii_digit()) {
            continue;
        }
        if let Ok(i) = mid.parse::<usize>() {
            files += 1;
            max_index = Some(max_index.map_or(i, |m| m.max(i)));
        }
    }
    let n = max_index.map_or(0, |m| m + 1);
    if files != n {
        let missing = (0..n).find(|&i| !dir.join(name(i)).exists()).unwrap_or(0);
        return Err(bad(
            &dir.join(name(missing)),
            "frame file missing (frames must be 0..N-1)",
        ));
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order() {
        let mut v = vec!["take_10", "take_2", "take_0"];
        v.sort_by_key(|a| natural_key(a));
        assert_eq!(v, ["take_0", "take_2", "take_10"]);
    }

    #[test]
    fn stamps_at_15_fps() {
        assert_eq!(frame_stamp(0, 15.0).to_nanos(), 0);
        assert_eq!(frame_stamp(3, 15.0).to_nanos(), 200_000_000);
        assert_eq!(frame_stamp(1, 15.0).to_nanos(), 66_666_667);
    }

    #[test]
    fn frame_gaps_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        for i in [0, 1, 3] {
            std::fs::write(dir.path().join(format!("frame_{i}.json")), "[]").unwrap();
        }
        let e = count_frames(dir.path(), "frame_", ".json", 0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("frame_2.json"), "{e}");
        std::fs::write(dir.path().join("frame_2.json"), "[]").unwrap();
        assert_eq!(count_frames(dir.path(), "frame_", ".json", 0).unwrap(), 4);
    }
}
