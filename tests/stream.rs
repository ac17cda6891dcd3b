//! Behaviour of the online stream: frame assembly, validation counts, the windowed pipeline
//! and segments. The model is a fake whose outputs are simple functions of the input, so
//! every expectation below follows from the input by hand.

use owas::layout::Layout;
use owas::msg::{FrameLabel, Header, Object, Objects, Point, Skeleton, Time};
use owas::stream::{assemble_take, FrameAssembler, SyncConfig};

const MS: i64 = 1_000_000;

fn t(ms: i64) -> Time {
    Time::from_nanos(ms * MS)
}

fn header(ms: i64) -> Header {
    Header {
        stamp: t(ms),
        frame_id: "cam".into(),
    }
}

/// A skeleton whose joint j sits at (base + j, 2·base, −base).
fn skeleton(layout: &Layout, ms: i64, base: f64) -> Skeleton {
    let n = layout.num_joints;
    Skeleton {
        header: header(ms),
        joint_names: Vec::new(),
        positions: (0..n)
            .map(|j| Point {
                x: base + j as f64,
                y: 2.0 * base,
                z: -base,
            })
            .collect(),
        confidence: vec![1.0; n],
    }
}

fn object(label: &str, c: [f64; 3], confidence: f32) -> Object {
    Object {
        label: label.into(),
        instance_id: 0,
        center: Point {
            x: c[0],
            y: c[1],
            z: c[2],
        },
        corners: Vec::new(),
        confidence,
    }
}

fn objects(ms: i64, objs: Vec<Object>) -> Objects {
    Objects {
        header: header(ms),
        objects: objs,
    }
}

fn cfg() -> SyncConfig {
    SyncConfig {
        slop_ns: 10 * MS,
        max_wait_ns: 100 * MS,
        ..SyncConfig::default()
    }
}

fn check_sums(r: &owas::stream::RejectCounts) {
    assert_eq!(
        r.skeletons_in,
        r.frames_out + r.skeletons_rejected(),
        "{r:?}"
    );
    assert_eq!(
        r.objects_in,
        r.objects_paired + r.objects_skipped + r.objects_rejected(),
        "{r:?}"
    );
}

#[test]
fn pairs_nearest_objects_within_slop_and_zeros_otherwise() {
    let l = Layout::bimacs();
    let mut a = FrameAssembler::new(&l, &cfg()).unwrap();
    let mut frames = Vec::new();
    // Objects at 95 and 103 ms: 103 is nearer to the skeleton at 100.
    frames.extend(a.push_objects(&objects(95, vec![object("knife", [1.0, 1.0, 1.0], 0.9)])));
    frames.extend(a.push_skeleton(&skeleton(&l, 100, 10.0)));
    frames.extend(a.push_objects(&objects(103, vec![object("knife", [3.0, 3.0, 3.0], 0.9)])));
    // Skeleton at 200 ms: nearest objects at 215 ms is outside the 10 ms slop → zeros.
    frames.extend(a.push_skeleton(&skeleton(&l, 200, 20.0)));
    frames.extend(a.push_objects(&objects(215, vec![object("bowl", [5.0, 5.0, 5.0], 0.9)])));
    frames.extend(a.flush());
    assert_eq!(frames.len(), 2);
    assert_eq!(frames[0].stamp, t(100));
    assert_eq!(frames[0].nodes.len(), 26);
    assert_eq!(frames[0].nodes[0], [10.0, 20.0, -10.0]);
    assert_eq!(frames[0].nodes[11], [21.0, 20.0, -10.0]);
    assert_eq!(
        frames[0].nodes[12 + 1],
        [3.0, 3.0, 3.0],
        "knife is object node 1"
    );
    assert_eq!(frames[0].nodes[12], [0.0; 3], "bowl absent");
    assert!(frames[1].nodes[12..].iter().all(|n| *n == [0.0; 3]));
    let r = a.rejects();
    assert_eq!(r.frames_without_objects, 1);
    assert_eq!(r.objects_paired, 1);
    assert_eq!(
        r.objects_skipped, 2,
        "95 ms lost to 103 ms, 215 ms has no skeleton"
    );
    check_sums(r);
}

