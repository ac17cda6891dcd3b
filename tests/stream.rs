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

// ---------------------------------------------------------------------------------------------
// Pipeline

use owas::msg::FrameAction;
use owas::openworld::{ClusterConfig, ClusterM, NoveltyDetector, ScoreKind};
use owas::stream::{
    segments_of, take_inputs, DecidedFrame, Frame, Fusion, Pipeline, PipelineConfig,
    SegmentBuilder, SmoothingConfig, StartPolicy, StreamInput, WindowModel, WindowOutput,
};
use std::sync::{Arc, Mutex};

/// One recorded model call: the padded length and the coordinates it got.
type Calls = Arc<Mutex<Vec<(usize, Vec<f32>)>>>;

/// Fake model, K = 3, Cd = 2. Per frame with x = x of node 0: x ∈ {0, 1, 2} gives logit 10 for
/// class x and 0 for the others (confidently known); any other x gives equal logits (novel
/// under max-softmax: novelty 2/3). feat = [x, number of the call].
struct Fake {
    v: usize,
    calls: Calls,
    bad_output: bool,
}

impl WindowModel for Fake {
    fn infer(&mut self, coords: &[f32], t: usize) -> owas::Result<WindowOutput> {
        assert_eq!(coords.len(), t * self.v * 3);
        let call = {
            let mut c = self.calls.lock().unwrap();
            c.push((t, coords.to_vec()));
            c.len() - 1
        };
        let mut logits = vec![0f32; 3 * t];
        let mut feat = vec![0f32; 2 * t];
        for i in 0..t {
            let x = coords[i * self.v * 3];
            if x == 0.0 || x == 1.0 || x == 2.0 {
                logits[x as usize * t + i] = 10.0;
            }
            feat[i] = x;
            feat[t + i] = call as f32;
        }
        if self.bad_output {
            logits.pop();
        }
        Ok(WindowOutput { logits, feat })
    }
    fn num_classes(&self) -> usize {
        3
    }
    fn feat_dim(&self) -> usize {
        2
    }
}

fn names() -> Vec<String> {
    vec!["a".into(), "b".into(), "c".into()]
}

fn detector() -> NoveltyDetector {
    NoveltyDetector {
        kind: ScoreKind::MaxSoftmax,
        threshold: 0.5,
    }
}

fn cluster() -> ClusterConfig {
    ClusterConfig {
        m: ClusterM::Fixed(2),
        warmup: 2,
        refit_every: 4,
        memory: 16,
        ..ClusterConfig::default()
    }
}

fn pipeline(window: usize, hop: usize, lookahead: usize) -> (Pipeline, Calls) {
    pipeline_with(PipelineConfig {
        window,
        hop,
        lookahead,
        // The short-window start, so the tests below see every inference's true length.
        start: StartPolicy::Short,
        sync: cfg(),
        ..PipelineConfig::default()
    })
}

fn pipeline_with(cfg: PipelineConfig) -> (Pipeline, Calls) {
    let l = Layout::bimacs();
    let calls: Calls = Arc::default();
    let model = Fake {
        v: 26,
        calls: calls.clone(),
        bad_output: false,
    };
    let p = Pipeline::new(&l, Box::new(model), names(), detector(), &cluster(), &cfg).unwrap();
    (p, calls)
}

/// Skeleton whose node 0 has x = `x` (the fake model's class signal).
fn skel_x(ms: i64, x: f64) -> Skeleton {
    let l = Layout::bimacs();
    let mut s = skeleton(&l, ms, 0.0);
    s.positions[0].x = x;
    s
}

fn decide_all(p: &mut Pipeline, xs: &[f64]) -> Vec<DecidedFrame> {
    let mut out = Vec::new();
    for (i, &x) in xs.iter().enumerate() {
        out.extend(p.push_skeleton(&skel_x(66 * i as i64, x)).unwrap());
    }
    out.extend(p.flush().unwrap());
    out
}

