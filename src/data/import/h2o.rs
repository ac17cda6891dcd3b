//! H2O (two hands and objects), egocentric `cam4`, 30 fps.
//!
//! Expected under `SRC`: `subjectN/<scene>/<take>/cam4/{hand_pose,obj_pose,action_label}/
//! NNNNNN.txt` (6-digit frame numbers from 000000; `cam_pose/` too with `--h2o-world`) and,
//! optionally, the split files `label_split/action_{train,val,test}.txt` (or
//! `action_labels/…`, as the GitHub repository stores them).
//!
//! - `hand_pose`: 128 numbers, `[vL, 21 × xyz, vR, 21 × xyz]` in metres → the 42 `Skeleton`
//!   joints (left hand first); a hand with v = 0 is missing (zeros, confidence 0).
//! - `obj_pose`: `[class, 21 × xyz]` → one `Object` with the centre (point 0) and the 8 box
//!   corners; obj_pose points 1, 2, 3, 4, 5, 6, 7, 8 are corners 0, 1, 3, 2, 4, 5, 7, 6 of the
//!   layout's bit-pattern order (points 1–4 and 5–8 are two faces drawn as cycles). Class 0
//!   (background) means no object in that frame.
//! - `action_label`: one action id (0–36) per frame. Without the folder, labels come from the
//!   split file's segments (background outside them; end frames inclusive); without either,
//!   the take has no ground truth.
//! - Split: the split file that lists the take's path; otherwise the official subject rule
//!   (subject1, subject2 and subject3/{h1,h2,k1} train; subject3/{k2,o1,o2} val; subject4 test).
//! - Coordinates stay in the cam4 camera frame (metres), or the world frame with `cam_pose`
//!   (cam → world, row-major 4×4) when asked.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::{bad, count_frames, header, read_text, subdirs, ImportOptions};
use crate::data::{Split, Take};
use crate::error::Result;
use crate::layout::Layout;
use crate::msg::{FrameLabel, Object, Objects, Point, Skeleton};

/// H2O frame rate.
pub const FPS: f64 = 30.0;
/// Box corner (layout order) of obj_pose points 1..=8.
pub const OBJ_POINT_TO_CORNER: [usize; 8] = [0, 1, 3, 2, 4, 5, 7, 6];

/// One labelled segment from a split file: action, first and last frame (inclusive).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Segment {
    action: Option<i64>,
    start: usize,
    end: usize,
}

/// The official split files, by take path (`subject1/h1/0`).
#[derive(Debug, Default)]
struct SplitFiles {
    takes: BTreeMap<String, (Split, Vec<Segment>)>,
}

fn find_split_dir(src: &Path) -> Option<PathBuf> {
    ["label_split", "action_labels"]
        .iter()
        .map(|d| src.join(d))
        .find(|d| d.is_dir())
}

fn read_split_files(src: &Path) -> Result<SplitFiles> {
    let mut out = SplitFiles::default();
    let Some(dir) = find_split_dir(src) else {
        tracing::info!(src = %src.display(), "no H2O split files; using the subject rule");
        return Ok(out);
    };
    for split in [Split::Train, Split::Val, Split::Test] {
        let path = dir.join(format!("action_{}.txt", split.as_str()));
        if !path.exists() {
            continue;
        }
        let text = read_text(&path)?;
        let mut lines = text.lines().filter(|l| !l.trim().is_empty());
        let head: Vec<&str> = lines
            .next()
            .map(|l| l.split_whitespace().collect())
            .unwrap_or_default();
        let col = |name: &str| head.iter().position(|h| *h == name);
        let (Some(c_path), Some(c_start), Some(c_end)) =
            (col("path"), col("start_act"), col("end_act"))
        else {
            return Err(bad(&path, "header lacks `path`, `start_act` or `end_act`"));
        };
        let c_action = col("action_label");
        for (i, line) in lines.enumerate() {
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() != head.len() {
                return Err(bad(
                    &path,
                    format!(
                        "row {} has {} fields, header has {}",
                        i + 2,
                        f.len(),
                        head.len()
                    ),
                ));
            }
            let num = |c: usize| -> Result<i64> {
                f[c].parse::<i64>().map_err(|_| {
                    bad(
                        &path,
                        format!("row {}: `{}` is not an integer", i + 2, f[c]),
                    )
                })
            };
            let (start, end) = (num(c_start)?, num(c_end)?);
            if start < 0 || end < start {
                return Err(bad(
                    &path,
                    format!("row {}: bad segment {start}..{end}", i + 2),
                ));
            }
            let seg = Segment {
                action: c_action.map(num).transpose()?,
                start: start as usize,
                end: end as usize,
            };
            let entry = out
                .takes
                .entry(f[c_path].trim_matches('/').to_string())
                .or_insert((split, Vec::new()));
            if entry.0 != split {
                return Err(bad(
                    &path,
                    format!("take {} is listed in two splits", f[c_path]),
                ));
            }
            entry.1.push(seg);
        }
    }
    Ok(out)
}

