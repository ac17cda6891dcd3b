//! The processed Bimacs files distributed with the GCN-HAU code (`generated_data/`).
//!
//! - Test files `subject_N/s{S}ts{T}tk{K}{r|l}.json`: `{"nodes": T×26×C, "label": T ints,
//!   "color_path": optional}`, C = 4 (x, y, z, confidence) or 3. One whole recording per
//!   file; the `l` files are the mirrored view for the left hand. They become test takes.
//! - Train/val files `*/{train,val}.npz`: `data` (N, T, V, C) — or the feeder's already
//!   transposed (N, C, T, V, M), of which person 0 is used — and `label` (N, T) (or (N, T, 1)).
//!   Each of the N windows becomes one take; the split comes from the file name.
//!
//! Node arrays are turned back into messages at the layout's 15 fps: nodes 0–11 are the
//! `Skeleton` joints (confidence from channel 3, or 1 for a non-zero joint when C = 3; an
//! all-zero joint gets confidence 0), and every object node 12–25 with a non-zero centre
//! becomes one `Object` of that class (all-zero nodes are absent objects). Coordinates stay
//! in millimetres, as the files hold them.

use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor};
use serde::Deserialize;

use super::{bad, header, read_json};
use crate::data::{Split, Take};
use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::msg::{FrameLabel, Object, Objects, Point, Skeleton};

/// Coordinate frame id written into the messages.
pub const FRAME_ID: &str = "bimacs_camera";

#[derive(Deserialize)]
struct TestFile {
    nodes: Vec<Vec<Vec<f64>>>,
    label: Vec<i64>,
}

/// Imports every `*.json` and `*.npz` under `src` (or the one file `src`), in name order.
pub fn for_each_take(src: &Path, sink: &mut dyn FnMut(Take) -> Result<()>) -> Result<usize> {
    let mut files = Vec::new();
    collect_files(src, &mut files)?;
    if files.is_empty() {
        return Err(bad(src, "no GCN-HAU *.json or *.npz files found"));
    }
    let layout = Layout::bimacs();
    let mut n = 0;
    for f in files {
        match f.extension().and_then(|e| e.to_str()) {
            Some("json") => {
                sink(read_test_json(&layout, &f)?)?;
                n += 1;
            }
            Some("npz") => {
                n += read_npz(&layout, &f, sink)?;
            }
            _ => {}
        }
    }
    Ok(n)
}