#[test]
fn arrival_order_does_not_change_frames() {
    let l = Layout::bimacs();
    let skels: Vec<Skeleton> = (0..6)
        .map(|i| skeleton(&l, 100 + 66 * i, i as f64))
        .collect();
    let objs: Vec<Objects> = (0..6)
        .map(|i| objects(102 + 66 * i, vec![object("cup", [i as f64, 0.0, 1.0], 0.8)]))
        .collect();
    let run = |order: &[(bool, usize)]| {
        let mut a = FrameAssembler::new(&l, &cfg()).unwrap();
        let mut out = Vec::new();
        for &(is_skel, i) in order {
            if is_skel {
                out.extend(a.push_skeleton(&skels[i]));
            } else {
                out.extend(a.push_objects(&objs[i]));
            }
        }
        out.extend(a.flush());
        (out, a.rejects().clone())
    };
    let skel_first: Vec<(bool, usize)> = (0..6).flat_map(|i| [(true, i), (false, i)]).collect();
    let obj_first: Vec<(bool, usize)> = (0..6).flat_map(|i| [(false, i), (true, i)]).collect();
    // Objects one frame late (lag 66 ms < max_wait − slop).
    let mut lagging = vec![(true, 0)];
    for i in 1..6 {
        lagging.push((true, i));
        lagging.push((false, i - 1));
    }
    lagging.push((false, 5));
    let (a, ra) = run(&skel_first);
    let (b, rb) = run(&obj_first);
    let (c, rc) = run(&lagging);
    assert_eq!(a.len(), 6);
    assert!(a
        .iter()
        .enumerate()
        .all(|(i, f)| f.nodes[12 + 7] == [i as f32, 0.0, 1.0]));
    assert_eq!(a, b);
    assert_eq!(a, c);
    assert_eq!(ra, rb);
    assert_eq!(ra, rc);
}

#[test]
fn late_objects_stream_does_not_stall_frames() {
    let l = Layout::bimacs();
    let mut a = FrameAssembler::new(&l, &cfg()).unwrap();
    assert!(
        a.push_skeleton(&skeleton(&l, 0, 1.0)).is_empty(),
        "waits for objects"
    );
    assert!(a.push_skeleton(&skeleton(&l, 66, 1.0)).is_empty());
    // 133 ms > 0 + max_wait? no (100 ms is the wait): 133 > 100 → first frame resolved.
    let out = a.push_skeleton(&skeleton(&l, 133, 1.0));
    assert_eq!(out.len(), 1);
    assert_eq!(out[0].stamp, t(0));
    assert_eq!(a.num_pending(), 2);
}

#[test]
fn skeleton_validation_counts_every_reason() {
    let l = Layout::bimacs();
    let mut a = FrameAssembler::new(&l, &cfg()).unwrap();
    let mut n_out = 0;
    let mut push = |a: &mut FrameAssembler, s: &Skeleton| n_out += a.push_skeleton(s).len();

    push(&mut a, &skeleton(&l, 100, 1.0)); // ok
    let mut s = skeleton(&l, 200, 1.0);
    s.positions.pop();
    s.confidence.pop();
    push(&mut a, &s); // wrong joint count
    let mut s = skeleton(&l, 210, 1.0);
    s.joint_names = l.node_names[..12].to_vec();
    s.joint_names[3] = "LElbow".into();
    push(&mut a, &s); // unknown joint name
    let mut s = skeleton(&l, 220, 1.0);
    s.joint_names = l.node_names[..12].to_vec();
    s.joint_names[3] = s.joint_names[2].clone();
    push(&mut a, &s); // duplicate joint name
    let mut s = skeleton(&l, 230, 1.0);
    s.positions[4].y = f64::NAN;
    push(&mut a, &s); // NaN
    let mut s = skeleton(&l, 240, 1.0);
    s.positions[4].z = 1e300; // finite in f64, Inf as f32
    push(&mut a, &s);
    let mut s = skeleton(&l, 250, 1.0);
    s.confidence.truncate(5);
    push(&mut a, &s); // bad confidence length
    push(&mut a, &skeleton(&l, 50, 1.0)); // backwards
    push(&mut a, &skeleton(&l, 100, 1.0)); // repeated
                                           // Confidence 0 with a NaN position: a not-found joint, zeros, accepted.
    let mut s = skeleton(&l, 300, 1.0);
    s.positions[2].x = f64::NAN;
    s.confidence[2] = 0.0;
    s.confidence[5] = 0.0;
    push(&mut a, &s);
    let tail = a.flush();
    n_out += tail.len();
    let r = a.rejects().clone();
    assert_eq!(n_out, 2);
    assert_eq!(r.skeletons_in, 10);
    assert_eq!(r.wrong_joint_count, 1);
    assert_eq!(r.unknown_joint_names, 2);
    assert_eq!(r.non_finite_skeleton, 2);
    assert_eq!(r.bad_confidence_len, 1);
    assert_eq!(r.skeleton_stamp_backwards, 1);
    assert_eq!(r.skeleton_stamp_repeated, 1);
    assert_eq!(r.zero_confidence_joints, 2);
    let last = tail.last().unwrap();
    assert_eq!(last.stamp, t(300));
    assert_eq!(last.nodes[2], [0.0; 3]);
    assert_eq!(last.nodes[5], [0.0; 3]);
    assert_eq!(last.nodes[3], [4.0, 2.0, -1.0]);
    check_sums(&r);
}