#[test]
fn each_frame_is_decided_once_by_the_first_inference_after_it() {
    let (mut p, calls) = pipeline(8, 3, 0);
    let xs: Vec<f64> = (0..10).map(|i| (i % 3) as f64).collect();
    let out = decide_all(&mut p, &xs);
    assert_eq!(
        out.iter().map(|d| d.index).collect::<Vec<_>>(),
        (0..10).collect::<Vec<u64>>()
    );
    // Inferences after frames 2, 5, 8 and at flush; frame i is decided by call i / 3.
    for d in &out {
        assert_eq!(d.feat[1], (d.index / 3) as f32, "frame {}", d.index);
        assert_eq!(
            d.feat[0], xs[d.index as usize] as f32,
            "column of frame {}",
            d.index
        );
        assert_eq!(d.action.stamp, t(66 * d.index as i64));
    }
    let calls = calls.lock().unwrap();
    // Window lengths 3, 6, 8, 8 padded to multiples of 4: 4, 8, 8, 8.
    assert_eq!(
        calls.iter().map(|c| c.0).collect::<Vec<_>>(),
        vec![4, 8, 8, 8]
    );
    // Padding rows are zeros, real rows are not.
    let (_, c0) = &calls[0];
    assert!(c0[3 * 26 * 3..].iter().all(|&v| v == 0.0));
    assert!(c0[2 * 26 * 3..3 * 26 * 3].iter().any(|&v| v != 0.0));
    // Call 2 holds frames 1..=8: its first row is frame 1 (x = 1).
    assert_eq!(calls[2].1[0], 1.0);
    let s = p.stats();
    assert_eq!((s.frames_in, s.frames_decided, s.inferences), (10, 10, 4));
}

/// A frame whose node 0 has x = `x` and node 1 has x = its index (so copies are visible).
fn frame_x(i: usize, x: f32) -> Frame {
    let mut nodes = vec![[0.5f32, 0.5, 0.5]; 26];
    nodes[0][0] = x;
    nodes[1][0] = i as f32;
    Frame {
        stamp: t(66 * i as i64),
        nodes,
    }
}

/// Pushes assembled frames (no assembler delay), then flushes.
fn decide_frames(p: &mut Pipeline, xs: &[f32]) -> (Vec<DecidedFrame>, Vec<usize>) {
    let mut out = Vec::new();
    let mut entered_before = Vec::new();
    for (i, &x) in xs.iter().enumerate() {
        let d = p.push_frame(frame_x(i, x)).unwrap();
        entered_before.extend(std::iter::repeat_n(i + 1, d.len()));
        out.extend(d);
    }
    let tail = p.flush().unwrap();
    entered_before.extend(std::iter::repeat_n(xs.len(), tail.len()));
    out.extend(tail);
    (out, entered_before)
}

#[test]
fn a_young_stream_is_padded_in_front_with_its_first_frame() {
    let (mut p, calls) = pipeline_with(PipelineConfig {
        window: 8,
        hop: 3,
        sync: cfg(),
        ..PipelineConfig::default()
    });
    assert_eq!(p.config().start, StartPolicy::Pad, "the default start");
    let xs: Vec<f32> = (0..10).map(|i| (i % 3) as f32).collect();
    let (out, _) = decide_frames(&mut p, &xs);
    assert_eq!(out.len(), 10);
    for d in &out {
        assert_eq!(
            d.feat[0], xs[d.index as usize],
            "column of frame {}",
            d.index
        );
    }
    let calls = calls.lock().unwrap();
    // Every inference sees the whole window.
    assert!(calls.iter().all(|c| c.0 == 8));
    // The first (3 real frames): 5 copies of frame 0, then frames 0, 1, 2.
    let row = |c: &[f32], r: usize| c[r * 26 * 3..(r + 1) * 26 * 3].to_vec();
    let c0 = &calls[0].1;
    for r in 0..6 {
        assert_eq!(row(c0, r), row(c0, 5), "padding row {r}");
    }
    assert_eq!(c0[6 * 26 * 3 + 3], 1.0, "row 6 is frame 1");
    assert_eq!(c0[7 * 26 * 3 + 3], 2.0, "row 7 is frame 2");
}

