//! KIT Bimanual Actions (Bimacs): derived data plus ground truth, body lifted with depth.
//!
//! Expected under `SRC` (the folders the KIT archives unpack to):
//! `bimacs_derived_data/subject_S/task_T_*/take_K/{body_pose,3d_objects}/frame_N.json`,
//! `bimacs_rgbd_data_ground_truth/subject_S/task_T_*/take_K.json`,
//! `bimacs_rgbd_data_cam_norm.json`, and the RGB-D folder (`--rgbd`, default
//! `SRC/bimacs_rgbd_data`) with `subject_S/task_T_*/take_K/{rgb,depth}/metadata.csv` and the
//! depth images `depth/chunk_C/frame_N.png`, C = N / framesPerChunk.
//!
//! How each part becomes messages:
//! - **Body.** The release has only 2D OpenPose BODY_25 keypoints (pixels). Each keypoint is
//!   lifted with the depth image of its frame: the depth is the median of the valid readings
//!   (300 mm … 10 m; the sensor's minimum range is 300 mm) in the 5×5 pixel window around
//!   the keypoint, then back-projected like KIT's own point clouds — FOV 54°×45°,
//!   x = (u − W/2)·d/fx, y = −(v − H/2)·d/fy, z = −d, f = size / (2·tan(FOV/2)) — and
//!   rotated about X by −angle, the take's camera tilt from `cam_norm` (recording number
//!   r = 90·(S−1) + 10·(T−1) + K; the entry used is the smallest key index > r). The result
//!   is in the frame of the released `3d_objects` (mm, x right, y up, z = −depth). A keypoint
//!   with confidence 0 or no valid depth is a missing joint (zeros, confidence 0). With
//!   several people in a frame, the one with the highest summed confidence is used.
//! - **Objects.** Object node = centre of the `3d_objects` box, keyed on `class_name` (the
//!   `class_index` does not follow the class table). Hands (`LeftHand`, `RightHand`) and
//!   unknown names are skipped. When a class has several instances, the rule is: per take,
//!   the `instance_name` present in the most (sampled) frames wins, ties going to the
//!   lexicographically smallest name; in a frame where that instance is absent, the
//!   instance of that class with the highest certainty is used (ties: smallest name).
//!   The certainty becomes the object's confidence.
//! - **Ground truth.** `{"right_hand": [f0, a0, f1, a1, …, fn], …}`: action a_k on frames
//!   [f_k, f_{k+1}); `null` → −1 (unlabelled). The files disagree by one frame on where the
//!   last segment ends: when the last key frame falls short of the frame count, the last
//!   label is extended to the end (a warning is logged if it is short by more than one);
//!   labels past the last frame are dropped.
//! - **Hands.** One sequence per hand: `…_r` as recorded, `…_l` mirrored so the left arm sits
//!   in the right-arm slots — the whole scene's x is negated and every L/R joint pair swaps
//!   (RShoulder ← LShoulder, RHip ← LHip, REye ← LEye, …), as a mirror image of the person
//!   would show it. Objects are mirrored too.
//! - **Frame rate.** The source fps comes from `rgb/metadata.csv` (30, or 15 for the early
//!   recordings). Output is the layout's 15 fps: a 30-fps take keeps every second frame
//!   (frames 0, 2, 4, …, with their labels); a 15-fps take keeps all frames.
//! - **Split.** Leave-one-subject-out: the test subject (default 1, the fold the reference
//!   code evaluates) is `test`; of the other subjects, take `val_take` (default 9) of every
//!   task is `val`, the rest `train`.

use std::collections::BTreeMap;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::{bad, count_frames, header, read_json, read_text, subdirs, ImportOptions};
use crate::data::{Split, Take};
use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::msg::{FrameLabel, Object, Objects, Point, Skeleton};

/// Coordinate frame id written into the messages.
pub const FRAME_ID: &str = "bimacs_camera";
/// Horizontal and vertical field of view of the PrimeSense Carmine 1.09, degrees.
pub const FOV_DEG: (f64, f64) = (54.0, 45.0);
/// Depth readings below this (mm) are invalid (sensor minimum range).
pub const MIN_DEPTH_MM: f64 = 300.0;
/// Depth readings above this (mm) are treated as invalid.
pub const MAX_DEPTH_MM: f64 = 10_000.0;
/// Half-size of the depth sampling window around a keypoint (5×5).
const DEPTH_WINDOW: i64 = 2;
/// Default take held out per task for validation.
pub const DEFAULT_VAL_TAKE: u32 = 9;
/// Default test subject.
pub const DEFAULT_TEST_SUBJECT: u32 = 1;
/// BODY_25 arm joints of the left side, mirrored into the right-arm slots.
const MIRROR_NOTE: &str = "x negated, L/R joints swapped";