#[test]
fn joint_names_in_another_order_are_mapped_by_name() {
    let l = Layout::bimacs();
    let mut a = FrameAssembler::new(&l, &cfg()).unwrap();
    let mut s = skeleton(&l, 100, 0.0);
    let mut names = l.node_names[..12].to_vec();
    names.reverse();
    s.joint_names = names;
    // Message joint k is layout joint 11 − k; its x is k.
    let mut out = a.push_skeleton(&s);
    out.extend(a.flush());
    assert_eq!(out.len(), 1);
    for j in 0..12 {
        assert_eq!(out[0].nodes[j][0], (11 - j) as f32);
    }
}

#[test]
fn object_validation_keeps_the_rest_of_the_message() {
    let l = Layout::bimacs();
    let mut a = FrameAssembler::new(&l, &cfg()).unwrap();
    let msg = objects(
        100,
        vec![
            object("LeftHand", [9.0, 9.0, 9.0], 1.0), // unknown label
            object("cup", [1.0, 0.0, 0.0], 0.4),
            object("cup", [2.0, 0.0, 0.0], 0.7), // more confident instance wins
            object("cup", [3.0, 0.0, 0.0], 0.5),
            object("bowl", [f64::NAN, 0.0, 0.0], 0.9), // non-finite
            object("saw", [4.0, 0.0, 0.0], 0.0),       // confidence 0
            object("sponge", [5.0, 6.0, 7.0], 0.3),
        ],
    );
    let mut out = a.push_objects(&msg);
    out.extend(a.push_skeleton(&skeleton(&l, 100, 1.0)));
    out.extend(a.flush());
    assert_eq!(out.len(), 1);
    let f = &out[0];
    let node = |name: &str| f.nodes[l.node_names.iter().position(|n| n == name).unwrap()];
    assert_eq!(node("cup"), [2.0, 0.0, 0.0]);
    assert_eq!(node("bowl"), [0.0; 3]);
    assert_eq!(node("saw"), [0.0; 3]);
    assert_eq!(node("sponge"), [5.0, 6.0, 7.0]);
    let r = a.rejects();
    assert_eq!(r.unknown_object_labels, 1);
    assert_eq!(r.non_finite_objects, 1);
    assert_eq!(r.zero_confidence_objects, 1);
    assert_eq!(r.duplicate_objects, 2);
    check_sums(r);
}

#[test]
fn objects_stamp_backwards_or_repeated_is_rejected() {
    let l = Layout::bimacs();
    let mut a = FrameAssembler::new(&l, &cfg()).unwrap();
    a.push_objects(&objects(100, vec![object("cup", [1.0, 0.0, 0.0], 1.0)]));
    a.push_objects(&objects(100, vec![object("cup", [2.0, 0.0, 0.0], 1.0)]));
    a.push_objects(&objects(90, vec![object("cup", [3.0, 0.0, 0.0], 1.0)]));
    let mut out = a.push_skeleton(&skeleton(&l, 95, 1.0));
    out.extend(a.flush());
    assert_eq!(out[0].nodes[12 + 7], [1.0, 0.0, 0.0]);
    let r = a.rejects();
    assert_eq!(r.objects_stamp_repeated, 1);
    assert_eq!(r.objects_stamp_backwards, 1);
    check_sums(r);
}