#[test]
fn a_waiting_start_decides_the_first_window_from_the_first_full_one() {
    let (mut p, calls) = pipeline_with(PipelineConfig {
        window: 8,
        hop: 3,
        start: StartPolicy::Wait,
        sync: cfg(),
        ..PipelineConfig::default()
    });
    let xs: Vec<f32> = (0..14).map(|i| (i % 3) as f32).collect();
    let (out, entered) = decide_frames(&mut p, &xs);
    assert_eq!(
        out.iter().map(|d| d.index).collect::<Vec<_>>(),
        (0..14).collect::<Vec<u64>>()
    );
    // No inference before the window is full (8 frames): that one decides frames 0..8; then
    // one every hop, after frames 11 and 14.
    assert_eq!(
        entered,
        vec![8, 8, 8, 8, 8, 8, 8, 8, 11, 11, 11, 14, 14, 14]
    );
    let calls = calls.lock().unwrap();
    assert!(calls.iter().all(|c| c.0 == 8));
    assert_eq!(calls.len(), 3);
    for d in &out {
        assert_eq!(d.feat[0], xs[d.index as usize]);
    }
}

#[test]
fn fusion_averages_every_window_that_covered_a_frame_before_its_decision() {
    let (window, hop, lookahead) = (8usize, 2usize, 4usize);
    let xs: Vec<f32> = (0..21).map(|i| (i % 3) as f32).collect();
    for fusion in [Fusion::Mean, Fusion::Last] {
        let (mut p, _) = pipeline_with(PipelineConfig {
            window,
            hop,
            lookahead,
            start: StartPolicy::Pad,
            fusion,
            sync: cfg(),
            ..PipelineConfig::default()
        });
        let (out, _) = decide_frames(&mut p, &xs);
        assert_eq!(out.len(), xs.len());
        // Inference c runs when frames_in = hop·(c + 1) (and once more at the flush): it covers
        // frames with index in [n − window, n) and decides those < n − lookahead.
        let n_of = |c: usize| (hop * (c + 1)).min(xs.len());
        let calls = xs.len() / hop + 1;
        for d in &out {
            let i = d.index as usize;
            let deciding = (0..calls)
                .find(|&c| n_of(c) >= i + 1 + lookahead || c == calls - 1)
                .unwrap();
            let covering: Vec<usize> = (0..=deciding)
                .filter(|&c| n_of(c) > i && n_of(c) <= i + window)
                .collect();
            let want = match fusion {
                Fusion::Mean => covering.iter().sum::<usize>() as f32 / covering.len() as f32,
                Fusion::Last => deciding as f32,
            };
            assert!(
                (d.feat[1] - want).abs() < 1e-5,
                "{fusion:?}: frame {i} got call {} want {want} (covering {covering:?})",
                d.feat[1]
            );
            assert_eq!(d.feat[0], xs[i], "fused column of frame {i}");
        }
    }
}