#[derive(Deserialize)]
struct Keypoint {
    x: f64,
    y: f64,
    confidence: f64,
}

#[derive(Deserialize, Clone, Copy)]
struct Box3 {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    z0: f64,
    z1: f64,
}

#[derive(Deserialize, Clone)]
struct Object3d {
    bounding_box: Box3,
    certainty: f64,
    class_name: String,
    #[serde(default)]
    instance_name: String,
}

#[derive(Deserialize)]
struct GroundTruth {
    right_hand: Vec<Option<i64>>,
    left_hand: Vec<Option<i64>>,
}

#[derive(Deserialize)]
struct CamNorm {
    key_indices: Vec<i64>,
    map: BTreeMap<String, CamNormEntry>,
}

#[derive(Deserialize)]
struct CamNormEntry {
    angle: f64,
}

/// One recording's folders.
#[derive(Debug, Clone)]
struct Recording {
    subject: u32,
    task: u32,
    take: u32,
    subject_dir: String,
    task_dir: String,
    take_dir: String,
    derived: PathBuf,
    gt: PathBuf,
    rgbd: PathBuf,
}

impl Recording {
    fn name(&self) -> String {
        format!("{}_{}_{}", self.subject_dir, self.task_dir, self.take_dir)
    }
    fn number(&self) -> i64 {
        90 * (self.subject as i64 - 1) + 10 * (self.task as i64 - 1) + self.take as i64
    }
}

/// The number after the first `_` of a KIT folder name (`subject_3` → 3, `task_2_k_…` → 2).
fn folder_number(name: &str, prefix: &str) -> Option<u32> {
    let rest = name.strip_prefix(prefix)?.strip_prefix('_')?;
    rest.split('_').next()?.parse().ok()
}

/// Imports every recording under `src`, two takes (right, left hand) each.
pub fn for_each_take(
    src: &Path,
    opts: &ImportOptions,
    sink: &mut dyn FnMut(Take) -> Result<()>,
) -> Result<usize> {
    let derived = src.join("bimacs_derived_data");
    if !derived.is_dir() {
        return Err(bad(
            &derived,
            "folder is missing (expected SRC to hold the unpacked KIT derived data)",
        ));
    }
    let gt_root = src.join("bimacs_rgbd_data_ground_truth");
    if !gt_root.is_dir() {
        return Err(bad(
            &gt_root,
            "folder is missing (KIT ground truth, bimacs_rgbd_data_ground_truth.zip)",
        ));
    }
    let cam_norm_path = src.join("bimacs_rgbd_data_cam_norm.json");
    let cam_norm: CamNorm = read_json(&cam_norm_path)?;
    let rgbd_root = match &opts.rgbd {
        Some(p) => p.clone(),
        None => src.join("bimacs_rgbd_data"),
    };
    if !rgbd_root.is_dir() {
        return Err(bad(
            &rgbd_root,
            "RGB-D folder is missing: the KIT release has only 2D OpenPose body keypoints, and \
             lifting them to 3D needs the depth images (and rgb/metadata.csv for the fps) of \
             bimacs_rgbd_data; pass it with --rgbd DIR",
        ));
    }
    let test_subject = opts.test_subject.unwrap_or(DEFAULT_TEST_SUBJECT);
    let val_take = opts.val_take.unwrap_or(DEFAULT_VAL_TAKE);
    let layout = Layout::bimacs();
    let mut count = 0;
    for subject_dir in subdirs(&derived)? {
        let Some(subject) = folder_number(&subject_dir, "subject") else {
            continue;
        };
        for task_dir in subdirs(&derived.join(&subject_dir))? {
            let Some(task) = folder_number(&task_dir, "task") else {
                continue;
            };
            for take_dir in subdirs(&derived.join(&subject_dir).join(&task_dir))? {
                let Some(take) = folder_number(&take_dir, "take") else {
                    continue;
                };
                let rec = Recording {
                    subject,
                    task,
                    take,
                    derived: derived.join(&subject_dir).join(&task_dir).join(&take_dir),
                    gt: gt_root
                        .join(&subject_dir)
                        .join(&task_dir)
                        .join(format!("{take_dir}.json")),
                    rgbd: rgbd_root.join(&subject_dir).join(&task_dir).join(&take_dir),
                    subject_dir: subject_dir.clone(),
                    task_dir: task_dir.clone(),
                    take_dir,
                };
                let split = if subject == test_subject {
                    Split::Test
                } else if take == val_take {
                    Split::Val
                } else {
                    Split::Train
                };
                let angle = tilt_angle(&cam_norm, &cam_norm_path, rec.number())?;
                let [right, left] = import_recording(&layout, &rec, angle, split)?;
                sink(right)?;
                sink(left)?;
                count += 2;
            }
        }
    }
    if count == 0 {
        return Err(bad(&derived, "no subject_*/task_*/take_* recordings found"));
    }
    Ok(count)
}

