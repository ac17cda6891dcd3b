//! Dataset importers on fixtures laid out as the real downloads unpack.

mod common;

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use owas::data::import::{import_all, Format, ImportOptions};
use owas::data::{Split, Take};
use owas::msg::Point;

fn fixtures() -> PathBuf {
    common::root().join("tests/fixtures/datasets")
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), &to).unwrap();
        }
    }
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn close(a: Point, b: [f64; 3], tol: f64) -> bool {
    (a.x - b[0]).abs() < tol && (a.y - b[1]).abs() < tol && (a.z - b[2]).abs() < tol
}

fn by_name<'a>(takes: &'a [Take], name: &str) -> &'a Take {
    takes.iter().find(|t| t.name == name).unwrap_or_else(|| {
        panic!(
            "no take {name} in {:?}",
            takes.iter().map(|t| &t.name).collect::<Vec<_>>()
        )
    })
}

fn label_ids(t: &Take) -> Vec<i32> {
    t.labels.iter().map(|l| l.label_id).collect()
}

// ---------------------------------------------------------------------------------------
// gcn-hau

#[test]
fn gcn_hau_test_json_becomes_messages() {
    let dir = fixtures().join("gcn_hau/generated_data/subject_1");
    let takes = import_all(Format::GcnHau, &dir, &ImportOptions::default()).unwrap();
    assert_eq!(takes.len(), 2);
    for (name, labels) in [("s1ts1tk0r", vec![0, 1, 1]), ("s1ts1tk0l", vec![0, 0, 0])] {
        let t = by_name(&takes, name);
        let file = json(&dir.join(format!("{name}.json")));
        let nodes = file["nodes"].as_array().unwrap();
        assert_eq!(t.layout, "bimacs");
        assert_eq!(t.split, Some(Split::Test));
        assert_eq!(t.subject.as_deref(), Some("subject_1"));
        assert_eq!(t.skeletons.len(), nodes.len());
        assert_eq!(t.objects.len(), nodes.len());
        assert_eq!(label_ids(t), labels);
        for (i, frame) in nodes.iter().enumerate() {
            let node = |j: usize| -> Vec<f64> {
                frame[j]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect()
            };
            // 15 fps stamps, shared by the three topics of a frame.
            let ns = (i as f64 * 1e9 / 15.0).round() as i64;
            assert_eq!(t.skeletons[i].header.stamp.to_nanos(), ns);
            assert_eq!(t.objects[i].header.stamp, t.skeletons[i].header.stamp);
            assert_eq!(t.labels[i].stamp, t.skeletons[i].header.stamp);
            let sk = &t.skeletons[i];
            assert_eq!(sk.positions.len(), 12);
            assert_eq!(sk.joint_names[2], "RShoulder");
            for j in 0..12 {
                let n = node(j);
                assert!(close(sk.positions[j], [n[0], n[1], n[2]], 1e-9));
                assert!((sk.confidence[j] as f64 - n[3]).abs() < 1e-6);
            }
            // Object nodes with any non-zero coordinate are objects; all-zero ones are absent.
            let expected: Vec<usize> = (12..26)
                .filter(|&j| node(j)[..3].iter().any(|&v| v != 0.0))
                .collect();
            let got = &t.objects[i].objects;
            assert_eq!(got.len(), expected.len());
            for (o, &j) in got.iter().zip(&expected) {
                assert_eq!(o.label, owas::layout::BIMACS_OBJECTS[j - 12]);
                let n = node(j);
                assert!(close(o.center, [n[0], n[1], n[2]], 1e-9));
            }
        }
        assert_eq!(
            t.labels[1].label_name,
            if name.ends_with('r') {
                "approach"
            } else {
                "idle"
            }
        );
    }
    // The fixture's first frame has a bowl at x = 0 (still present) and a whisk.
    let r = by_name(&takes, "s1ts1tk0r");
    let names: Vec<&str> = r.objects[0]
        .objects
        .iter()
        .map(|o| o.label.as_str())
        .collect();
    assert_eq!(names, ["bowl", "whisk"]);
}