#[test]
fn the_offline_pipeline_decides_each_sequence_from_one_inference_over_all_of_it() {
    let (mut p, calls) = pipeline_with(
        PipelineConfig {
            window: 8,
            hop: 3,
            lookahead: 2,
            sync: cfg(),
            ..PipelineConfig::default()
        }
        .offline(),
    );
    let xs: Vec<f32> = (0..30).map(|i| (i % 3) as f32).collect();
    let mut out = Vec::new();
    for (i, &x) in xs.iter().enumerate() {
        assert!(p.push_frame(frame_x(i, x)).unwrap().is_empty(), "frame {i}");
    }
    out.extend(p.new_stream().unwrap());
    for (i, &x) in xs[..10].iter().enumerate() {
        assert!(p.push_frame(frame_x(i, x)).unwrap().is_empty());
    }
    out.extend(p.flush().unwrap());
    assert_eq!(out.len(), 40);
    for d in &out {
        let i = (d.index as usize) % 30;
        assert_eq!(d.feat[0], xs[i]);
    }
    // One call per sequence, on all of it (30 and 10 frames padded to 32 and 12).
    let calls = calls.lock().unwrap();
    assert_eq!(calls.iter().map(|c| c.0).collect::<Vec<_>>(), vec![32, 12]);
    assert_eq!(out[0].feat[1], 0.0);
    assert_eq!(out[39].feat[1], 1.0);
}

#[test]
fn pooled_novelty_is_the_mean_over_the_current_class_run() {
    // Class 0 (known, novelty ~0) with a one-frame blip the model calls class 0 but scores
    // 2/3 (x = 7), then six such frames, then class 1. Pooled over 4 frames of the run, the
    // blip stays known and the novel run turns novel once 4 frames of it are in; the change
    // to class 1 starts a new run at once.
    let xs = [
        0., 0., 0., 0., 0., 0., 7., 0., 0., 0., 7., 7., 7., 7., 7., 7., 1., 1., 1.,
    ];
    let run = |pool: usize, lookahead: usize, threshold: f32| {
        let (mut p, _) = pipeline_with(PipelineConfig {
            window: 8,
            hop: 1,
            lookahead,
            novelty_pool: pool,
            sync: cfg(),
            ..PipelineConfig::default()
        });
        p.set_threshold(threshold).unwrap();
        decide_frames(&mut p, &xs).0
    };
    let novel = |out: &[DecidedFrame]| -> Vec<usize> {
        out.iter()
            .filter(|d| d.action.novel)
            .map(|d| d.index as usize)
            .collect()
    };
    // Known frames score ~1e-4, not 0: thresholds sit clear of the pooled means 1/2 and 1/3.
    let frame = run(0, 0, 0.55);
    assert_eq!(novel(&frame), vec![6, 10, 11, 12, 13, 14, 15]);
    let pooled = run(4, 0, 0.55);
    assert_eq!(novel(&pooled), vec![13, 14, 15]);
    let raw = |i: usize| frame[i].action.novelty_score;
    for (i, d) in pooled.iter().enumerate() {
        // The published score is the pooled one: the mean raw score of the run's last 4
        // frames up to this one (no lookahead).
        let class = |j: usize| xs[j] == 1.;
        let start = (0..=i)
            .rev()
            .take_while(|&j| class(j) == class(i))
            .last()
            .unwrap();
        let lo = start.max(i.saturating_sub(3));
        let mean = (lo..=i).map(raw).sum::<f32>() / (i + 1 - lo) as f32;
        assert!(
            (d.action.novelty_score - mean).abs() < 1e-6,
            "frame {i}: {} vs {mean}",
            d.action.novelty_score
        );
    }
    assert!(
        pooled[16].action.novelty_score < 0.01,
        "class 1 starts afresh"
    );
    // With a lookahead of 2 the run's last 4 frames reach 2 frames past the decided one: the
    // novel run is flagged from its first frame (0, 2/3, 2/3, 2/3: mean 1/2), the blip still
    // not (0, 2/3, 0, 0).
    let ahead = run(4, 2, 0.4);
    assert_eq!(novel(&ahead), vec![10, 11, 12, 13, 14, 15]);
    assert!((ahead[10].action.novelty_score - 0.5).abs() < 1e-3);
    assert!((ahead[6].action.novelty_score - 1.0 / 6.0).abs() < 1e-3);
    // 0 and 1 both mean each frame's own score.
    assert_eq!(novel(&run(1, 0, 0.55)), novel(&frame));
}