/// Camera tilt (degrees) of recording number `r`: the entry of the smallest key index > r.
fn tilt_angle(cam: &CamNorm, path: &Path, r: i64) -> Result<f64> {
    let key = cam
        .key_indices
        .iter()
        .copied()
        .filter(|&k| k > r)
        .min()
        .ok_or_else(|| bad(path, format!("no key index above recording number {r}")))?;
    cam.map
        .get(&key.to_string())
        .map(|e| e.angle)
        .ok_or_else(|| {
            bad(
                path,
                format!("`map` has no entry \"{key}\" (listed in key_indices)"),
            )
        })
}

/// `name,type,value` rows of a KIT `metadata.csv`.
fn read_metadata(path: &Path) -> Result<BTreeMap<String, String>> {
    let text = read_text(path)?;
    let mut out = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || (i == 0 && line.starts_with("name")) {
            continue;
        }
        let parts: Vec<&str> = line.splitn(3, ',').collect();
        if parts.len() != 3 {
            return Err(bad(
                path,
                format!("line {} is not `name,type,value`: {line:?}", i + 1),
            ));
        }
        out.insert(parts[0].trim().to_string(), parts[2].trim().to_string());
    }
    Ok(out)
}

fn metadata_number(meta: &BTreeMap<String, String>, key: &str, path: &Path) -> Result<f64> {
    let v = meta
        .get(key)
        .ok_or_else(|| bad(path, format!("no `{key}` row")))?;
    v.parse::<f64>()
        .map_err(|_| bad(path, format!("`{key}` is not a number: {v:?}")))
}

/// Expands a start-frame/label list to `n` per-frame labels (see the module docs).
fn expand_labels(
    list: &[Option<i64>],
    n: usize,
    num_classes: usize,
    path: &Path,
    hand: &str,
) -> Result<Vec<i64>> {
    if list.len() < 3 || list.len().is_multiple_of(2) {
        return Err(bad(
            path,
            format!(
                "`{hand}` has {} entries; expected an odd count ≥ 3 (f0, a0, …, fn)",
                list.len()
            ),
        ));
    }
    let mut labels = vec![-1i64; n];
    let mut last_end = 0usize;
    let mut last_label = -1i64;
    let mut prev_start: Option<i64> = None;
    for k in (0..list.len() - 1).step_by(2) {
        let start =
            list[k].ok_or_else(|| bad(path, format!("`{hand}[{k}]` (a key frame) is null")))?;
        let end = list[k + 2]
            .ok_or_else(|| bad(path, format!("`{hand}[{}]` (a key frame) is null", k + 2)))?;
        if start < 0 || end < start || prev_start.is_some_and(|p| start < p) {
            return Err(bad(
                path,
                format!("`{hand}` key frames are not increasing at position {k}"),
            ));
        }
        prev_start = Some(start);
        let label = match list[k + 1] {
            None => -1,
            Some(a) if a >= 0 && (a as usize) < num_classes => a,
            Some(a) => {
                return Err(bad(
                    path,
                    format!(
                        "`{hand}[{}]` = {a} is not an action id 0..{num_classes}",
                        k + 1
                    ),
                ))
            }
        };
        for l in labels
            .iter_mut()
            .take((end as usize).min(n))
            .skip(start as usize)
        {
            *l = label;
        }
        last_end = end as usize;
        last_label = label;
    }
    if last_end < n {
        if n - last_end > 1 {
            tracing::warn!(file = %path.display(), hand, last_end, frames = n, "ground truth ends early; extending the last label");
        }
        for l in labels.iter_mut().skip(last_end) {
            *l = last_label;
        }
    } else if last_end > n {
        tracing::warn!(file = %path.display(), hand, last_end, frames = n, "ground truth runs past the last frame; trimmed");
    }
    Ok(labels)
}