#[test]
fn gcn_hau_npz_windows_and_splits() {
    let dir = fixtures().join("gcn_hau/generated_data/frameseg_120_10_1");
    let takes = import_all(Format::GcnHau, &dir, &ImportOptions::default()).unwrap();
    assert_eq!(takes.len(), 4);
    let train = by_name(&takes, "frameseg_120_10_1_train_00001");
    assert_eq!(train.split, Some(Split::Train));
    assert_eq!(
        by_name(&takes, "frameseg_120_10_1_val_00000").split,
        Some(Split::Val)
    );
    let arrays = Tensor::read_npz_by_name(dir.join("train.npz"), &["data", "label"]).unwrap();
    let data = arrays[0].get(1).unwrap(); // (T, V, C)
    let label: Vec<i64> = arrays[1].get(1).unwrap().to_vec1().unwrap();
    assert_eq!(train.skeletons.len(), 120);
    assert_eq!(
        label_ids(train),
        label.iter().map(|&l| l as i32).collect::<Vec<_>>()
    );
    let frame: Vec<Vec<f32>> = data.get(7).unwrap().to_vec2().unwrap();
    for (j, n) in frame.iter().take(12).enumerate() {
        assert!(close(
            train.skeletons[7].positions[j],
            [n[0] as f64, n[1] as f64, n[2] as f64],
            1e-4
        ));
    }
}

#[test]
fn gcn_hau_npz_in_feeder_order_matches() {
    // The feeder also stores (N, C, T, V, M); it must give the same takes.
    let src = fixtures().join("gcn_hau/generated_data/frameseg_120_10_1/val.npz");
    let arrays = Tensor::read_npz_by_name(&src, &["data", "label"]).unwrap();
    let five = arrays[0]
        .permute((0, 3, 1, 2))
        .unwrap()
        .narrow(1, 0, 3)
        .unwrap()
        .unsqueeze(4)
        .unwrap();
    let five = Tensor::cat(&[&five, &five.zeros_like().unwrap()], 4).unwrap(); // M = 2 people
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("frameseg").join("val.npz");
    std::fs::create_dir_all(out.parent().unwrap()).unwrap();
    Tensor::write_npz(&[("data", &five), ("label", &arrays[1])], &out).unwrap();
    let a = import_all(Format::GcnHau, &src, &ImportOptions::default()).unwrap();
    let b = import_all(Format::GcnHau, &out, &ImportOptions::default()).unwrap();
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.labels, y.labels);
        for (s, t) in x.skeletons.iter().zip(&y.skeletons) {
            assert_eq!(s.positions, t.positions);
        }
        // With C = 3 there is no confidence channel: present joints get 1.
        assert!(y.skeletons[0]
            .confidence
            .iter()
            .all(|&c| c == 0.0 || c == 1.0));
    }
}

fn gcn_err(name: &str, content: &[u8]) -> String {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join(name);
    std::fs::write(&p, content).unwrap();
    let e = import_all(Format::GcnHau, &p, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains(name), "error does not name the file: {e}");
    e
}