#[test]
fn smoothing_holds_off_short_novel_bursts_and_label_flickers() {
    // Class 0 with a one-frame flicker to class 1, then a one-frame novel blip (x = 7), then
    // a run of novel frames, then class 2.
    let xs = [
        0., 0., 0., 1., 0., 0., 7., 0., 0., 7., 7., 7., 7., 2., 2., 2., 2., 2.,
    ];
    let smooth = |smoothing: SmoothingConfig| {
        let (mut p, _) = pipeline_with(PipelineConfig {
            window: 8,
            hop: 1,
            smoothing,
            sync: cfg(),
            ..PipelineConfig::default()
        });
        let (out, _) = decide_frames(&mut p, &xs);
        out.iter()
            .map(|d| {
                if d.action.novel {
                    -1
                } else {
                    d.action.label_id
                }
            })
            .collect::<Vec<i32>>()
    };
    let raw = smooth(SmoothingConfig::default());
    assert_eq!(
        raw,
        vec![0, 0, 0, 1, 0, 0, -1, 0, 0, -1, -1, -1, -1, 2, 2, 2, 2, 2]
    );
    let s = smooth(SmoothingConfig {
        novel_enter: 2,
        novel_exit: 2,
        min_frames: 3,
    });
    assert_eq!(
        s,
        // The flicker and the blip are gone; the novel run starts one frame late and ends
        // one frame late; class 2 replaces class 0 after three frames.
        vec![0, 0, 0, 0, 0, 0, 0, 0, 0, 0, -1, -1, -1, -1, 0, 2, 2, 2]
    );
    // With a lookahead the later frames confirm a change where it starts: the same filter
    // keeps every true boundary in place.
    let (mut p, _) = pipeline_with(PipelineConfig {
        window: 8,
        hop: 1,
        lookahead: 4,
        smoothing: SmoothingConfig {
            novel_enter: 2,
            novel_exit: 2,
            min_frames: 3,
        },
        sync: cfg(),
        ..PipelineConfig::default()
    });
    let (out, _) = decide_frames(&mut p, &xs);
    let ahead: Vec<i32> = out
        .iter()
        .map(|d| {
            if d.action.novel {
                -1
            } else {
                d.action.label_id
            }
        })
        .collect();
    assert_eq!(
        ahead,
        vec![0, 0, 0, 0, 0, 0, 0, 0, 0, -1, -1, -1, -1, 2, 2, 2, 2, 2]
    );
    let bad = PipelineConfig {
        smoothing: SmoothingConfig {
            min_frames: 0,
            ..SmoothingConfig::default()
        },
        ..PipelineConfig::default()
    };
    assert!(bad.validate().is_err());
}

#[test]
fn lookahead_delays_decisions_by_that_many_frames() {
    let (mut p, _calls) = pipeline(8, 2, 3);
    let mut decided_at = Vec::new(); // (after frame, decided indices)
    for i in 0..7i64 {
        let d = p.push_skeleton(&skel_x(66 * i, 0.0)).unwrap();
        decided_at.push(d.iter().map(|d| d.index).collect::<Vec<_>>());
    }
    let tail: Vec<u64> = p.flush().unwrap().iter().map(|d| d.index).collect();
    // The assembler holds a skeleton until the next one is > max_wait (100 ms) later, i.e.
    // frame i reaches the window when skeleton i + 2 arrives. Inferences run when the 2nd and
    // 4th frames enter (skeletons 3, 5) and decide indices < n − 3 (n = frames in).
    assert_eq!(
        decided_at,
        vec![vec![], vec![], vec![], vec![], vec![], vec![0], vec![]]
    );
    assert_eq!(tail, vec![1, 2, 3, 4, 5, 6]);
}