/// A decoded KIT depth image (mm per pixel, 0 = no reading).
pub struct DepthImage {
    /// Image width in pixels.
    pub width: usize,
    /// Image height in pixels.
    pub height: usize,
    /// Row-major depth in mm.
    pub depth: Vec<u32>,
}

impl DepthImage {
    /// Reads a 24-bit packed depth PNG (z = R + G·2⁸ + B·2¹⁶, mm); RGBA is accepted, A ignored.
    pub fn read(path: &Path) -> Result<DepthImage> {
        let file = std::fs::File::open(path).map_err(|e| {
            bad(path, format!("depth image missing or unreadable ({e}); 3D body joints are lifted from the depth images"))
        })?;
        let decoder = png::Decoder::new(BufReader::new(file));
        let mut reader = decoder
            .read_info()
            .map_err(|e| bad(path, format!("not a PNG: {e}")))?;
        let size = reader
            .output_buffer_size()
            .ok_or_else(|| bad(path, "PNG too large"))?;
        let mut buf = vec![0u8; size];
        let info = reader
            .next_frame(&mut buf)
            .map_err(|e| bad(path, format!("cannot decode PNG: {e}")))?;
        let channels = match (info.color_type, info.bit_depth) {
            (png::ColorType::Rgb, png::BitDepth::Eight) => 3,
            (png::ColorType::Rgba, png::BitDepth::Eight) => 4,
            (ct, bd) => {
                return Err(bad(
                    path,
                    format!(
                        "depth PNG is {ct:?} {bd:?}; expected 8-bit RGB with depth packed in R,G,B"
                    ),
                ))
            }
        };
        let (w, h) = (info.width as usize, info.height as usize);
        let mut depth = Vec::with_capacity(w * h);
        for y in 0..h {
            let row = &buf[y * info.line_size..y * info.line_size + w * channels];
            for px in row.chunks_exact(channels) {
                depth.push(px[0] as u32 | (px[1] as u32) << 8 | (px[2] as u32) << 16);
            }
        }
        Ok(DepthImage {
            width: w,
            height: h,
            depth,
        })
    }

    /// Median valid depth (mm) in the 5×5 window around pixel (u, v), if any.
    pub fn sample(&self, u: f64, v: f64) -> Option<f64> {
        let (cu, cv) = (u.round() as i64, v.round() as i64);
        let mut vals: Vec<u32> = Vec::with_capacity(25);
        for y in cv - DEPTH_WINDOW..=cv + DEPTH_WINDOW {
            for x in cu - DEPTH_WINDOW..=cu + DEPTH_WINDOW {
                if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
                    continue;
                }
                let d = self.depth[y as usize * self.width + x as usize];
                if (d as f64) >= MIN_DEPTH_MM && (d as f64) <= MAX_DEPTH_MM {
                    vals.push(d);
                }
            }
        }
        if vals.is_empty() {
            return None;
        }
        vals.sort_unstable();
        let m = vals.len();
        Some(if m % 2 == 1 {
            vals[m / 2] as f64
        } else {
            (vals[m / 2 - 1] as f64 + vals[m / 2] as f64) / 2.0
        })
    }
}

/// Back-projects pixel (u, v) at depth `d` mm of a `width`×`height` image into KIT's 3D frame
/// (x right, y up, z = −depth, camera tilt `angle_deg` compensated).
pub fn back_project(
    u: f64,
    v: f64,
    d: f64,
    width: usize,
    height: usize,
    angle_deg: f64,
) -> [f64; 3] {
    let fx = width as f64 / (2.0 * (FOV_DEG.0.to_radians() / 2.0).tan());
    let fy = height as f64 / (2.0 * (FOV_DEG.1.to_radians() / 2.0).tan());
    let x = (u - (width / 2) as f64) * d / fx;
    let y = -(v - (height / 2) as f64) * d / fy;
    let z = -d;
    // Rotation about X by −angle undoes the forward tilt of the camera.
    let (s, c) = angle_deg.to_radians().sin_cos();
    [x, y * c + z * s, -y * s + z * c]
}

