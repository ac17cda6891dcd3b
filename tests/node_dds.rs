//! The node over DDS (ros2-client on both sides): bad input on the wire never stops it, a
//! publisher that disappears and comes back is handled, back-pressure skips and counts
//! frames instead of queueing them, and diagnostics report it all.
//!
//! Speaks DDS, so it runs only inside a loopback-only network namespace
//! (`scripts/ci_ros.sh`); outside one it refuses, failing when `OWAS_REQUIRE_DDS=1` and
//! otherwise reporting the skip.

mod common;

use std::time::{Duration, Instant};

use common::MeanX;
use owas::layout::Layout;
use owas::msg::{ActionSegmentation, FrameAction, Header, Object, Objects, Point, Skeleton, Time};
use owas::openworld::{ClusterConfig, ClusterM, NoveltyDetector, ScoreKind};
use owas::ros::std_msgs::DiagnosticArray;
use owas::ros::{self, NodeConfig, NodeHandle, NodeReport, Overload, QosConfig, Reliability};
use owas::stream::{Pipeline, PipelineConfig, SyncConfig};

fn dds_allowed() -> bool {
    if ros::in_loopback_namespace() {
        return true;
    }
    let why = "not inside a loopback-only network namespace";
    if std::env::var("OWAS_REQUIRE_DDS").is_ok_and(|v| v == "1") {
        panic!("{why}");
    }
    eprintln!("skipped: {why} (run scripts/ci_ros.sh)");
    false
}

fn pipeline(layout: &Layout, hop: usize, delay: Duration) -> Pipeline {
    pipeline_with_sync(layout, hop, delay, SyncConfig::default())
}

fn pipeline_with_sync(layout: &Layout, hop: usize, delay: Duration, sync: SyncConfig) -> Pipeline {
    Pipeline::new(
        layout,
        Box::new(MeanX { delay }),
        vec!["a".into(), "b".into(), "c".into()],
        NoveltyDetector {
            kind: ScoreKind::MaxSoftmax,
            threshold: 0.4,
        },
        &ClusterConfig {
            m: ClusterM::Fixed(2),
            warmup: 4,
            ..Default::default()
        },
        &PipelineConfig {
            window: 16,
            hop,
            sync,
            ..Default::default()
        },
    )
    .unwrap()
}

/// The tests of this file share one DDS domain and a 2-core machine: run one at a time
/// (whatever the test harness's thread count), so that one test's load cannot delay another's
/// discovery or deliveries.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|p| p.into_inner())
}

fn domain() -> u16 {
    std::env::var("ROS_DOMAIN_ID")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&d| d != 0)
        .unwrap_or(71)
}

fn node_config(name: &str, ns: &str) -> NodeConfig {
    NodeConfig {
        name: name.into(),
        namespace: ns.into(),
        domain_id: Some(domain()),
        input_qos: QosConfig {
            reliability: Reliability::Reliable,
            depth: 200,
        },
        output_qos: QosConfig {
            reliability: Reliability::Reliable,
            depth: 200,
        },
        // Relative names resolve in the node's namespace: /<ns>/owas/...
        topics: owas::ros::TopicsConfig::relative(),
        frame_id: "camera".into(),
        stream_gap_s: 0.5,
        diagnostics_period_s: 0.2,
        ..Default::default()
    }
}

fn stamp(i: i64) -> Time {
    Time::from_nanos(1_000_000_000 + i * 66_666_667)
}

fn skeleton(layout: &Layout, i: i64) -> Skeleton {
    Skeleton {
        header: Header {
            stamp: stamp(i),
            frame_id: "cam".into(),
        },
        joint_names: vec![],
        positions: (0..layout.num_joints)
            .map(|j| Point {
                x: (i % 30) as f64,
                y: j as f64,
                z: 1.0,
            })
            .collect(),
        confidence: vec![],
    }
}

fn objects(layout: &Layout, i: i64) -> Objects {
    Objects {
        header: Header {
            stamp: stamp(i),
            frame_id: "cam".into(),
        },
        objects: vec![Object {
            label: layout.objects.classes()[1].clone(),
            center: Point {
                x: 1.0,
                y: 2.0,
                z: 3.0,
            },
            confidence: 0.8,
            ..Default::default()
        }],
    }
}

