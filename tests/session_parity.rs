//! One take, logged two ways: plainly (log time = header stamp, as `bag::write_take` writes
//! it) and as a robot records it (skeletons logged 3 ms after their stamp, objects 150 ms
//! late, the ground truth all at the end, and the file order shuffled within blocks, as
//! chunks that overlap in time leave it). The replay, the node's core fed in log-time order
//! (as `ros2 bag play` publishes), and a session fed the take itself must decide every frame
//! the same way, with window fusion, the padded start and smoothing on.

mod common;

use std::path::Path;
use std::time::Instant;

use owas::bag::{self, BagReader, Decoded};
use owas::config::RuntimeConfig;
use owas::msg::FrameAction;
use owas::replay::{replay_bags, ReplayOptions};
use owas::ros::queue::Input as NodeInput;
use owas::ros::{NodeConfig, NodeCore};
use owas::runtime::Runtime;
use owas::stream::{decided_frames, run_stream, take_session_inputs, SessionConfig};

fn runtime(model: &Path, threshold: f32) -> Runtime {
    let mut cfg = RuntimeConfig::default();
    cfg.pipeline.window = 32;
    cfg.pipeline.hop = 4;
    // Fusion over the windows within a lookahead, the padded start and smoothing all on: the
    // decisions that depend on state across inferences must agree too.
    cfg.pipeline.lookahead = 9;
    cfg.pipeline.smoothing = owas::stream::SmoothingConfig {
        novel_enter: 2,
        novel_exit: 3,
        min_frames: 3,
    };
    // The untrained model's softmax saturates on full windows; its energy varies from frame
    // to frame, so a threshold inside its range flags some frames and the clusterer's
    // pseudo-classes are compared too.
    cfg.novelty.score = Some(owas::openworld::ScoreKind::Energy);
    cfg.novelty.threshold = Some(threshold);
    Runtime::load(&cfg, Some(model)).unwrap()
}

/// The decisions a bag's `/owas/actions` messages hold, in order.
fn actions_in(bag: &Path) -> Vec<FrameAction> {
    let mut out = Vec::new();
    for m in BagReader::open(bag).unwrap() {
        if let Decoded::Actions(a) = m.unwrap().msg {
            out.extend(a.frames);
        }
    }
    out
}

#[test]
fn log_time_other_than_the_stamps_changes_no_decision() {
    let dir = common::tempdir("session-parity");
    let model = common::tiny_model(&dir.join("m.safetensors"), "bimacs", Some(0.5));
    let take = common::pouring_test_take(240);
    let plain = dir.join("plain/take.mcap");
    let skewed = dir.join("skewed/take.mcap");
    std::fs::create_dir_all(plain.parent().unwrap()).unwrap();
    std::fs::create_dir_all(skewed.parent().unwrap()).unwrap();
    bag::write_take(&plain, &take).unwrap();
    common::write_skewed(&skewed, &take);

    // The skewed bag really is out of log-time order in the file.
    let logs: Vec<u64> = BagReader::open(&skewed)
        .unwrap()
        .map(|m| m.unwrap().log_time_ns)
        .collect();
    assert!(logs.windows(2).any(|w| w[1] < w[0]));

    let replay_at = |bag: &Path, out: &str, thr: f32| {
        let rt = runtime(&model, thr);
        let opts = ReplayOptions {
            out_dir: Some(dir.join(out)),
            ..Default::default()
        };
        replay_bags(&rt, &[bag.to_path_buf()], &opts)
            .unwrap()
            .remove(0)
    };
    // The threshold: the median energy of the take's frames.
    let mut scores: Vec<f32> = replay_at(&plain, "out-probe", f32::MAX)
        .frames
        .iter()
        .map(|f| f.score)
        .collect();
    scores.sort_by(f32::total_cmp);
    let thr = scores[scores.len() / 2];
    let replay = |bag: &Path, out: &str| replay_at(bag, out, thr);
    let a = replay(&plain, "out-plain");
    let b = replay(&skewed, "out-skewed");
    assert!(a.frames.len() > 200, "{} frames", a.frames.len());
    assert!(a.frames.iter().any(|f| f.truth >= 0), "no ground truth");
    let flagged = a.frames.iter().filter(|f| f.novel).count();
    assert!(flagged > 0 && flagged < a.frames.len(), "{flagged} flagged");
    assert_eq!(
        b.out_of_order_messages, 0,
        "the reorder buffer restores log time"
    );
    assert_eq!(a.rejects, b.rejects);
    assert_eq!(a.frames, b.frames, "replay: same decisions and truth");
    assert_eq!(a.segments, b.segments);
    let published = actions_in(b.output_bag.as_ref().unwrap());
    assert_eq!(published, actions_in(a.output_bag.as_ref().unwrap()));

    // The node's core, fed the skewed bag's inputs in log-time order (labels are no topic
    // of the node).
    let rt = runtime(&model, thr);
    let mut inputs: Vec<(u64, usize, Decoded)> = BagReader::open(&skewed)
        .unwrap()
        .enumerate()
        .map(|(i, m)| {
            let m = m.unwrap();
            (m.log_time_ns, i, m.msg)
        })
        .collect();
    inputs.sort_by_key(|&(t, i, _)| (t, i));
    let node_cfg = NodeConfig {
        frame_id: rt.config.frame_id.clone(),
        ..NodeConfig::default()
    };
    let mut core = NodeCore::new(&node_cfg, &rt.layout, rt.pipeline().unwrap());
    let mut node = Vec::new();
    for (_, _, msg) in inputs {
        let input = match msg {
            Decoded::Skeleton(s) => NodeInput::Skeleton(s, Instant::now()),
            Decoded::Objects(o) => NodeInput::Objects(o, Instant::now()),
            _ => continue,
        };
        node.extend(
            core.handle(input)
                .actions
                .map(|a| a.frames)
                .unwrap_or_default(),
        );
    }
    node.extend(
        core.end_stream()
            .actions
            .map(|a| a.frames)
            .unwrap_or_default(),
    );
    assert_eq!(node, published, "node: same decisions as the replay");

    // A session fed the take itself.
    let mut session = runtime(&model, thr)
        .session(SessionConfig {
            frame_id: rt.config.frame_id.clone(),
            ..SessionConfig::default()
        })
        .unwrap();
    let (events, end) = run_stream(&mut session, take_session_inputs(&take)).unwrap();
    let direct: Vec<FrameAction> = decided_frames(&events).map(|d| d.action.clone()).collect();
    assert_eq!(direct, published, "session over the take: same decisions");
    let truth = end.labels.label_frames(
        direct.iter().map(|a| a.stamp.to_nanos()),
        &mut Default::default(),
        "take",
    );
    let replay_truth: Vec<i64> = b.frames.iter().map(|f| f.truth).collect();
    assert_eq!(truth, replay_truth, "same ground truth");
}