#[test]
fn decisions_follow_the_class_convention() {
    let (mut p, _) = pipeline(8, 4, 0);
    let xs = [0.0, 2.0, 7.0, 7.0, 1.0, 7.0, 7.0, 7.0];
    let out = decide_all(&mut p, &xs);
    assert_eq!(out.len(), 8);
    for d in &out {
        let a = &d.action;
        let x = xs[d.index as usize];
        if x == 7.0 {
            assert!(a.novel);
            assert!(a.pseudo_class == 0 || a.pseudo_class == 1);
            assert_eq!(a.label_id, 3 + a.pseudo_class);
            assert_eq!(a.label_name, format!("novel-{}", a.pseudo_class));
            assert!((a.novelty_score - 2.0 / 3.0).abs() < 1e-6);
            assert!((a.known_confidence - 1.0 / 3.0).abs() < 1e-6);
        } else {
            assert!(!a.novel);
            assert_eq!(a.label_id, x as i32);
            assert_eq!(a.label_name, names()[x as usize]);
            assert_eq!(a.pseudo_class, -1);
            // softmax of (10, 0, 0): 1 / (1 + 2e−10).
            let pmax = 1.0 / (1.0 + 2.0 * (-10f64).exp());
            assert!((a.known_confidence as f64 - pmax).abs() < 1e-6);
        }
        assert_eq!(d.logits.len(), 3);
        assert_eq!(d.feat.len(), 2);
    }
}

/// A stream with objects, bad messages and novel frames.
fn messy_take() -> owas::data::Take {
    let l = Layout::bimacs();
    let mut tk = owas::data::Take {
        name: "m".into(),
        layout: "bimacs".into(),
        ..Default::default()
    };
    for i in 0..40i64 {
        let x = [0.0, 1.0, 2.0, 5.0, 6.0][(i / 5 % 5) as usize];
        let mut s = skel_x(66 * i, x);
        if i == 7 {
            s.positions.pop(); // wrong joint count
        }
        if i == 12 {
            s.positions[3].x = f64::INFINITY;
        }
        tk.skeletons.push(s);
        if i == 20 {
            tk.skeletons.push(skel_x(66 * 19, 0.0)); // backwards
        }
        if i % 3 != 0 {
            tk.objects.push(objects(
                66 * i + 4,
                vec![object("cup", [i as f64, 0.0, 0.0], 0.9)],
            ));
        }
    }
    tk.objects.push(objects(66 * 40 + 33, vec![])); // no skeleton near it: skipped
    let _ = l;
    tk
}

#[test]
fn one_by_one_batched_and_take_feeding_give_identical_output() {
    let tk = messy_take();
    let inputs = take_inputs(&tk);

    let (mut a, _) = pipeline(12, 5, 1);
    let mut out_a = Vec::new();
    for inp in &inputs {
        match *inp {
            StreamInput::Skeleton(s) => out_a.extend(a.push_skeleton(s).unwrap()),
            StreamInput::Objects(o) => out_a.extend(a.push_objects(o).unwrap()),
        }
    }
    out_a.extend(a.flush().unwrap());

    let (mut b, _) = pipeline(12, 5, 1);
    let mut out_b = Vec::new();
    for chunk in inputs.chunks(7) {
        out_b.extend(b.push_all(chunk.iter().copied()).unwrap());
    }
    out_b.extend(b.flush().unwrap());

    let (mut c, _) = pipeline(12, 5, 1);
    let mut out_c = c.push_all(inputs.iter().copied()).unwrap();
    out_c.extend(c.flush().unwrap());

    assert_eq!(out_a, out_b);
    assert_eq!(out_a, out_c);
    assert_eq!(a.rejects(), b.rejects());
    assert!(out_a.iter().any(|d| d.action.novel) && out_a.iter().any(|d| !d.action.novel));

    // Frame counts add up: decided + rejected = skeleton messages; objects paired + skipped
    // + rejected = objects messages.
    let r = a.rejects();
    assert_eq!(r.skeletons_in, tk.skeletons.len() as u64);
    assert_eq!(r.objects_in, tk.objects.len() as u64);
    assert_eq!(out_a.len() as u64 + r.skeletons_rejected(), r.skeletons_in);
    assert_eq!(r.wrong_joint_count, 1);
    assert_eq!(r.non_finite_skeleton, 1);
    assert_eq!(r.skeleton_stamp_backwards, 1);
    assert!(r.objects_skipped >= 1);
    check_sums(r);
    assert_eq!(a.stats().frames_decided, out_a.len() as u64);
    assert_eq!(a.num_pending(), 0);
    // Decided frames are in stream order, each once.
    assert!(out_a.windows(2).all(|w| w[1].index == w[0].index + 1));
}