/// The official split by subject and scene.
fn rule_split(subject: &str, scene: &str) -> Option<Split> {
    match subject {
        "subject1" | "subject2" => Some(Split::Train),
        "subject3" => match scene {
            "h1" | "h2" | "k1" => Some(Split::Train),
            "k2" | "o1" | "o2" => Some(Split::Val),
            _ => None,
        },
        "subject4" => Some(Split::Test),
        _ => None,
    }
}

/// Imports every `subject*/<scene>/<take>` under `src`.
pub fn for_each_take(
    src: &Path,
    opts: &ImportOptions,
    sink: &mut dyn FnMut(Take) -> Result<()>,
) -> Result<usize> {
    let splits = read_split_files(src)?;
    let layout = Layout::h2o();
    let mut count = 0;
    for subject in subdirs(src)?
        .into_iter()
        .filter(|s| s.starts_with("subject"))
    {
        for scene in subdirs(&src.join(&subject))? {
            for take in subdirs(&src.join(&subject).join(&scene))? {
                if !take.bytes().all(|b| b.is_ascii_digit()) {
                    continue;
                }
                let key = format!("{subject}/{scene}/{take}");
                let dir = src.join(&subject).join(&scene).join(&take);
                let listed = splits.takes.get(&key);
                let by_rule = rule_split(&subject, &scene);
                let (split, split_source) = match (listed, by_rule) {
                    (Some((s, _)), r) => {
                        if r.is_some_and(|r| r != *s) {
                            tracing::warn!(take = %key, "split file disagrees with the subject rule; using the file");
                        }
                        (Some(*s), "split file")
                    }
                    (None, Some(r)) => (Some(r), "subject rule"),
                    (None, None) => (None, "none"),
                };
                let segments = listed.map(|(_, s)| s.as_slice()).unwrap_or(&[]);
                let mut t = import_take(&layout, &dir, opts.h2o_world, segments)?;
                t.name = key.replace('/', "_");
                t.subject = Some(subject.clone());
                t.split = split;
                t.meta.insert("scene".into(), scene.clone());
                t.meta.insert("take".into(), take.clone());
                t.meta.insert("split_source".into(), split_source.into());
                sink(t)?;
                count += 1;
            }
        }
    }
    if count == 0 {
        return Err(bad(src, "no subject*/<scene>/<take>/cam4 recordings found"));
    }
    Ok(count)
}

/// Parses a one-line file of exactly `n` numbers.
fn read_numbers(path: &Path, n: usize) -> Result<Vec<f64>> {
    let text = read_text(path)?;
    let vals = text
        .split_whitespace()
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| bad(path, format!("`{t}` is not a number")))
        })
        .collect::<Result<Vec<f64>>>()?;
    if vals.len() != n {
        return Err(bad(
            path,
            format!("holds {} numbers, expected {n}", vals.len()),
        ));
    }
    if let Some(v) = vals.iter().find(|v| !v.is_finite()) {
        return Err(bad(path, format!("holds a non-finite value {v}")));
    }
    Ok(vals)
}