fn collect_files(path: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    if path.is_file() {
        out.push(path.to_path_buf());
        return Ok(());
    }
    let mut entries: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| Error::io(path, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort_by(|a, b| {
        let k =
            |p: &PathBuf| super::natural_key(&p.file_name().unwrap_or_default().to_string_lossy());
        k(a).cmp(&k(b))
    });
    for p in entries {
        if p.is_dir() {
            collect_files(&p, out)?;
        } else if matches!(p.extension().and_then(|e| e.to_str()), Some("json" | "npz")) {
            out.push(p);
        }
    }
    Ok(())
}

/// Parses a GCN-HAU file name `s{S}ts{T}tk{K}{r|l}` into (subject, task, take, hand).
fn parse_stem(stem: &str) -> Option<(u32, u32, u32, char)> {
    let rest = stem.strip_prefix('s')?;
    let (s, rest) = rest.split_once("ts")?;
    let (t, rest) = rest.split_once("tk")?;
    let hand = rest.chars().last()?;
    if hand != 'r' && hand != 'l' {
        return None;
    }
    let k = &rest[..rest.len() - 1];
    Some((s.parse().ok()?, t.parse().ok()?, k.parse().ok()?, hand))
}

/// Reads one test recording.
pub fn read_test_json(layout: &Layout, path: &Path) -> Result<Take> {
    let file: TestFile = read_json(path)?;
    let t = file.nodes.len();
    let v = layout.num_nodes();
    if t == 0 {
        return Err(bad(path, "`nodes` is empty"));
    }
    let c = file.nodes[0].first().map_or(0, |n| n.len());
    if !(3..=4).contains(&c) {
        return Err(bad(
            path,
            format!("`nodes` has {c} channels per node, expected 3 or 4"),
        ));
    }
    let mut flat = Vec::with_capacity(t * v * c);
    for (i, frame) in file.nodes.iter().enumerate() {
        if frame.len() != v {
            return Err(bad(
                path,
                format!("`nodes[{i}]` has {} nodes, expected {v}", frame.len()),
            ));
        }
        for (j, node) in frame.iter().enumerate() {
            if node.len() != c {
                return Err(bad(
                    path,
                    format!(
                        "`nodes[{i}][{j}]` has {} channels, expected {c}",
                        node.len()
                    ),
                ));
            }
            flat.extend(node.iter().map(|&x| x as f32));
        }
    }
    if file.label.len() != t {
        return Err(bad(
            path,
            format!(
                "`label` has {} entries but `nodes` has {t} frames",
                file.label.len()
            ),
        ));
    }
    let stem = path
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("take")
        .to_string();
    let mut take = nodes_to_take(layout, path, &flat, t, c, &file.label)?;
    take.name = stem.clone();
    take.split = Some(Split::Test);
    if let Some((s, task, k, hand)) = parse_stem(&stem) {
        take.subject = Some(format!("subject_{s}"));
        take.meta.insert("task".into(), task.to_string());
        take.meta.insert("take".into(), k.to_string());
        take.meta.insert(
            "hand".into(),
            if hand == 'r' { "right" } else { "left" }.into(),
        );
        take.meta
            .insert("mirrored".into(), (hand == 'l').to_string());
    } else if let Some(dir) = path
        .parent()
        .and_then(|p| p.file_name())
        .and_then(|s| s.to_str())
    {
        if dir.starts_with("subject_") {
            take.subject = Some(dir.to_string());
        }
    }
    tracing::debug!(file = %path.display(), frames = t, "imported GCN-HAU test take");
    Ok(take)
}

/// Reads the windows of one train/val npz, handing each to `sink` as soon as it is built (the
/// arrays are held once; the much larger message form only one window at a time). Returns
/// the number of windows.
pub fn read_npz(
    layout: &Layout,
    path: &Path,
    sink: &mut dyn FnMut(Take) -> Result<()>,
) -> Result<usize> {
    let v = layout.num_nodes();
    let (data, label, n, t, c) = load_npz(path, v)?;
    let stem = path
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("windows");
    let split = Split::parse(stem);
    if split.is_none() {
        tracing::warn!(file = %path.display(), "npz name is not train/val/test: takes get no split");
    }
    let dir = path
        .parent()
        .and_then(|p| p.file_name())
        .and_then(|s| s.to_str())
        .unwrap_or("npz");
    for i in 0..n {
        let frames = &data[i * t * v * c..(i + 1) * t * v * c];
        let mut take = nodes_to_take(layout, path, frames, t, c, &label[i * t..(i + 1) * t])?;
        take.name = format!("{dir}_{stem}_{i:05}");
        take.split = split;
        take.meta.insert("window".into(), i.to_string());
        sink(take)?;
    }
    tracing::debug!(file = %path.display(), windows = n, frames = t, "imported GCN-HAU windows");
    Ok(n)
}

/// Flat `data` (`[N, T, V, C]`), flat `label` (`[N, T]`), and N, T, C of a GCN-HAU npz.
type NpzArrays = (Vec<f32>, Vec<i64>, usize, usize, usize);

/// Reads a GCN-HAU npz into [`NpzArrays`]; the tensors are freed on return so that only one
/// copy of the arrays stays alive.
fn load_npz(path: &Path, v: usize) -> Result<NpzArrays> {
    let arrays = Tensor::read_npz_by_name(path, &["data", "label"])
        .map_err(|e| bad(path, format!("cannot read `data` and `label` arrays: {e}")))?;
    let (data, label) = (&arrays[0], &arrays[1]);
    let shape_err = |what: &str| bad(path, what.to_string());
    // The feeder accepts both (N, T, V, C) and its own (N, C, T, V, M) order.
    let data = match data.dims() {
        [_, _, dv, c] if *dv == v && (3..=4).contains(c) => data.clone(),
        [_, c, _, dv, _] if *dv == v && (2..=3).contains(c) => data
            .narrow(4, 0, 1)
            .and_then(|d| d.squeeze(4))
            .and_then(|d| d.permute((0, 2, 3, 1)))
            .map_err(|e| bad(path, format!("cannot reorder `data`: {e}")))?,
        dims => {
            return Err(shape_err(&format!(
                "`data` has shape {dims:?}, expected (N, T, {v}, 3|4) or (N, 3, T, {v}, M)"
            )))
        }
    };
    let &[n, t, _, c] = data.dims() else {
        return Err(shape_err("`data` is not 4-D"));
    };
    let label = match label.dims() {
        [ln, lt] if *ln == n && *lt == t => label.clone(),
        [ln, lt, 1] if *ln == n && *lt == t => label
            .squeeze(2)
            .map_err(|e| bad(path, format!("bad `label`: {e}")))?,
        dims => {
            return Err(shape_err(&format!(
                "`label` has shape {dims:?}, expected ({n}, {t}) to match `data`"
            )))
        }
    };
    let to_vec = |x: &Tensor, dt: DType| -> Result<Tensor> {
        x.to_dtype(dt)
            .and_then(|x| x.flatten_all())
            .map_err(|e| bad(path, format!("{e}")))
    };
    let data: Vec<f32> = to_vec(&data, DType::F32)?
        .to_vec1()
        .map_err(|e| bad(path, e.to_string()))?;
    let label: Vec<i64> = to_vec(&label, DType::I64)?
        .to_vec1()
        .map_err(|e| bad(path, e.to_string()))?;
    Ok((data, label, n, t, c))
}

/// Builds a take from `[t, V, c]` node values and per-frame layout class ids.
fn nodes_to_take(
    layout: &Layout,
    path: &Path,
    nodes: &[f32],
    t: usize,
    c: usize,
    labels: &[i64],
) -> Result<Take> {
    let v = layout.num_nodes();
    let nj = layout.num_joints;
    let classes = layout.objects.classes();
    let fps = layout.fps;
    let joint_names: Vec<String> = layout.node_names[..nj].to_vec();
    let mut take = Take {
        layout: layout.name.clone(),
        meta: [
            ("format".to_string(), "gcn-hau".to_string()),
            ("source".to_string(), path.display().to_string()),
            ("fps".to_string(), fps.to_string()),
        ]
        .into_iter()
        .collect(),
        ..Default::default()
    };
    for i in 0..t {
        let frame = &nodes[i * v * c..(i + 1) * v * c];
        let node = |j: usize| {
            let n = &frame[j * c..(j + 1) * c];
            let p = Point {
                x: n[0] as f64,
                y: n[1] as f64,
                z: n[2] as f64,
            };
            let present = n[..3].iter().any(|&x| x != 0.0);
            let conf = match (present, c) {
                (false, _) => 0.0,
                (true, 4) => n[3],
                (true, _) => 1.0,
            };
            (p, present, conf)
        };
        let hdr = header(i, fps, FRAME_ID);
        let mut sk = Skeleton {
            header: hdr.clone(),
            joint_names: joint_names.clone(),
            positions: Vec::with_capacity(nj),
            confidence: Vec::with_capacity(nj),
        };
        for j in 0..nj {
            let (p, _, conf) = node(j);
            sk.positions.push(p);
            sk.confidence.push(conf);
        }
        let mut objs = Objects {
            header: hdr,
            objects: Vec::new(),
        };
        for (k, class) in classes.iter().enumerate() {
            let (p, present, conf) = node(nj + k);
            if present {
                objs.objects.push(Object {
                    label: class.clone(),
                    instance_id: k as i32,
                    center: p,
                    corners: Vec::new(),
                    confidence: conf,
                });
            }
        }
        let l = labels[i];
        if l < -1 || l >= layout.num_classes() as i64 {
            return Err(bad(
                path,
                format!(
                    "label {l} at frame {i} is outside -1..{}",
                    layout.num_classes()
                ),
            ));
        }
        take.labels.push(FrameLabel {
            stamp: sk.header.stamp,
            label_id: l as i32,
            label_name: if l >= 0 {
                layout.class_names[l as usize].clone()
            } else {
                String::new()
            },
        });
        take.skeletons.push(sk);
        take.objects.push(objs);
    }
    Ok(take)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stems() {
        assert_eq!(parse_stem("s1ts9tk10l"), Some((1, 9, 10, 'l')));
        assert_eq!(parse_stem("s2ts1tk0r"), Some((2, 1, 0, 'r')));
        assert_eq!(parse_stem("train"), None);
        assert_eq!(parse_stem("s1ts1tk0x"), None);
    }
}