#[test]
fn pipeline_and_assemble_take_see_the_same_frames() {
    let tk = messy_take();
    let l = Layout::bimacs();
    let asm = assemble_take(&l, &tk, &cfg()).unwrap();
    let (mut p, _) = pipeline(12, 5, 0);
    let mut out = p.push_all(take_inputs(&tk)).unwrap();
    out.extend(p.flush().unwrap());
    assert_eq!(
        out.iter().map(|d| d.action.stamp).collect::<Vec<_>>(),
        asm.stamps
    );
    for d in &out {
        assert_eq!(d.feat[0], asm.coords[d.index as usize * 26 * 3]);
    }
}

#[test]
fn bad_configuration_and_bad_model_output_are_errors() {
    let l = Layout::bimacs();
    let calls: Calls = Arc::default();
    let mk = |bad: bool| {
        Box::new(Fake {
            v: 26,
            calls: calls.clone(),
            bad_output: bad,
        })
    };
    let over = PipelineConfig {
        window: 4,
        hop: 3,
        lookahead: 2,
        sync: cfg(),
        ..PipelineConfig::default()
    };
    assert!(Pipeline::new(&l, mk(false), names(), detector(), &cluster(), &over).is_err());
    let ok = PipelineConfig {
        window: 4,
        hop: 2,
        lookahead: 0,
        sync: cfg(),
        ..PipelineConfig::default()
    };
    let two_names = vec!["a".to_string(), "b".to_string()];
    assert!(Pipeline::new(&l, mk(false), two_names, detector(), &cluster(), &ok).is_err());
    let mut p = Pipeline::new(&l, mk(true), names(), detector(), &cluster(), &ok).unwrap();
    let mut result = Ok(Vec::new());
    for i in 0..4 {
        result = p.push_skeleton(&skel_x(66 * i, 0.0));
        if result.is_err() {
            break;
        }
    }
    assert!(result.is_err(), "short logits must be reported");
    assert!(p
        .push_frame(owas::stream::Frame {
            stamp: t(0),
            nodes: vec![[0.0; 3]; 3]
        })
        .is_err());
}

fn fa(ms: i64, label_id: i32, novel: bool, score: f32) -> FrameAction {
    FrameAction {
        stamp: t(ms),
        label_id,
        label_name: format!("l{label_id}"),
        novel,
        novelty_score: score,
        known_confidence: 1.0 - score,
        pseudo_class: if novel { label_id - 3 } else { -1 },
    }
}

#[test]
fn segments_close_when_the_label_changes() {
    let frames = vec![
        fa(0, 1, false, 0.1),
        fa(10, 1, false, 0.3),
        fa(20, 4, true, 0.8),
        fa(30, 4, true, 0.6),
        fa(40, 4, true, 0.7),
        fa(50, 2, false, 0.2),
    ];
    let mut b = SegmentBuilder::new("cam");
    let closed: Vec<Option<i32>> = frames
        .iter()
        .map(|f| b.push(f).map(|s| s.label_id))
        .collect();
    assert_eq!(closed, vec![None, None, Some(1), None, None, Some(4)]);
    let last = b.finish().unwrap();
    assert_eq!(
        (last.label_id, last.num_frames, last.start, last.end),
        (2, 1, t(50), t(50))
    );
    assert!(b.finish().is_none());

    let segs = segments_of("cam", &frames);
    assert_eq!(segs.len(), 3);
    assert_eq!(segs[0].num_frames, 2);
    assert!((segs[0].mean_novelty_score - 0.2).abs() < 1e-6);
    assert_eq!(
        (segs[1].start, segs[1].end, segs[1].header.stamp),
        (t(20), t(40), t(40))
    );
    assert!(segs[1].novel && segs[1].pseudo_class == 1 && segs[1].label_name == "l4");
    assert!((segs[1].mean_novelty_score - 0.7).abs() < 1e-6);
    assert_eq!(segs[1].header.frame_id, "cam");
    assert_eq!(segs.iter().map(|s| s.num_frames).sum::<u32>(), 6);
}