/// The far side of the node: publishes inputs and collects outputs.
struct Peer {
    node: ros2_client::Node,
    skel: ros2_client::Publisher<Skeleton>,
    objs: ros2_client::Publisher<Objects>,
    actions: ros2_client::Subscription<ActionSegmentation>,
    diags: ros2_client::Subscription<DiagnosticArray>,
    _spinner: std::thread::JoinHandle<()>,
    _ctx: ros2_client::Context,
}

impl Peer {
    fn new(ns: &str, tag: &str) -> Peer {
        let ctx = ros::context(domain()).unwrap();
        let mut node = ros::new_node(&ctx, "/", &format!("peer_{tag}")).unwrap();
        let spinner = ros::spawn_spinner(&mut node).unwrap();
        let q = QosConfig {
            reliability: Reliability::Reliable,
            depth: 200,
        };
        let t = |name: &str| format!("{ns}/owas/{name}");
        let skel = ros::publisher(&mut node, &t("skeleton"), &q).unwrap();
        let objs = ros::publisher(&mut node, &t("objects"), &q).unwrap();
        let actions = ros::subscription(&mut node, &t("actions"), &q).unwrap();
        let diags = ros::subscription(&mut node, "/diagnostics", &q).unwrap();
        let p = Peer {
            node,
            skel,
            objs,
            actions,
            diags,
            _spinner: spinner,
            _ctx: ctx,
        };
        let matched = ros::wait_until(Duration::from_secs(20), || {
            p.skel.get_subscription_count(&p.node) > 0
                && p.objs.get_subscription_count(&p.node) > 0
                && p.actions.get_publisher_count(&p.node) > 0
        });
        assert!(matched, "peer did not match the node");
        // The counts above are the writers' side of discovery. A reader drops samples from a
        // writer it has not matched yet and gets them again only on the writer's next
        // heartbeat, a round later than their neighbours: in a test that publishes a burst,
        // that reorders the topics. Give the node's readers time to match the peer's writers.
        std::thread::sleep(Duration::from_millis(1000));
        p
    }

    fn send(&self, s: Skeleton, o: Option<Objects>) {
        self.skel.publish(s).unwrap();
        if let Some(o) = o {
            self.objs.publish(o).unwrap();
        }
    }

    /// Collects actions until `n` frames arrived or `timeout` passed.
    fn frames(&self, n: usize, timeout: Duration) -> Vec<FrameAction> {
        let end = Instant::now() + timeout;
        let mut out = Vec::new();
        while out.len() < n && Instant::now() < end {
            match self.actions.take() {
                Ok(Some((m, _))) => out.extend(m.frames),
                _ => std::thread::sleep(Duration::from_millis(5)),
            }
        }
        out
    }

