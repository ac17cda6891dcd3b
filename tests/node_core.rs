//! The node's logic without DDS: parity with the offline path, and bad input that never stops
//! it (wrong joint count, NaN/Inf, unknown object labels, stamps going backwards, a stream
//! that stops and restarts), each visible in the diagnostics.

mod common;

use common::MeanX;
use owas::layout::Layout;
use owas::msg::{ActionSegmentation, FrameAction, Header, Object, Objects, Point, Skeleton, Time};
use owas::openworld::{ClusterConfig, ClusterM, NoveltyDetector, ScoreKind};
use owas::ros::core::{objects_input, skeleton_input};
use owas::ros::queue::{Input, QueueStats};
use owas::ros::std_msgs::{DiagnosticArray, Marker};
use owas::ros::{NodeConfig, NodeCore};
use owas::stream::{Pipeline, PipelineConfig, StreamInput};

fn pipeline(layout: &Layout) -> Pipeline {
    let cfg = PipelineConfig {
        window: 16,
        hop: 4,
        ..Default::default()
    };
    let cluster = ClusterConfig {
        m: ClusterM::Fixed(2),
        warmup: 4,
        ..Default::default()
    };
    Pipeline::new(
        layout,
        Box::new(MeanX::default()),
        vec!["a".into(), "b".into(), "c".into()],
        NoveltyDetector {
            kind: ScoreKind::MaxSoftmax,
            threshold: 0.4,
        },
        &cluster,
        &cfg,
    )
    .unwrap()
}

fn stamp(i: i64) -> Time {
    // 15 fps.
    Time::from_nanos(1_000_000_000 + i * 66_666_667)
}

fn skeleton(layout: &Layout, i: i64) -> Skeleton {
    let x = (i % 30) as f64; // walks over all three classes and the gaps between them
    Skeleton {
        header: Header {
            stamp: stamp(i),
            frame_id: "cam".into(),
        },
        joint_names: vec![],
        positions: (0..layout.num_joints)
            .map(|j| Point {
                x,
                y: j as f64,
                z: 1.0,
            })
            .collect(),
        confidence: vec![],
    }
}

fn objects(layout: &Layout, i: i64) -> Objects {
    let label = layout.objects.classes()[0].clone();
    Objects {
        header: Header {
            stamp: stamp(i),
            frame_id: "cam".into(),
        },
        objects: vec![Object {
            label,
            instance_id: 0,
            center: Point {
                x: 1.0,
                y: 2.0,
                z: 3.0,
            },
            corners: vec![],
            confidence: 0.9,
        }],
    }
}

fn core(layout: &Layout) -> NodeCore {
    let cfg = NodeConfig {
        frame_id: "camera".into(),
        ..Default::default()
    };
    NodeCore::new(&cfg, layout, pipeline(layout))
}

/// Feeds inputs, ends the stream, and returns every published frame and message.
fn run(core: &mut NodeCore, inputs: &[Input]) -> (Vec<FrameAction>, Vec<ActionSegmentation>) {
    let mut msgs = Vec::new();
    for i in inputs {
        msgs.extend(core.handle(i.clone()).actions);
    }
    msgs.extend(core.end_stream().actions);
    let frames = msgs.iter().flat_map(|m| m.frames.clone()).collect();
    (frames, msgs)
}

fn diag_value(d: &DiagnosticArray, key: &str) -> String {
    d.status[0]
        .values
        .iter()
        .find(|kv| kv.key == key)
        .unwrap_or_else(|| panic!("no diagnostics key {key}"))
        .value
        .clone()
}

fn good_inputs(layout: &Layout, n: i64) -> Vec<Input> {
    (0..n)
        .flat_map(|i| {
            [
                skeleton_input(skeleton(layout, i)),
                objects_input(objects(layout, i)),
            ]
        })
        .collect()
}

#[test]
fn decisions_match_the_offline_pipeline() {
    let layout = Layout::bimacs();
    let inputs = good_inputs(&layout, 45);
    let mut c = core(&layout);
    let (frames, msgs) = run(&mut c, &inputs);
    assert_eq!(frames.len(), 45);
    assert!(msgs.iter().all(|m| m.header.frame_id == "camera"));

    // The same messages straight through a fresh pipeline, as the replay runs them.
    let mut p = pipeline(&layout);
    let skels: Vec<Skeleton> = (0..45).map(|i| skeleton(&layout, i)).collect();
    let objs: Vec<Objects> = (0..45).map(|i| objects(&layout, i)).collect();
    let stream: Vec<StreamInput> = skels
        .iter()
        .zip(&objs)
        .flat_map(|(s, o)| [StreamInput::Skeleton(s), StreamInput::Objects(o)])
        .collect();
    let mut offline = p.push_all(stream).unwrap();
    offline.extend(p.flush().unwrap());
    let offline: Vec<FrameAction> = offline.into_iter().map(|d| d.action).collect();
    assert_eq!(frames, offline);
    // The fake model makes both known and novel decisions, so the comparison means something.
    assert!(frames.iter().any(|f| f.novel) && frames.iter().any(|f| !f.novel));
}