/// Imports one take folder (`subjectN/<scene>/<take>`), from its `cam4` view.
fn import_take(layout: &Layout, dir: &Path, world: bool, segments: &[Segment]) -> Result<Take> {
    let cam = dir.join("cam4");
    if !cam.is_dir() {
        return Err(bad(
            &cam,
            "folder is missing (the egocentric cam4 view is what is imported)",
        ));
    }
    let n = count_frames(&cam.join("hand_pose"), "", ".txt", 6)?;
    if n == 0 {
        return Err(bad(&cam.join("hand_pose"), "holds no NNNNNN.txt frames"));
    }
    let n_obj = count_frames(&cam.join("obj_pose"), "", ".txt", 6)?;
    if n_obj != n {
        return Err(bad(
            &cam.join("obj_pose"),
            format!("has {n_obj} frames but hand_pose has {n}"),
        ));
    }
    let label_dir = cam.join("action_label");
    let labels: Option<Vec<i64>> = if label_dir.is_dir() {
        let nl = count_frames(&label_dir, "", ".txt", 6)?;
        if nl != n {
            return Err(bad(
                &label_dir,
                format!("has {nl} frames but hand_pose has {n}"),
            ));
        }
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            let p = label_dir.join(format!("{i:06}.txt"));
            let v = read_numbers(&p, 1)?[0];
            if v.fract() != 0.0 || v < 0.0 || v >= layout.num_classes() as f64 {
                return Err(bad(
                    &p,
                    format!("action {v} is not an id 0..{}", layout.num_classes()),
                ));
            }
            out.push(v as i64);
        }
        Some(out)
    } else if !segments.is_empty() && segments.iter().all(|s| s.action.is_some()) {
        let mut out = vec![0i64; n];
        for s in segments {
            let a = s.action.unwrap_or(0);
            if a < 0 || a >= layout.num_classes() as i64 {
                return Err(bad(
                    dir,
                    format!(
                        "split-file action {a} is not an id 0..{}",
                        layout.num_classes()
                    ),
                ));
            }
            for l in out.iter_mut().take(s.end + 1).skip(s.start) {
                *l = a;
            }
        }
        Some(out)
    } else {
        tracing::warn!(take = %dir.display(), "no action_label folder and no labelled segments: no ground truth");
        None
    };

    let classes = layout.objects.classes();
    let joint_names: Vec<String> = layout.node_names[..layout.num_joints].to_vec();
    let mut take = Take {
        layout: layout.name.clone(),
        ..Default::default()
    };
    take.meta.insert("format".into(), "h2o".into());
    take.meta.insert("source".into(), dir.display().to_string());
    take.meta.insert("camera".into(), "cam4".into());
    take.meta.insert("fps".into(), FPS.to_string());
    take.meta
        .insert("frame".into(), if world { "world" } else { "cam4" }.into());
    let frame_id = if world { "h2o_world" } else { "h2o_cam4" };
    for i in 0..n {
        let to_frame: Box<dyn Fn([f64; 3]) -> Point> = if world {
            let m = read_numbers(&cam.join("cam_pose").join(format!("{i:06}.txt")), 16)?;
            Box::new(move |p: [f64; 3]| Point {
                x: m[0] * p[0] + m[1] * p[1] + m[2] * p[2] + m[3],
                y: m[4] * p[0] + m[5] * p[1] + m[6] * p[2] + m[7],
                z: m[8] * p[0] + m[9] * p[1] + m[10] * p[2] + m[11],
            })
        } else {
            Box::new(|p: [f64; 3]| Point {
                x: p[0],
                y: p[1],
                z: p[2],
            })
        };
        let hdr = header(i, FPS, frame_id);
        let hp = read_numbers(&cam.join("hand_pose").join(format!("{i:06}.txt")), 128)?;
        let mut sk = Skeleton {
            header: hdr.clone(),
            joint_names: joint_names.clone(),
            positions: Vec::with_capacity(42),
            confidence: Vec::with_capacity(42),
        };
        for hand in 0..2 {
            let base = hand * 64;
            let valid = hp[base] > 0.5;
            for j in 0..21 {
                let o = base + 1 + 3 * j;
                if valid {
                    sk.positions.push(to_frame([hp[o], hp[o + 1], hp[o + 2]]));
                    sk.confidence.push(1.0);
                } else {
                    sk.positions.push(Point::default());
                    sk.confidence.push(0.0);
                }
            }
        }
        let op_path = cam.join("obj_pose").join(format!("{i:06}.txt"));
        let op = read_numbers(&op_path, 64)?;
        let mut objects = Objects {
            header: hdr,
            objects: Vec::new(),
        };
        let class = op[0];
        if class.fract() != 0.0 || class < 0.0 || class > classes.len() as f64 {
            return Err(bad(
                &op_path,
                format!("object class {class} is not an id 0..={}", classes.len()),
            ));
        }
        if class >= 1.0 {
            let pt = |k: usize| to_frame([op[1 + 3 * k], op[2 + 3 * k], op[3 + 3 * k]]);
            let mut corners = vec![Point::default(); 8];
            for (p, &corner) in OBJ_POINT_TO_CORNER.iter().enumerate() {
                corners[corner] = pt(p + 1);
            }
            objects.objects.push(Object {
                label: classes[class as usize - 1].clone(),
                instance_id: 0,
                center: pt(0),
                corners,
                confidence: 1.0,
            });
        }
        if let Some(labels) = &labels {
            let l = labels[i];
            take.labels.push(FrameLabel {
                stamp: sk.header.stamp,
                label_id: l as i32,
                label_name: layout.class_names[l as usize].clone(),
            });
        }
        take.skeletons.push(sk);
        take.objects.push(objects);
    }
    tracing::debug!(take = %dir.display(), frames = n, "imported H2O take");
    Ok(take)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn official_subject_rule() {
        assert_eq!(rule_split("subject1", "o2"), Some(Split::Train));
        assert_eq!(rule_split("subject3", "k1"), Some(Split::Train));
        assert_eq!(rule_split("subject3", "k2"), Some(Split::Val));
        assert_eq!(rule_split("subject4", "h1"), Some(Split::Test));
        assert_eq!(rule_split("subject9", "h1"), None);
    }

    #[test]
    fn corner_map_is_a_permutation_joining_faces() {
        let mut seen = OBJ_POINT_TO_CORNER.to_vec();
        seen.sort();
        assert_eq!(seen, (0..8).collect::<Vec<_>>());
        // obj_pose draws 1-2-3-4 as a cycle: consecutive points must be box edges, i.e.
        // corners differing in exactly one bit; and p joins p+4.
        for p in 0..4 {
            let (a, b) = (OBJ_POINT_TO_CORNER[p], OBJ_POINT_TO_CORNER[(p + 1) % 4]);
            assert_eq!((a ^ b).count_ones(), 1);
            let (a, b) = (
                OBJ_POINT_TO_CORNER[p + 4],
                OBJ_POINT_TO_CORNER[(p + 1) % 4 + 4],
            );
            assert_eq!((a ^ b).count_ones(), 1);
            assert_eq!(
                (OBJ_POINT_TO_CORNER[p] ^ OBJ_POINT_TO_CORNER[p + 4]).count_ones(),
                1
            );
        }
    }
}