    fn last_diagnostics(&self, timeout: Duration) -> Option<DiagnosticArray> {
        let end = Instant::now() + timeout;
        let mut last = None;
        while Instant::now() < end {
            match self.diags.take() {
                Ok(Some((m, _))) => last = Some(m),
                _ => {
                    if last.is_some() {
                        return last;
                    }
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
        }
        last
    }
}

fn value(d: &DiagnosticArray, key: &str) -> String {
    d.status[0]
        .values
        .iter()
        .find(|kv| kv.key == key)
        .map(|kv| kv.value.clone())
        .unwrap_or_else(|| panic!("no key {key}"))
}

#[test]
fn bad_input_and_a_returning_publisher_do_not_stop_the_node() {
    if !dds_allowed() {
        return;
    }
    let _serial = serial();
    let layout = Layout::bimacs();
    let node = NodeHandle::spawn(
        node_config("owas_bad", "/bad"),
        layout.clone(),
        pipeline(&layout, 4, Duration::ZERO),
    )
    .unwrap();

    let peer = Peer::new("/bad", "a");
    for i in 0..10 {
        peer.send(skeleton(&layout, i), Some(objects(&layout, i)));
    }
    // Wrong joint count, NaN, Inf, an unknown object label, a step back in time.
    let mut s = skeleton(&layout, 10);
    s.positions.truncate(5);
    peer.send(s, None);
    let mut s = skeleton(&layout, 11);
    s.positions[1].y = f64::NAN;
    peer.send(s, None);
    let mut s = skeleton(&layout, 12);
    s.positions[3].x = f64::NEG_INFINITY;
    peer.send(s, None);
    let mut o = objects(&layout, 13);
    o.objects[0].label = "no-such-object".into();
    peer.send(skeleton(&layout, 13), Some(o));
    peer.send(skeleton(&layout, 9), None);
    for i in 14..20 {
        peer.send(skeleton(&layout, i), Some(objects(&layout, i)));
    }
    // 10 + frame 13 + 6 = 17 frames; the last ones come with the stream gap.
    let first = peer.frames(17, Duration::from_secs(10));
    assert_eq!(first.len(), 17);

    // The publisher disappears; after the gap, a new one replays from the start.
    drop(peer);
    std::thread::sleep(Duration::from_millis(800));
    let peer = Peer::new("/bad", "b");
    for i in 0..12 {
        peer.send(skeleton(&layout, i), Some(objects(&layout, i)));
    }
    let second = peer.frames(12, Duration::from_secs(10));
    assert_eq!(second.len(), 12);
    assert_eq!(second[0].stamp, stamp(0));

    // Diagnostics are periodic snapshots: wait for one taken after all of the above was
    // processed (up to a few periods) before checking the counts.
    let deadline = Instant::now() + Duration::from_secs(6);
    let mut d = peer.last_diagnostics(Duration::from_secs(3)).unwrap();
    while value(&d, "input.wrong_joint_count") != "1" && Instant::now() < deadline {
        if let Some(newer) = peer.last_diagnostics(Duration::from_millis(1500)) {
            d = newer;
        }
    }
    assert_eq!(value(&d, "input.wrong_joint_count"), "1");
    assert_eq!(value(&d, "input.non_finite_skeleton"), "2");
    assert_eq!(value(&d, "input.unknown_object_labels"), "1");
    assert_eq!(value(&d, "input.skeleton_stamp_backwards"), "1");

    let r: NodeReport = node.join().unwrap();
    assert_eq!(r.rejects.wrong_joint_count, 1);
    assert_eq!(r.rejects.non_finite_skeleton, 2);
    assert_eq!(r.rejects.unknown_object_labels, 1);
    assert_eq!(r.rejects.skeleton_stamp_backwards, 1);
    assert_eq!(r.node.frames_published, 29);
    assert_eq!(r.node.inference_errors, 0);
    assert!(r.node.streams_ended >= 2);
}

#[test]
fn a_slow_model_skips_and_counts_frames_instead_of_queueing() {
    if !dds_allowed() {
        return;
    }
    let _serial = serial();
    let layout = Layout::bimacs();
    let mut cfg = node_config("owas_slow", "/slow");
    cfg.backpressure.policy = Overload::SkipHops;
    cfg.backpressure.max_queued_frames = 8;
    cfg.backpressure.max_queued_objects = 16;
    // 20 ms per inference at hop 1: at most ~50 frames/s get through.
    let node = NodeHandle::spawn(
        cfg,
        layout.clone(),
        pipeline(&layout, 1, Duration::from_millis(20)),
    )
    .unwrap();
    let peer = Peer::new("/slow", "c");
    let n = 300;
    let t0 = Instant::now();
    for i in 0..n {
        peer.send(skeleton(&layout, i), Some(objects(&layout, i)));
        // ~500 frames/s offered.
        std::thread::sleep(Duration::from_millis(2));
    }
    let sent_for = t0.elapsed();
    let got = peer.frames(n as usize, Duration::from_secs(4));
    let r = node.join().unwrap();
    let skipped = r.queue.frames_skipped_backpressure;
    assert!(skipped > 0, "nothing skipped in {sent_for:?}");
    assert!(r.queue.max_frames_waiting <= 8);
    // Every frame either reached the pipeline or was counted as skipped.
    assert_eq!(r.rejects.skeletons_in + skipped, n as u64);
    assert_eq!(r.pipeline.frames_decided as usize, got.len());
    assert!(got.windows(2).all(|w| w[0].stamp < w[1].stamp));
}

#[test]
fn publish_bag_sends_the_outputs_of_a_bag() {
    if !dds_allowed() {
        return;
    }
    let _serial = serial();
    let layout = Layout::bimacs();
    let dir = std::env::temp_dir().join(format!("owas-publish-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bag_path = dir.join("out.mcap");
    let mut w = owas::bag::BagWriter::create(&bag_path).unwrap();
    for i in 0..5i64 {
        let t = stamp(i).to_nanos() as u64;
        w.write(owas::bag::SKELETON_TOPIC, t, &skeleton(&layout, i))
            .unwrap();
        let a = ActionSegmentation {
            header: Header {
                stamp: stamp(i),
                frame_id: "camera".into(),
            },
            frames: vec![FrameAction {
                stamp: stamp(i),
                label_id: i as i32,
                label_name: format!("c{i}"),
                pseudo_class: -1,
                ..Default::default()
            }],
        };
        w.write(owas::bag::ACTIONS_TOPIC, t, &a).unwrap();
    }
    w.finish().unwrap();

    let mut cfg = node_config("owas_pub", "/pub");
    cfg.output_qos.depth = 100;
    // A subscriber for the published outputs.
    let ctx = ros::context(domain()).unwrap();
    let mut sub_node = ros::new_node(&ctx, "/", "pub_listener").unwrap();
    let _spin = ros::spawn_spinner(&mut sub_node).unwrap();
    let q = QosConfig {
        reliability: Reliability::Reliable,
        depth: 100,
    };
    let sub: ros2_client::Subscription<ActionSegmentation> =
        ros::subscription(&mut sub_node, "/pub/owas/actions", &q).unwrap();
    let opts = owas::ros::publish::PublishOptions {
        speed: 10.0,
        wait_for_subscriber_s: 20.0,
        inputs: true,
    };
    // The listener takes while the bag is published, as any subscriber does: rustdds stops
    // handing out a reliable writer's untaken samples once that writer has left, so samples
    // read only after `publish_bag` returned may be gone.
    let bag = bag_path.clone();
    let publishing = std::thread::spawn(move || owas::ros::publish::publish_bag(&bag, &cfg, &opts));
    let end = Instant::now() + Duration::from_secs(30);
    let mut got = Vec::new();
    while got.len() < 5 && Instant::now() < end {
        match sub.take() {
            Ok(Some((m, _))) => got.push(m),
            _ => std::thread::sleep(Duration::from_millis(5)),
        }
    }
    let st = publishing.join().unwrap().unwrap();
    assert_eq!((st.actions, st.skeletons, st.errors), (5, 5, 0));
    let ids: Vec<i32> = got.iter().map(|m| m.frames[0].label_id).collect();
    assert_eq!(ids, vec![0, 1, 2, 3, 4]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn late_objects_over_dds_are_decided_as_the_node_core_decides_them() {
    if !dds_allowed() {
        return;
    }
    let _serial = serial();
    let layout = Layout::bimacs();
    let mut cfg = node_config("owas_late", "/late");
    // The whole burst may wait: this test is about order, not back-pressure.
    cfg.backpressure.max_queued_frames = 200;
    cfg.backpressure.max_queued_objects = 200;
    // Objects whose centre moves, so that a wrong pairing shows in the decisions; each is
    // published three frames after its skeleton (log time ≠ stamp), all in one burst, so that
    // the node takes rounds holding both topics.
    let moving = |i: i64| {
        let mut o = objects(&layout, i);
        o.objects[0].center.x = (i % 7) as f64 * 3.0;
        o
    };
    let mut order: Vec<(Option<Skeleton>, Option<Objects>)> = Vec::new();
    for i in 0..60 {
        order.push((Some(skeleton(&layout, i)), None));
        if i >= 3 {
            order.push((None, Some(moving(i - 3))));
        }
    }
    for i in 57..60 {
        order.push((None, Some(moving(i))));
    }

    // DDS keeps each writer's order but not the order between the two writers; a burst
    // sent faster than it is delivered can reach the node with one topic rounds ahead of the
    // other, and a skeleton would then give up waiting for objects that are on their way
    // where the core, fed in publication order, pairs them. With the default 250 ms of later
    // skeleton stamps, objects three frames late leave one frame of margin: a few
    // milliseconds of skew on a loaded machine. A skeleton here waits one second of stamps
    // (twelve frames of margin) and 2 ms separate messages; the node still takes rounds that
    // hold both topics, out of stamp order.
    let sync = SyncConfig {
        max_wait_ns: 1_000_000_000,
        ..Default::default()
    };
    let node = NodeHandle::spawn(
        cfg.clone(),
        layout.clone(),
        pipeline_with_sync(&layout, 4, Duration::ZERO, sync.clone()),
    )
    .unwrap();
    let peer = Peer::new("/late", "late");
    for (s, o) in order.iter().cloned() {
        if let Some(s) = s {
            peer.skel.publish(s).unwrap();
        }
        if let Some(o) = o {
            peer.objs.publish(o).unwrap();
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    // The tail is decided when the stream gap ends the stream.
    let got = peer.frames(60, Duration::from_secs(15));
    let report = node.join().unwrap();
    assert_eq!(report.queue.frames_skipped_backpressure, 0);

    let mut core = owas::ros::NodeCore::new(
        &cfg,
        &layout,
        pipeline_with_sync(&layout, 4, Duration::ZERO, sync),
    );
    let mut want = Vec::new();
    for (s, o) in order {
        let now = Instant::now();
        let input = match (s, o) {
            (Some(s), _) => owas::ros::queue::Input::Skeleton(s, now),
            (_, Some(o)) => owas::ros::queue::Input::Objects(o, now),
            _ => continue,
        };
        want.extend(
            core.handle(input)
                .actions
                .map(|a| a.frames)
                .unwrap_or_default(),
        );
    }
    want.extend(
        core.end_stream()
            .actions
            .map(|a| a.frames)
            .unwrap_or_default(),
    );
    assert_eq!(want.len(), 60);
    assert!(
        core.total_rejects().frames_without_objects < 5,
        "{:?}",
        core.total_rejects()
    );
    assert_eq!(got, want, "the node over DDS decides as its core does");
}

#[test]
fn qos_incompatible_peers_are_counted_on_inputs_and_outputs() {
    if !dds_allowed() {
        return;
    }
    let _serial = serial();
    let layout = Layout::bimacs();
    let node = NodeHandle::spawn(
        node_config("owas_qos", "/qos"),
        layout.clone(),
        pipeline(&layout, 4, Duration::ZERO),
    )
    .unwrap();
    // A compatible peer, for the diagnostics and to show that the node still works.
    let peer = Peer::new("/qos", "ok");

    // A best-effort skeleton publisher for the node's reliable subscription, and a
    // transient-local actions subscription for its volatile publisher: neither can match.
    let ctx = ros::context(domain()).unwrap();
    let mut odd = ros::new_node(&ctx, "/", "peer_qos_odd").unwrap();
    let _spin = ros::spawn_spinner(&mut odd).unwrap();
    let best_effort = QosConfig {
        reliability: Reliability::BestEffort,
        depth: 10,
    };
    let odd_skel: ros2_client::Publisher<Skeleton> =
        ros::publisher(&mut odd, "/qos/owas/skeleton", &best_effort).unwrap();
    let late_joiner = QosConfig {
        reliability: Reliability::Reliable,
        depth: 10,
    }
    .profile()
    .durability(ros2_client::qos::Durability::TransientLocal);
    let topic = odd
        .create_topic(
            &ros2_client::Name::parse("/qos/owas/actions").unwrap(),
            ros2_client::MessageTypeName::new("owas_msgs", "ActionSegmentation"),
            &late_joiner,
        )
        .unwrap();
    let odd_sub = odd
        .create_subscription::<ActionSegmentation>(&topic, Some(late_joiner))
        .unwrap();

    let want = |d: &DiagnosticArray| {
        value(d, "incompatible_qos_publishers") == "1"
            && value(d, "incompatible_qos_subscriptions") == "1"
    };
    let deadline = Instant::now() + Duration::from_secs(15);
    let mut d = peer.last_diagnostics(Duration::from_secs(3)).unwrap();
    while !want(&d) && Instant::now() < deadline {
        // What the odd publisher sends must not reach the node (it would be decided).
        let _ = odd_skel.publish(skeleton(&layout, 0));
        if let Some(newer) = peer.last_diagnostics(Duration::from_millis(1500)) {
            d = newer;
        }
    }
    assert_eq!(value(&d, "incompatible_qos_publishers"), "1");
    assert_eq!(value(&d, "incompatible_qos_subscriptions"), "1");

    // The compatible peer is served as usual; the odd subscription gets nothing.
    for i in 0..8 {
        peer.send(skeleton(&layout, i), Some(objects(&layout, i)));
    }
    assert_eq!(peer.frames(8, Duration::from_secs(10)).len(), 8);
    assert!(matches!(odd_sub.take(), Ok(None)));

    let r: NodeReport = node.join().unwrap();
    assert_eq!(r.incompatible_qos_publishers, 1);
    assert_eq!(r.incompatible_qos_subscriptions, 1);
    assert_eq!(r.node.frames_published, 8);
}