/// Name of the mirrored counterpart of a BODY_25 joint (`RShoulder` ↔ `LShoulder`).
fn mirror_name(name: &str) -> String {
    let mut chars = name.chars();
    match (chars.next(), chars.next()) {
        (Some('R'), Some(c)) if c.is_ascii_uppercase() => format!("L{}", &name[1..]),
        (Some('L'), Some(c)) if c.is_ascii_uppercase() => format!("R{}", &name[1..]),
        _ => name.to_string(),
    }
}

/// Per frame: lifted joints by BODY_25 name (position, confidence) and chosen objects.
struct LiftedFrame {
    joints: BTreeMap<String, ([f64; 3], f32)>,
    objects: Vec<(usize, Object3d)>,
}

fn import_recording(
    layout: &Layout,
    rec: &Recording,
    angle: f64,
    split: Split,
) -> Result<[Take; 2]> {
    let body_dir = rec.derived.join("body_pose");
    let obj_dir = rec.derived.join("3d_objects");
    let n = count_frames(&body_dir, "frame_", ".json", 0)?;
    if n == 0 {
        return Err(bad(&body_dir, "holds no frame_N.json files"));
    }
    let rgb_meta_path = rec.rgbd.join("rgb").join("metadata.csv");
    let rgb_meta = read_metadata(&rgb_meta_path)?;
    let fps = metadata_number(&rgb_meta, "fps", &rgb_meta_path)?;
    let step = fps / layout.fps;
    if step < 1.0 || (step - step.round()).abs() > 1e-9 {
        return Err(bad(
            &rgb_meta_path,
            format!(
                "fps {fps} is not a whole multiple of the layout's {} fps",
                layout.fps
            ),
        ));
    }
    let step = step.round() as usize;
    let depth_meta_path = rec.rgbd.join("depth").join("metadata.csv");
    let depth_meta = read_metadata(&depth_meta_path)?;
    let per_chunk = metadata_number(&depth_meta, "framesPerChunk", &depth_meta_path)?;
    if per_chunk < 1.0 {
        return Err(bad(&depth_meta_path, "framesPerChunk must be ≥ 1"));
    }
    let per_chunk = per_chunk as usize;

    let gt: GroundTruth = read_json(&rec.gt)?;
    let nc = layout.num_classes();
    let right_labels = expand_labels(&gt.right_hand, n, nc, &rec.gt, "right_hand")?;
    let left_labels = expand_labels(&gt.left_hand, n, nc, &rec.gt, "left_hand")?;

    let classes = layout.objects.classes();
    let frames: Vec<usize> = (0..n).step_by(step).collect();
    let mut needed: Vec<String> = layout.node_names[..layout.num_joints].to_vec();
    needed.extend(needed.clone().iter().map(|j| mirror_name(j)));
    needed.sort();
    needed.dedup();

    let mut raw_objects: Vec<Vec<Object3d>> = Vec::with_capacity(frames.len());
    let mut lifted: Vec<LiftedFrame> = Vec::with_capacity(frames.len());
    for &i in &frames {
        let body_path = body_dir.join(format!("frame_{i}.json"));
        let people: Vec<BTreeMap<String, Keypoint>> = read_json(&body_path)?;
        let person = people.iter().max_by(|a, b| {
            let s = |p: &BTreeMap<String, Keypoint>| p.values().map(|k| k.confidence).sum::<f64>();
            s(a).total_cmp(&s(b))
        });
        let depth_path = rec
            .rgbd
            .join("depth")
            .join(format!("chunk_{}", i / per_chunk))
            .join(format!("frame_{i}.png"));
        let depth = DepthImage::read(&depth_path)?;
        let mut joints = BTreeMap::new();
        if let Some(person) = person {
            for name in &needed {
                let Some(kp) = person.get(name) else { continue };
                if kp.confidence <= 0.0 {
                    continue;
                }
                if let Some(d) = depth.sample(kp.x, kp.y) {
                    let p = back_project(kp.x, kp.y, d, depth.width, depth.height, angle);
                    joints.insert(name.clone(), (p, kp.confidence as f32));
                }
            }
        }
        lifted.push(LiftedFrame {
            joints,
            objects: Vec::new(),
        });
        let obj_path = obj_dir.join(format!("frame_{i}.json"));
        let objs: Vec<Object3d> = read_json(&obj_path)?;
        raw_objects.push(objs);
    }

    // Instance choice: the longest-present instance per class (see the module docs).
    let mut presence: Vec<BTreeMap<String, usize>> = vec![BTreeMap::new(); classes.len()];
    for objs in &raw_objects {
        let mut seen: Vec<Vec<&str>> = vec![Vec::new(); classes.len()];
        for o in objs {
            if let Some(k) = classes.iter().position(|c| *c == o.class_name) {
                if !seen[k].contains(&o.instance_name.as_str()) {
                    seen[k].push(&o.instance_name);
                    *presence[k].entry(o.instance_name.clone()).or_default() += 1;
                }
            }
        }
    }
    let preferred: Vec<Option<String>> = presence
        .iter()
        .map(|m| {
            // BTreeMap iterates names in order, so max_by_key's last-max rule needs reversal.
            m.iter()
                .rev()
                .max_by_key(|(_, &c)| c)
                .map(|(n, _)| n.clone())
        })
        .collect();
    let mut skipped = 0usize;
    for (lf, objs) in lifted.iter_mut().zip(&raw_objects) {
        for (k, class) in classes.iter().enumerate() {
            let mut cands: Vec<&Object3d> =
                objs.iter().filter(|o| o.class_name == *class).collect();
            if cands.is_empty() {
                continue;
            }
            let chosen = match preferred[k]
                .as_ref()
                .and_then(|p| cands.iter().find(|o| &o.instance_name == p))
            {
                Some(o) => *o,
                None => {
                    cands.sort_by(|a, b| {
                        b.certainty
                            .total_cmp(&a.certainty)
                            .then(a.instance_name.cmp(&b.instance_name))
                    });
                    cands[0]
                }
            };
            lf.objects.push((k, chosen.clone()));
        }
        skipped += objs
            .iter()
            .filter(|o| {
                !classes.contains(&o.class_name)
                    && o.class_name != "LeftHand"
                    && o.class_name != "RightHand"
            })
            .count();
    }
    if skipped > 0 {
        tracing::warn!(take = %rec.name(), skipped, "3d_objects with unknown class names skipped");
    }

    let mut takes = Vec::with_capacity(2);
    for (hand, mirrored, labels) in [
        ("right", false, &right_labels),
        ("left", true, &left_labels),
    ] {
        let mut take = Take {
            name: format!("{}_{}", rec.name(), &hand[..1]),
            layout: layout.name.clone(),
            split: Some(split),
            subject: Some(rec.subject_dir.clone()),
            ..Default::default()
        };
        let meta = &mut take.meta;
        meta.insert("format".into(), "kit".into());
        meta.insert("source".into(), rec.derived.display().to_string());
        meta.insert("task".into(), rec.task_dir.clone());
        meta.insert("take".into(), rec.take.to_string());
        meta.insert("hand".into(), hand.into());
        meta.insert(
            "mirrored".into(),
            if mirrored {
                MIRROR_NOTE.into()
            } else {
                "false".into()
            },
        );
        meta.insert("source_fps".into(), fps.to_string());
        meta.insert("fps".into(), layout.fps.to_string());
        meta.insert("frame_step".into(), step.to_string());
        meta.insert("camera_tilt_deg".into(), angle.to_string());
        meta.insert("recording_number".into(), rec.number().to_string());
        let sx = if mirrored { -1.0 } else { 1.0 };
        for (j, (&src_frame, lf)) in frames.iter().zip(&lifted).enumerate() {
            let hdr = header(j, layout.fps, FRAME_ID);
            let mut sk = Skeleton {
                header: hdr.clone(),
                joint_names: layout.node_names[..layout.num_joints].to_vec(),
                ..Default::default()
            };
            for slot in &layout.node_names[..layout.num_joints] {
                let source = if mirrored {
                    mirror_name(slot)
                } else {
                    slot.clone()
                };
                match lf.joints.get(&source) {
                    Some((p, c)) => {
                        sk.positions.push(Point {
                            x: sx * p[0],
                            y: p[1],
                            z: p[2],
                        });
                        sk.confidence.push(*c);
                    }
                    None => {
                        sk.positions.push(Point::default());
                        sk.confidence.push(0.0);
                    }
                }
            }
            let mut objects = Objects {
                header: hdr,
                objects: Vec::new(),
            };
            for (k, o) in &lf.objects {
                let b = o.bounding_box;
                let instance_id = o
                    .instance_name
                    .rsplit('_')
                    .next()
                    .and_then(|s| s.parse::<i32>().ok())
                    .unwrap_or(*k as i32);
                objects.objects.push(Object {
                    label: classes[*k].clone(),
                    instance_id,
                    center: Point {
                        x: sx * (b.x0 + b.x1) / 2.0,
                        y: (b.y0 + b.y1) / 2.0,
                        z: (b.z0 + b.z1) / 2.0,
                    },
                    corners: Vec::new(),
                    confidence: o.certainty as f32,
                });
            }
            let l = labels[src_frame];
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
            take.objects.push(objects);
        }
        takes.push(take);
    }
    tracing::debug!(take = %rec.name(), frames = frames.len(), fps, "imported KIT recording");
    let mut it = takes.into_iter();
    match (it.next(), it.next()) {
        (Some(r), Some(l)) => Ok([r, l]),
        _ => Err(Error::Other(
            "internal: KIT import built fewer than two takes".into(),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folder_numbers() {
        assert_eq!(folder_number("subject_6", "subject"), Some(6));
        assert_eq!(folder_number("task_7_w_free_hard_drive", "task"), Some(7));
        assert_eq!(folder_number("take_10", "take"), Some(10));
        assert_eq!(folder_number("takes", "take"), None);
    }

    #[test]
    fn mirror_names() {
        assert_eq!(mirror_name("RShoulder"), "LShoulder");
        assert_eq!(mirror_name("LEar"), "REar");
        assert_eq!(mirror_name("Nose"), "Nose");
        assert_eq!(mirror_name("MidHip"), "MidHip");
    }

    #[test]
    fn labels_end_exclusive_and_off_by_one() {
        let p = Path::new("gt.json");
        // Manual example: hold from 500 in a 1015-frame take (scaled down: 5 of 10).
        let l = expand_labels(
            &[Some(0), Some(0), Some(5), Some(5), Some(10)],
            10,
            14,
            p,
            "r",
        )
        .unwrap();
        assert_eq!(l, [0, 0, 0, 0, 0, 5, 5, 5, 5, 5]);
        // Last key frame = frame count − 1: the last label covers the final frame too.
        let l = expand_labels(&[Some(0), Some(2), Some(3)], 4, 14, p, "r").unwrap();
        assert_eq!(l, [2, 2, 2, 2]);
        // null → −1; trailing frames past the count are dropped.
        let l = expand_labels(&[Some(0), None, Some(2), Some(1), Some(6)], 4, 14, p, "r").unwrap();
        assert_eq!(l, [-1, -1, 1, 1]);
        assert!(expand_labels(&[Some(0), Some(0)], 4, 14, p, "r").is_err());
        assert!(expand_labels(&[Some(0), Some(99), Some(4)], 4, 14, p, "r").is_err());
        assert!(expand_labels(&[Some(3), Some(1), Some(1)], 4, 14, p, "r").is_err());
    }

    #[test]
    fn back_projection_geometry() {
        // Image centre, no tilt: straight ahead.
        let p = back_project(320.0, 240.0, 1000.0, 640, 480, 0.0);
        assert!(p[0].abs() < 1e-9 && p[1].abs() < 1e-9 && (p[2] + 1000.0).abs() < 1e-9);
        // The right image edge is half the horizontal FOV off axis.
        let p = back_project(640.0, 240.0, 1000.0, 640, 480, 0.0);
        assert!((p[0] / -p[2] - 27f64.to_radians().tan()).abs() < 1e-9);
        // Tilt compensation: a forward-tilted camera's axis points down by the tilt angle.
        let p = back_project(320.0, 240.0, 1000.0, 640, 480, 19.0);
        assert!((p[1] / p[2].abs() + 19f64.to_radians().tan()).abs() < 1e-9);
        let norm = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        assert!((norm - 1000.0).abs() < 1e-9);
    }
}