#[test]
fn assembler_memory_is_bounded() {
    let l = Layout::bimacs();
    let c = SyncConfig {
        slop_ns: 10 * MS,
        max_wait_ns: 10_000 * MS,
        max_pending: 3,
        max_objects_buffer: 5,
    };
    let mut a = FrameAssembler::new(&l, &c).unwrap();
    // Skeletons 1 ms apart never wait max_wait: only max_pending bounds them.
    let mut n = 0;
    for i in 0..50 {
        n += a.push_skeleton(&skeleton(&l, i, 1.0)).len();
        assert!(a.num_pending() <= 3);
    }
    // Objects far in the future of every skeleton pile up only to max_objects_buffer.
    for i in 0..50 {
        n += a.push_objects(&objects(1_000_000 + i, vec![])).len();
    }
    n += a.flush().len();
    assert_eq!(n, 50);
    let r = a.rejects();
    assert_eq!(r.objects_skipped, 50);
    assert_eq!(r.frames_without_objects, 50);
    check_sums(r);
}

#[test]
fn new_stream_restarts_time_but_keeps_pseudo_class_ids() {
    let xs = [0.0, 5.0, 5.0, 50.0, 50.0, 5.0, 1.0, 50.0];
    // Two takes through one pipeline, both starting at stamp 0 …
    let (mut p, _) = pipeline(8, 4, 0);
    let mut first = decide_all(&mut p, &xs);
    first.extend(p.new_stream().unwrap());
    let second = decide_all(&mut p, &xs);
    assert_eq!(first.len(), 8);
    assert_eq!(
        second.len(),
        8,
        "stamps restarting at 0 are not rejected after new_stream"
    );
    assert_eq!(second[0].index, 8);
    assert_eq!(p.total_rejects().frames_out, 16);
    assert_eq!(p.rejects().frames_out, 8);
    // … give, in the second take, the ids the clusterer reached at the end of the first:
    // novel frames with equal features get equal ids.
    let id_of = |x: f32, v: &[DecidedFrame]| {
        v.iter()
            .filter(|d| d.feat[0] == x)
            .map(|d| d.action.pseudo_class)
            .collect::<Vec<_>>()
    };
    // (feat = [x, call]: x = 5 and x = 50 lie far apart, the call number drifts slowly.)
    let (a5, a6) = (id_of(5.0, &second), id_of(50.0, &second));
    assert!(a5.iter().all(|&j| j == a5[0]) && a6.iter().all(|&j| j == a6[0]));
    assert_ne!(a5[0], a6[0]);
    assert_eq!(a5[0], *id_of(5.0, &first).last().unwrap());
    assert_eq!(a6[0], *id_of(50.0, &first).last().unwrap());
    // Without new_stream the restarted stamps would all be rejected as going backwards.
    let (mut q, _) = pipeline(8, 4, 0);
    decide_all(&mut q, &xs);
    assert!(decide_all(&mut q, &xs).is_empty());
    assert_eq!(q.rejects().skeleton_stamp_backwards, 7);
    assert_eq!(q.rejects().skeleton_stamp_repeated, 1);
}