#[test]
fn bad_input_is_counted_and_the_node_goes_on() {
    let layout = Layout::bimacs();
    let mut inputs = good_inputs(&layout, 10);
    // Wrong joint count.
    let mut s = skeleton(&layout, 10);
    s.positions.pop();
    inputs.push(skeleton_input(s));
    // NaN and Inf in a found joint.
    let mut s = skeleton(&layout, 11);
    s.positions[2].x = f64::NAN;
    inputs.push(skeleton_input(s));
    let mut s = skeleton(&layout, 12);
    s.positions[0].z = f64::INFINITY;
    inputs.push(skeleton_input(s));
    // Unknown object label (the rest of the message is used, the frame is made).
    inputs.push(skeleton_input(skeleton(&layout, 13)));
    let mut o = objects(&layout, 13);
    o.objects.push(Object {
        label: "teapot-of-russell".into(),
        confidence: 1.0,
        ..Default::default()
    });
    inputs.push(objects_input(o));
    // A small step back in time (rejected) and a repeated stamp (rejected).
    inputs.push(skeleton_input(skeleton(&layout, 14)));
    inputs.push(skeleton_input(skeleton(&layout, 12)));
    inputs.push(skeleton_input(skeleton(&layout, 14)));
    // NaN inside an objects message.
    let mut o = objects(&layout, 14);
    o.objects[0].center.y = f64::NAN;
    inputs.push(objects_input(o));
    inputs.extend(good_inputs(&layout, 30).into_iter().skip(30));

    let mut c = core(&layout);
    let (frames, _) = run(&mut c, &inputs);
    // 10 good + frame 13 + frame 14 + 15 more good frames (15..30).
    assert_eq!(frames.len(), 10 + 2 + 15);
    let r = c.pipeline().total_rejects();
    assert_eq!(r.wrong_joint_count, 1);
    assert_eq!(r.non_finite_skeleton, 2);
    assert_eq!(r.unknown_object_labels, 1);
    assert_eq!(r.skeleton_stamp_backwards, 1);
    assert_eq!(r.skeleton_stamp_repeated, 1);
    assert_eq!(r.non_finite_objects, 1);
    // Stamps of the published frames only go forward.
    assert!(frames.windows(2).all(|w| w[0].stamp < w[1].stamp));

    let d = c.diagnostics(Time::default(), &QueueStats::default(), "test");
    assert_eq!(
        d.status[0].level,
        owas::ros::std_msgs::DiagnosticStatus::WARN
    );
    assert_eq!(diag_value(&d, "input.wrong_joint_count"), "1");
    assert_eq!(diag_value(&d, "input.non_finite_skeleton"), "2");
    assert_eq!(diag_value(&d, "input.unknown_object_labels"), "1");
    assert_eq!(diag_value(&d, "input.skeleton_stamp_backwards"), "1");
    assert_eq!(diag_value(&d, "frames_decided"), "27");
    assert_ne!(diag_value(&d, "inference_ms_p50"), "n/a");
    // The pseudo-classes in use: M given here, so all M are open.
    assert_eq!(diag_value(&d, "cluster_m"), "2");
    assert_eq!(diag_value(&d, "pseudo_classes_open"), "2");
}

#[test]
fn a_restarted_stream_is_decided_afresh() {
    let layout = Layout::bimacs();
    let mut c = core(&layout);
    // First run of a publisher, then it disappears (end of stream), then it comes back and
    // replays from the start: stamps restart without being rejected.
    let (first, _) = run(&mut c, &good_inputs(&layout, 20));
    assert_eq!(first.len(), 20);
    let (second, _) = run(&mut c, &good_inputs(&layout, 20));
    assert_eq!(second.len(), 20);
    let r = c.pipeline().total_rejects();
    assert_eq!(r.skeletons_rejected(), 0);
    // Known decisions do not depend on the stream's history.
    for (a, b) in first.iter().zip(&second) {
        assert_eq!((a.stamp, a.novel), (b.stamp, b.novel));
        if !a.novel {
            assert_eq!(a.label_id, b.label_id);
        }
    }
    assert_eq!(c.stats().streams_ended, 2);
}

#[test]
fn a_large_jump_back_starts_a_new_stream() {
    let layout = Layout::bimacs();
    let mut c = core(&layout);
    // 40 frames at 15 fps span 2.6 s, more than the default stamp_reset_s of 2 s.
    let mut inputs = good_inputs(&layout, 40);
    // The publisher loops its recording without a pause: a jump back of > stamp_reset_s.
    inputs.extend(good_inputs(&layout, 40));
    let (frames, _) = run(&mut c, &inputs);
    assert_eq!(frames.len(), 80);
    assert_eq!(c.stats().stamp_resets, 1);
    assert_eq!(c.pipeline().total_rejects().skeleton_stamp_backwards, 0);
}

#[test]
fn markers_show_the_newest_decision_over_its_skeleton() {
    let layout = Layout::bimacs();
    let mut c = core(&layout);
    let mut last = None;
    // Frame 7 becomes final when the objects of frame 8 arrive; it completes the second hop.
    for i in good_inputs(&layout, 9) {
        if let Some(m) = c.handle(i).markers {
            last = Some(m);
        }
    }
    let m = last.expect("markers after the first inference");
    assert_eq!(m.markers.len(), 2);
    let joints = &m.markers[0];
    assert_eq!(joints.type_, Marker::SPHERE_LIST);
    assert_eq!(joints.points.len(), layout.num_joints);
    // Bimacs is in mm; markers are in metres.
    let top = joints.points.iter().map(|p| p.y).fold(f64::MIN, f64::max);
    assert!((top - (layout.num_joints - 1) as f64 * 0.001).abs() < 1e-9);
    let text = &m.markers[1];
    assert_eq!(text.type_, Marker::TEXT_VIEW_FACING);
    assert!(text.text.contains("novelty"), "{}", text.text);
    assert_eq!(text.header.stamp, stamp(7));
}