#[test]
fn gcn_hau_bad_input_is_a_clear_error() {
    let e = gcn_err("s1ts1tk0r.json", br#"{"nodes": [[[1, 2, 3, 1]"#);
    assert!(e.contains("malformed JSON"), "{e}");
    let node = "[1.0, 2.0, 3.0, 0.5]";
    let frame = |v: usize| format!("[{}]", vec![node; v].join(","));
    let e = gcn_err(
        "a.json",
        format!(r#"{{"nodes": [{}], "label": [0]}}"#, frame(25)).as_bytes(),
    );
    assert!(e.contains("25 nodes, expected 26"), "{e}");
    let e = gcn_err(
        "b.json",
        format!(r#"{{"nodes": [{}], "label": [0, 1]}}"#, frame(26)).as_bytes(),
    );
    assert!(e.contains("`label` has 2 entries"), "{e}");
    let e = gcn_err(
        "c.json",
        format!(r#"{{"nodes": [{}], "label": [14]}}"#, frame(26)).as_bytes(),
    );
    assert!(e.contains("label 14"), "{e}");
    let e = gcn_err(
        "d.json",
        format!(r#"{{"label": [0], "nodes": [{}]}}"#, "[[1.0]]").as_bytes(),
    );
    assert!(e.contains("channels"), "{e}");

    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("train.npz");
    let data = Tensor::zeros((2, 8, 25, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
    let label = Tensor::zeros((2, 8), candle_core::DType::I64, &Device::Cpu).unwrap();
    Tensor::write_npz(&[("data", &data), ("label", &label)], &p).unwrap();
    let e = import_all(Format::GcnHau, &p, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("train.npz") && e.contains("[2, 8, 25, 4]"),
        "{e}"
    );
    let data = Tensor::zeros((2, 8, 26, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
    let label = Tensor::zeros((2, 7), candle_core::DType::I64, &Device::Cpu).unwrap();
    Tensor::write_npz(&[("data", &data), ("label", &label)], &p).unwrap();
    let e = import_all(Format::GcnHau, &p, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("`label` has shape [2, 7]"), "{e}");
    Tensor::write_npz(&[("data", &data)], &p).unwrap();
    let e = import_all(Format::GcnHau, &p, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("train.npz") && e.contains("label"), "{e}");
    std::fs::write(&p, b"not a zip").unwrap();
    let e = import_all(Format::GcnHau, &p, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("train.npz"), "{e}");

    let missing = tmp.path().join("nowhere");
    let e = import_all(Format::GcnHau, &missing, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("nowhere") && e.contains("does not exist"), "{e}");
}

// ---------------------------------------------------------------------------------------
// kit

/// KIT's back-projection, written out from the format notes: FOV 54°×45°, z = −depth,
/// then a rotation about X by −tilt.
fn kit_point(u: f64, v: f64, d: f64, tilt_deg: f64) -> [f64; 3] {
    let fx = 640.0 / (2.0 * 27f64.to_radians().tan());
    let fy = 480.0 / (2.0 * 22.5f64.to_radians().tan());
    let (x, y, z) = ((u - 320.0) * d / fx, -(v - 240.0) * d / fy, -d);
    let t = -tilt_deg.to_radians();
    [x, y * t.cos() - z * t.sin(), y * t.sin() + z * t.cos()]
}

/// Depth of the fixture images (see tests/fixtures/datasets/make_depth.py).
fn fixture_depth(u: f64, v: f64) -> f64 {
    1000.0 + u + 2.0 * v
}

fn kit_root() -> PathBuf {
    fixtures().join("bimacs")
}

fn body(frame: usize) -> serde_json::Value {
    json(&kit_root().join(format!(
        "bimacs_derived_data/subject_1/task_1_k_cooking/take_0/body_pose/frame_{frame}.json"
    )))[0]
        .clone()
}

fn boxes(root: &Path, frame: usize) -> Vec<serde_json::Value> {
    json(&root.join(format!(
        "bimacs_derived_data/subject_1/task_1_k_cooking/take_0/3d_objects/frame_{frame}.json"
    )))
    .as_array()
    .unwrap()
    .clone()
}

#[test]
fn kit_lifts_body_and_mirrors_the_left_hand() {
    let takes = import_all(Format::Kit, &kit_root(), &ImportOptions::default()).unwrap();
    assert_eq!(takes.len(), 2);
    let r = by_name(&takes, "subject_1_task_1_k_cooking_take_0_r");
    let l = by_name(&takes, "subject_1_task_1_k_cooking_take_0_l");
    for t in [r, l] {
        assert_eq!(t.layout, "bimacs");
        assert_eq!(
            t.split,
            Some(Split::Test),
            "subject 1 is the default test subject"
        );
        // 30 fps source → 15 fps: frames 0 and 2.
        assert_eq!(t.skeletons.len(), 2);
        assert_eq!(t.skeletons[1].header.stamp.to_nanos(), 66_666_667);
    }
    // Ground truth right [0,0,1,1,3]: idle on frame 0, approach on 1..2; left idle.
    assert_eq!(label_ids(r), [0, 1]);
    assert_eq!(label_ids(l), [0, 0]);
    // Recording 0 of subject 1 uses cam_norm key 90: tilt 18°.
    let tilt = 18.0;
    for (out, src) in [(0usize, 0usize), (1, 2)] {
        let kp = body(src);
        for (j, name) in owas::layout::BIMACS_JOINTS.iter().enumerate() {
            let k = &kp[*name];
            let (u, v) = (k["x"].as_f64().unwrap(), k["y"].as_f64().unwrap());
            let sk = &r.skeletons[out];
            if *name == "LEar" {
                // The fixture depth has a hole at the left ear: no reading, missing joint.
                assert_eq!(sk.confidence[j], 0.0);
                assert_eq!(sk.positions[j], Point::default());
                continue;
            }
            let want = kit_point(u, v, fixture_depth(u, v), tilt);
            assert!(
                close(sk.positions[j], want, 1e-6),
                "{name} frame {src}: {:?} vs {want:?}",
                sk.positions[j]
            );
            assert!((sk.confidence[j] as f64 - k["confidence"].as_f64().unwrap()).abs() < 1e-6);
        }
        // Left take: the mirror image, left joints in the right slots, x negated.
        let sk = &l.skeletons[out];
        for (slot, src_name) in [
            ("RShoulder", "LShoulder"),
            ("RWrist", "LWrist"),
            ("LHip", "RHip"),
            ("Nose", "Nose"),
        ] {
            let j = owas::layout::BIMACS_JOINTS
                .iter()
                .position(|n| *n == slot)
                .unwrap();
            let k = &kp[src_name];
            let (u, v) = (k["x"].as_f64().unwrap(), k["y"].as_f64().unwrap());
            let p = kit_point(u, v, fixture_depth(u, v), tilt);
            assert!(
                close(sk.positions[j], [-p[0], p[1], p[2]], 1e-6),
                "{slot} ← {src_name}"
            );
        }
        let rear = owas::layout::BIMACS_JOINTS
            .iter()
            .position(|n| *n == "REar")
            .unwrap();
        assert_eq!(
            sk.confidence[rear], 0.0,
            "REar slot of the mirror holds the missing LEar"
        );
    }
    // Objects: box centres keyed on class_name, hands left out; mirrored for the left take.
    for (out, src) in [(0usize, 0usize), (1, 2)] {
        let want: Vec<(String, [f64; 3])> = boxes(&kit_root(), src)
            .iter()
            .filter(|o| !o["class_name"].as_str().unwrap().ends_with("Hand"))
            .map(|o| {
                let b = &o["bounding_box"];
                let c = |a: &str| {
                    (b[format!("{a}0")].as_f64().unwrap() + b[format!("{a}1")].as_f64().unwrap())
                        / 2.0
                };
                (
                    o["class_name"].as_str().unwrap().to_string(),
                    [c("x"), c("y"), c("z")],
                )
            })
            .collect();
        let got = &r.objects[out].objects;
        assert_eq!(got.len(), want.len());
        for (name, c) in &want {
            let o = got.iter().find(|o| &o.label == name).unwrap();
            assert!(close(o.center, *c, 1e-9));
            let m = l.objects[out]
                .objects
                .iter()
                .find(|o| &o.label == name)
                .unwrap();
            assert!(close(m.center, [-c[0], c[1], c[2]], 1e-9));
        }
    }
}

fn kit_copy() -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    copy_dir(&kit_root(), tmp.path());
    tmp
}

const TAKE: &str = "subject_1/task_1_k_cooking/take_0";

#[test]
fn kit_15_fps_takes_keep_every_frame() {
    let tmp = kit_copy();
    let meta = tmp
        .path()
        .join("bimacs_rgbd_data")
        .join(TAKE)
        .join("rgb/metadata.csv");
    let text = std::fs::read_to_string(&meta)
        .unwrap()
        .replace("fps,unsigned int,30", "fps,unsigned int,15");
    std::fs::write(&meta, text).unwrap();
    let takes = import_all(Format::Kit, tmp.path(), &ImportOptions::default()).unwrap();
    let r = by_name(&takes, "subject_1_task_1_k_cooking_take_0_r");
    assert_eq!(r.skeletons.len(), 3);
    assert_eq!(label_ids(r), [0, 1, 1]);
    // 25 fps is not a whole multiple of 15.
    let text = std::fs::read_to_string(&meta)
        .unwrap()
        .replace("fps,unsigned int,15", "fps,unsigned int,25");
    std::fs::write(&meta, text).unwrap();
    let e = import_all(Format::Kit, tmp.path(), &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("metadata.csv") && e.contains("25"), "{e}");
}

#[test]
fn kit_split_options() {
    let opts = ImportOptions {
        test_subject: Some(2),
        val_take: Some(0),
        ..Default::default()
    };
    let takes = import_all(Format::Kit, &kit_root(), &opts).unwrap();
    assert!(takes.iter().all(|t| t.split == Some(Split::Val)));
    let opts = ImportOptions {
        test_subject: Some(2),
        val_take: Some(3),
        ..Default::default()
    };
    let takes = import_all(Format::Kit, &kit_root(), &opts).unwrap();
    assert!(takes.iter().all(|t| t.split == Some(Split::Train)));
}

#[test]
fn kit_picks_the_longest_present_instance() {
    let tmp = kit_copy();
    let meta = tmp
        .path()
        .join("bimacs_rgbd_data")
        .join(TAKE)
        .join("rgb/metadata.csv");
    let text = std::fs::read_to_string(&meta)
        .unwrap()
        .replace(",30", ",15");
    std::fs::write(&meta, text).unwrap();
    let bowl = |name: &str, cert: f64, x: f64| {
        serde_json::json!({
            "bounding_box": {"x0": x, "x1": x + 100.0, "y0": -800.0, "y1": -700.0, "z0": -1200.0, "z1": -1100.0},
            "past_bounding_box": {"x0": x, "x1": x + 100.0, "y0": -800.0, "y1": -700.0, "z0": -1200.0, "z1": -1100.0},
            "certainty": cert, "class_index": 0, "class_name": "bowl", "colour": [0, 255, 0],
            "instance_name": name
        })
    };
    // bowl_1 is in frames 0 and 1; bowl_7 (more certain) only in frame 0; frame 2 has two others.
    let frames = [
        vec![bowl("bowl_1", 0.5, 0.0), bowl("bowl_7", 0.99, 300.0)],
        vec![bowl("bowl_1", 0.5, 10.0)],
        vec![bowl("bowl_8", 0.6, 500.0), bowl("bowl_9", 0.9, 700.0)],
    ];
    for (i, f) in frames.iter().enumerate() {
        let p = tmp
            .path()
            .join("bimacs_derived_data")
            .join(TAKE)
            .join(format!("3d_objects/frame_{i}.json"));
        std::fs::write(p, serde_json::to_string(f).unwrap()).unwrap();
    }
    let takes = import_all(Format::Kit, tmp.path(), &ImportOptions::default()).unwrap();
    let r = by_name(&takes, "subject_1_task_1_k_cooking_take_0_r");
    let centre_x: Vec<f64> = r
        .objects
        .iter()
        .map(|o| {
            assert_eq!(o.objects.len(), 1);
            o.objects[0].center.x
        })
        .collect();
    assert_eq!(centre_x, [50.0, 60.0, 750.0]);
    assert_eq!(r.objects[2].objects[0].instance_id, 9);
}

#[test]
fn kit_missing_depth_says_what_is_missing() {
    // No RGB-D folder at all.
    let tmp = kit_copy();
    std::fs::remove_dir_all(tmp.path().join("bimacs_rgbd_data")).unwrap();
    let e = import_all(Format::Kit, tmp.path(), &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("bimacs_rgbd_data") && e.contains("--rgbd") && e.contains("depth"),
        "{e}"
    );
    // The RGB-D folder given explicitly, but one depth image is missing.
    let rgbd = tempfile::tempdir().unwrap();
    copy_dir(&kit_root().join("bimacs_rgbd_data"), rgbd.path());
    std::fs::remove_file(rgbd.path().join(TAKE).join("depth/chunk_0/frame_2.png")).unwrap();
    let opts = ImportOptions {
        rgbd: Some(rgbd.path().to_path_buf()),
        ..Default::default()
    };
    let e = import_all(Format::Kit, tmp.path(), &opts)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("chunk_0/frame_2.png") && e.contains("depth"),
        "{e}"
    );
}

#[test]
fn kit_bad_files_are_named() {
    let tmp = kit_copy();
    let gt = tmp
        .path()
        .join("bimacs_rgbd_data_ground_truth")
        .join(format!("{TAKE}.json"));
    std::fs::write(
        &gt,
        r#"{"right_hand": [0, 0, null], "left_hand": [0, 0, 3]}"#,
    )
    .unwrap();
    let e = import_all(Format::Kit, tmp.path(), &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("take_0.json") && e.contains("right_hand"), "{e}");
    std::fs::write(&gt, r#"{"right_hand": [0, 0, 3], "left_hand": "#).unwrap();
    let e = import_all(Format::Kit, tmp.path(), &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("take_0.json") && e.contains("malformed JSON"),
        "{e}"
    );
    std::fs::write(&gt, r#"{"right_hand": [0, 0, 3], "left_hand": [0, 0, 3]}"#).unwrap();
    let body = tmp
        .path()
        .join("bimacs_derived_data")
        .join(TAKE)
        .join("body_pose/frame_1.json");
    std::fs::remove_file(&body).unwrap();
    let e = import_all(Format::Kit, tmp.path(), &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("frame_1.json") && e.contains("missing"), "{e}");
    let _ = std::fs::write(&body, "[]");
    let obj = tmp
        .path()
        .join("bimacs_derived_data")
        .join(TAKE)
        .join("3d_objects/frame_2.json");
    std::fs::write(&obj, r#"[{"bounding_box": {"x0": 1}}]"#).unwrap();
    let e = import_all(Format::Kit, tmp.path(), &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("3d_objects/frame_2.json") && e.contains("malformed JSON"),
        "{e}"
    );
    std::fs::remove_file(tmp.path().join("bimacs_rgbd_data_cam_norm.json")).unwrap();
    let e = import_all(Format::Kit, tmp.path(), &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("bimacs_rgbd_data_cam_norm.json"), "{e}");
}

// ---------------------------------------------------------------------------------------
// h2o

fn h2o_root() -> PathBuf {
    fixtures().join("h2o")
}

fn numbers(path: &Path) -> Vec<f64> {
    std::fs::read_to_string(path)
        .unwrap()
        .split_whitespace()
        .map(|t| t.parse().unwrap())
        .collect()
}

#[test]
fn h2o_hands_box_corners_labels_split() {
    let takes = import_all(Format::H2o, &h2o_root(), &ImportOptions::default()).unwrap();
    assert_eq!(takes.len(), 1);
    let t = &takes[0];
    assert_eq!(t.name, "subject1_h1_0");
    assert_eq!(t.layout, "h2o");
    assert_eq!(t.split, Some(Split::Train));
    assert_eq!(t.subject.as_deref(), Some("subject1"));
    assert_eq!(t.skeletons.len(), 3);
    assert_eq!(t.skeletons[1].header.stamp.to_nanos(), 33_333_333);
    assert_eq!(label_ids(t), [0, 16, 16]);
    assert_eq!(t.labels[1].label_name, "place cappuccino");
    let cam = h2o_root().join("subject1/h1/0/cam4");
    for i in 0..3 {
        let hp = numbers(&cam.join(format!("hand_pose/{i:06}.txt")));
        let sk = &t.skeletons[i];
        assert_eq!(sk.positions.len(), 42);
        assert_eq!(sk.joint_names[0], "LWrist");
        assert_eq!(sk.joint_names[21], "RWrist");
        for j in 0..21 {
            assert!(close(
                sk.positions[j],
                [hp[1 + 3 * j], hp[2 + 3 * j], hp[3 + 3 * j]],
                1e-12
            ));
            assert!(close(
                sk.positions[21 + j],
                [hp[65 + 3 * j], hp[66 + 3 * j], hp[67 + 3 * j]],
                1e-12
            ));
        }
        let op = numbers(&cam.join(format!("obj_pose/{i:06}.txt")));
        let objs = &t.objects[i].objects;
        assert_eq!(objs.len(), 1);
        assert_eq!(objs[0].label, "cappuccino"); // class 8
        assert!(close(objs[0].center, [op[1], op[2], op[3]], 1e-12));
        // Corner k sits at bits ((k>>2)&1, (k>>1)&1, k&1) of the (axis-aligned) fixture box:
        // corners that differ in one bit differ along exactly one axis, and opposite
        // corners are the box diagonal through the centre.
        let c = &objs[0].corners;
        assert_eq!(c.len(), 8);
        for a in 0..8usize {
            for b in (a + 1)..8 {
                let d = [c[a].x - c[b].x, c[a].y - c[b].y, c[a].z - c[b].z];
                let axes = d.iter().filter(|v| v.abs() > 1e-9).count();
                assert_eq!(axes, (a ^ b).count_ones() as usize, "corners {a},{b}");
            }
            let o = &c[7 - a];
            let mid = [
                (c[a].x + o.x) / 2.0,
                (c[a].y + o.y) / 2.0,
                (c[a].z + o.z) / 2.0,
            ];
            assert!(close(objs[0].center, mid, 1e-9));
        }
        // Which axis each bit moves along is the same for all three bits' edges.
        let axis = |a: usize, b: usize| {
            let d = [c[a].x - c[b].x, c[a].y - c[b].y, c[a].z - c[b].z];
            d.iter().position(|v| v.abs() > 1e-9).unwrap()
        };
        for bit in [1usize, 2, 4] {
            let ax: Vec<usize> = (0..8)
                .filter(|k| k & bit == 0)
                .map(|k| axis(k, k | bit))
                .collect();
            assert!(ax.iter().all(|&x| x == ax[0]));
        }
        // obj_pose point 1 is corner 0, point 3 is corner 3, point 4 is corner 2.
        assert!(close(c[0], [op[4], op[5], op[6]], 1e-12));
        assert!(close(c[3], [op[10], op[11], op[12]], 1e-12));
        assert!(close(c[2], [op[13], op[14], op[15]], 1e-12));
    }
}

fn h2o_copy() -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    copy_dir(&h2o_root(), tmp.path());
    tmp
}

#[test]
fn h2o_labels_from_split_segments_and_subject_rule() {
    let tmp = h2o_copy();
    std::fs::remove_dir_all(tmp.path().join("subject1/h1/0/cam4/action_label")).unwrap();
    // A take the split files do not list gets its split from the subject rule.
    copy_dir(
        &tmp.path().join("subject1/h1/0"),
        &tmp.path().join("subject3/k2/5"),
    );
    let takes = import_all(Format::H2o, tmp.path(), &ImportOptions::default()).unwrap();
    let t = by_name(&takes, "subject1_h1_0");
    assert_eq!(
        label_ids(t),
        [0, 16, 16],
        "segment 16 on frames 1..=2, background elsewhere"
    );
    let v = by_name(&takes, "subject3_k2_5");
    assert_eq!(v.split, Some(Split::Val));
    assert!(
        v.labels.is_empty(),
        "no per-frame labels and no segments: no ground truth"
    );
}

#[test]
fn h2o_world_frame_uses_cam_pose() {
    let opts = ImportOptions {
        h2o_world: true,
        ..Default::default()
    };
    let w = import_all(Format::H2o, &h2o_root(), &opts).unwrap();
    let c = import_all(Format::H2o, &h2o_root(), &ImportOptions::default()).unwrap();
    let cam = h2o_root().join("subject1/h1/0/cam4/cam_pose");
    for i in 0..3 {
        let m = numbers(&cam.join(format!("{i:06}.txt")));
        let p = c[0].skeletons[i].positions[5];
        let want = [
            m[0] * p.x + m[1] * p.y + m[2] * p.z + m[3],
            m[4] * p.x + m[5] * p.y + m[6] * p.z + m[7],
            m[8] * p.x + m[9] * p.y + m[10] * p.z + m[11],
        ];
        assert!(close(w[0].skeletons[i].positions[5], want, 1e-12));
    }
}

#[test]
fn h2o_bad_files_are_named() {
    let tmp = h2o_copy();
    let hp = tmp.path().join("subject1/h1/0/cam4/hand_pose/000001.txt");
    let mut v = numbers(&hp);
    v.pop();
    std::fs::write(
        &hp,
        v.iter()
            .map(|x| x.to_string())
            .collect::<Vec<_>>()
            .join(" "),
    )
    .unwrap();
    let e = import_all(Format::H2o, tmp.path(), &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("hand_pose/000001.txt") && e.contains("127 numbers"),
        "{e}"
    );
    std::fs::write(&hp, "1.0 abc").unwrap();
    let e = import_all(Format::H2o, tmp.path(), &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("000001.txt") && e.contains("`abc`"), "{e}");
    std::fs::copy(
        h2o_root().join("subject1/h1/0/cam4/hand_pose/000001.txt"),
        &hp,
    )
    .unwrap();
    std::fs::remove_file(tmp.path().join("subject1/h1/0/cam4/obj_pose/000002.txt")).unwrap();
    let e = import_all(Format::H2o, tmp.path(), &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("obj_pose") && e.contains("2 frames"), "{e}");
    let split = tmp.path().join("label_split/action_train.txt");
    std::fs::write(&split, "id path action_label start_act end_act start_frame end_frame\n1 subject1/h1/0 16 x 2 0 2\n").unwrap();
    let e = import_all(Format::H2o, tmp.path(), &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("action_train.txt") && e.contains("`x`"), "{e}");
}

// ---------------------------------------------------------------------------------------
// CLI: bags on disk

#[test]
fn cli_writes_one_bag_per_take() {
    let out = tempfile::tempdir().unwrap();
    let src = fixtures().join("gcn_hau/generated_data");
    let status = common::owas()
        .args(["import", "gcn-hau"])
        .arg(&src)
        .arg("--out")
        .arg(out.path())
        .env("OWAS_LOG", "warn")
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let takes = import_all(Format::GcnHau, &src, &ImportOptions::default()).unwrap();
    assert_eq!(takes.len(), 6);
    for t in &takes {
        let split = t.split.unwrap().as_str();
        let bag = out.path().join(split).join(format!("{}.mcap", t.name));
        let back = owas::bag::read_take(&bag).unwrap();
        assert_eq!(back.name, t.name);
        assert_eq!(back.split, t.split);
        assert_eq!(back.layout, "bimacs");
        assert_eq!(back.skeletons, t.skeletons);
        assert_eq!(back.objects, t.objects);
        assert_eq!(back.labels, t.labels);
    }
    // A bad source fails with the file named.
    let bad = common::owas()
        .args(["import", "h2o", "/nonexistent/h2o", "--out"])
        .arg(out.path())
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("/nonexistent/h2o"));
}

// ---------------------------------------------------------------------------------------
// The imported messages go through the one message → frame path without rejects.

#[test]
fn imported_takes_assemble_cleanly() {
    use owas::stream::{assemble_take, SyncConfig};
    let cases = [
        (Format::GcnHau, fixtures().join("gcn_hau/generated_data")),
        (Format::Kit, kit_root()),
        (Format::H2o, h2o_root()),
    ];
    for (format, src) in cases {
        for take in import_all(format, &src, &ImportOptions::default()).unwrap() {
            let layout = owas::Layout::by_name(&take.layout).unwrap();
            let a = assemble_take(&layout, &take, &SyncConfig::default()).unwrap();
            let r = &a.rejects;
            assert_eq!(a.num_frames(), take.skeletons.len(), "{}", take.name);
            assert_eq!(
                r.skeletons_rejected() + r.objects_rejected(),
                0,
                "{}: {r:?}",
                take.name
            );
            assert_eq!(
                r.unknown_object_labels + r.bad_corners + r.frames_unlabelled,
                0,
                "{}: {r:?}",
                take.name
            );
            let want: Vec<i64> = take.labels.iter().map(|l| l.label_id as i64).collect();
            assert_eq!(a.labels, want, "{}", take.name);
            // Every joint and object the importer emitted lands on its node.
            let v = layout.num_nodes();
            for (i, sk) in take.skeletons.iter().enumerate() {
                for (j, p) in sk.positions.iter().enumerate() {
                    let got = &a.coords[(i * v + j) * 3..(i * v + j) * 3 + 3];
                    let want = if sk.confidence[j] > 0.0 {
                        [p.x, p.y, p.z]
                    } else {
                        [0.0; 3]
                    };
                    for k in 0..3 {
                        assert!(
                            (got[k] as f64 - want[k]).abs() < 1e-3,
                            "{} frame {i} joint {j}",
                            take.name
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn cli_imports_kit_and_h2o_into_split_folders() {
    let cases = [
        (
            "kit",
            kit_root(),
            vec![
                "test/subject_1_task_1_k_cooking_take_0_r.mcap",
                "test/subject_1_task_1_k_cooking_take_0_l.mcap",
            ],
        ),
        ("h2o", h2o_root(), vec!["train/subject1_h1_0.mcap"]),
    ];
    for (format, src, bags) in cases {
        let out = tempfile::tempdir().unwrap();
        let run = common::owas()
            .args(["import", format])
            .arg(&src)
            .arg("--out")
            .arg(out.path())
            .env("OWAS_LOG", "warn")
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "{format}: {}",
            String::from_utf8_lossy(&run.stderr)
        );
        for bag in bags {
            let take = owas::bag::read_take(&out.path().join(bag)).unwrap();
            assert!(
                !take.skeletons.is_empty() && take.labels.len() == take.skeletons.len(),
                "{bag}"
            );
            assert_eq!(take.meta.get("format").map(String::as_str), Some(format));
        }
    }
    // --flat puts everything in OUT itself.
    let out = tempfile::tempdir().unwrap();
    let run = common::owas()
        .args(["import", "h2o", "--flat"])
        .arg(h2o_root())
        .arg("--out")
        .arg(out.path())
        .output()
        .unwrap();
    assert!(run.status.success());
    assert!(out.path().join("subject1_h1_0.mcap").is_file());
}