#[test]
fn h2o_box_corners_come_from_the_most_confident_object() {
    let l = Layout::h2o();
    let corners = |base: f64| -> Vec<Point> {
        (0..8)
            .map(|k| Point {
                x: base + k as f64,
                y: base,
                z: 0.5,
            })
            .collect()
    };
    let mut milk = object("milk", [0.0; 3], 0.6);
    milk.corners = corners(10.0);
    let mut book = object("book", [0.0; 3], 0.9);
    book.corners = corners(20.0);
    let mut bad = object("cocoa", [0.0; 3], 0.99);
    bad.corners = corners(30.0)[..4].to_vec(); // 4 corners: ignored
    let mut out = a_frame(&l, objects(100, vec![milk, book, bad]), 100);
    let (f, r) = out.pop().unwrap();
    assert_eq!(f.nodes.len(), 50);
    for k in 0..8 {
        assert_eq!(f.nodes[42 + k], [20.0 + k as f32, 20.0, 0.5]);
    }
    assert_eq!(f.nodes[41], [42.0, 2.0, -1.0], "joint 41 = base 1 + 41");
    assert_eq!(r.bad_corners, 1);
    check_sums(&r);
}

fn a_frame(
    l: &Layout,
    objs: Objects,
    ms: i64,
) -> Vec<(owas::stream::Frame, owas::stream::RejectCounts)> {
    let mut a = FrameAssembler::new(l, &cfg()).unwrap();
    let mut out = a.push_objects(&objs);
    out.extend(a.push_skeleton(&skeleton(l, ms, 1.0)));
    out.extend(a.flush());
    let r = a.rejects().clone();
    out.into_iter().map(|f| (f, r.clone())).collect()
}

fn take(l: &Layout, n: usize) -> owas::data::Take {
    let mut tk = owas::data::Take {
        name: "t".into(),
        layout: l.name.clone(),
        ..Default::default()
    };
    for i in 0..n as i64 {
        tk.skeletons.push(skeleton(l, 1000 + 66 * i, i as f64));
        tk.objects.push(objects(
            1001 + 66 * i,
            vec![object("whisk", [i as f64, 1.0, 2.0], 0.5)],
        ));
        tk.labels.push(FrameLabel {
            stamp: t(1000 + 66 * i + 3),
            label_id: (i % 5) as i32,
            label_name: String::new(),
        });
    }
    tk
}

#[test]
fn assemble_take_matches_labels_and_lays_out_coords() {
    let l = Layout::bimacs();
    let mut tk = take(&l, 5);
    tk.labels[1].label_id = 99; // invalid → −1
    tk.labels.remove(3); // frame 3 unlabelled
    tk.labels.reverse(); // order of label messages does not matter
    let a = assemble_take(&l, &tk, &cfg()).unwrap();
    assert_eq!(a.num_frames(), 5);
    assert_eq!(a.coords.len(), 5 * 26 * 3);
    assert_eq!(a.labels, vec![0, -1, 2, -1, 4]);
    assert_eq!(a.rejects.invalid_labels, 1);
    assert_eq!(a.rejects.frames_unlabelled, 1);
    // Frame 2, node 16 (whisk) = (2, 1, 2); node 0 = (2, 4, −2).
    let at = |f: usize, v: usize| &a.coords[(f * 26 + v) * 3..(f * 26 + v) * 3 + 3];
    assert_eq!(at(2, 16), &[2.0, 1.0, 2.0]);
    assert_eq!(at(2, 0), &[2.0, 4.0, -2.0]);
    assert_eq!(a.stamps[4], t(1000 + 66 * 4));
    check_sums(&a.rejects);
}

#[test]
fn assemble_take_rejects_a_take_of_another_layout() {
    let tk = take(&Layout::bimacs(), 2);
    assert!(assemble_take(&Layout::h2o(), &tk, &cfg()).is_err());
}

#[test]
fn sync_config_is_validated_and_defaults_from_yaml_like_json() {
    let l = Layout::bimacs();
    let bad = SyncConfig {
        slop_ns: 50 * MS,
        max_wait_ns: 10 * MS,
        ..SyncConfig::default()
    };
    assert!(FrameAssembler::new(&l, &bad).is_err());
    let c: SyncConfig = serde_json::from_str(r#"{"slop_ns": 5}"#).unwrap();
    assert_eq!(c.slop_ns, 5);
    assert_eq!(c.max_wait_ns, SyncConfig::default().max_wait_ns);
}
