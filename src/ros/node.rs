//! The ros2-client node: participant, subscriptions, publishers and threads around
//! [`NodeCore`].
//!
//! Threads:
//! - the calling thread takes samples off the two subscriptions (mio poll) and puts them in
//!   the bounded [`InputQueue`]; it never waits for inference;
//! - the inference thread drains the queue, drives the pipeline through [`NodeCore`] and
//!   publishes actions, segments, markers and diagnostics;
//! - the spinner thread does ros2-client's discovery bookkeeping.
//!
//! Shutdown (the stop flag, set by SIGINT/SIGTERM in `owas node`): the queue is closed, the
//! inference thread decides what is left, flushes the pipeline, publishes the remaining
//! decisions and the last segment, and the node lingers briefly so reliable readers get them.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use ros2_client::{Publisher, Subscription};
use rustdds::mio1::{Events, Interest, Poll, Token};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::msg::{ActionSegment, ActionSegmentation, Objects, RosMessage, Skeleton};
use crate::stream::{LogOrder, Pipeline, PipelineStats, RejectCounts};

use super::core::{wall_time, NodeCore, NodeStats, Outputs};
use super::queue::{Input, InputQueue, QueueStats};
use super::{new_node, publisher, spawn_spinner, subscription, NodeConfig};
use crate::msg::std_msgs::{DiagnosticArray, MarkerArray};

/// Everything the node counted, returned when it stops.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct NodeReport {
    /// Node counters (published frames, streams, errors).
    pub node: NodeStats,
    /// Pipeline counters.
    pub pipeline: PipelineStats,
    /// Rejected and skipped input by reason, over all streams.
    pub rejects: RejectCounts,
    /// Back-pressure counters.
    pub queue: QueueStats,
    /// Publish calls that failed.
    pub publish_errors: u64,
    /// Inference step time over the recent steps, p50 and p99, ms.
    pub inference_ms: Option<(f64, f64)>,
}

/// A node running on its own thread (for tests, the replay and the benchmark).
pub struct NodeHandle {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<NodeReport>>>,
}

impl NodeHandle {
    /// Starts a node; returns once its publishers and subscriptions exist.
    pub fn spawn(cfg: NodeConfig, layout: Layout, pipeline: Pipeline) -> Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = std::sync::mpsc::channel();
        let flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("owas-node".into())
            .spawn(move || run_node(&cfg, &layout, pipeline, flag, Some(tx)))
            .map_err(|e| Error::ros("spawning the node thread", e))?;
        match rx.recv_timeout(Duration::from_secs(30)) {
            Ok(()) => Ok(NodeHandle {
                stop,
                thread: Some(thread),
            }),
            // The node thread ended before it was ready: return its error.
            Err(_) => match thread.join() {
                Ok(Err(e)) => Err(e),
                Ok(Ok(_)) => Err(Error::Ros("node stopped before it was ready".into())),
                Err(_) => Err(Error::Ros("node thread panicked".into())),
            },
        }
    }

    /// Asks the node to stop (like SIGINT).
    pub fn stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }

    /// Stops the node and waits for its report.
    pub fn join(mut self) -> Result<NodeReport> {
        self.stop();
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(Error::Ros("node thread panicked".into())),
            None => Err(Error::Ros("node already joined".into())),
        }
    }
}

impl Drop for NodeHandle {
    fn drop(&mut self) {
        self.stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Publishers of the node's outputs.
struct Outs {
    actions: Publisher<ActionSegmentation>,
    segments: Publisher<ActionSegment>,
    markers: Option<Publisher<MarkerArray>>,
    diagnostics: Publisher<DiagnosticArray>,
    errors: u64,
}

impl Outs {
    fn publish_one<M: RosMessage + std::fmt::Debug>(
        errors: &mut u64,
        p: &Publisher<M>,
        m: M,
        what: &str,
    ) {
        if let Err(e) = p.publish(m) {
            *errors += 1;
            if *errors <= 3 {
                tracing::warn!("publishing {what} failed: {e:?}");
            }
        }
    }

    fn publish(&mut self, o: Outputs) {
        if let Some(a) = o.actions {
            Self::publish_one(&mut self.errors, &self.actions, a, "actions");
        }
        for s in o.segments {
            Self::publish_one(&mut self.errors, &self.segments, s, "segment");
        }
        if let (Some(p), Some(m)) = (&self.markers, o.markers) {
            Self::publish_one(&mut self.errors, p, m, "markers");
        }
    }
}

const SKELETON: Token = Token(1);
const OBJECTS: Token = Token(2);

/// Runs the node until `stop` is set; `ready` is told once the topics exist.
///
/// The pipeline must be built for `layout`; the node drives it exactly as the replay does.
pub fn run_node(
    cfg: &NodeConfig,
    layout: &Layout,
    pipeline: Pipeline,
    stop: Arc<AtomicBool>,
    ready: Option<std::sync::mpsc::Sender<()>>,
) -> Result<NodeReport> {
    cfg.validate()?;
    let domain = cfg.domain()?;
    let ctx = super::context(domain)?;
    let mut node = new_node(&ctx, &cfg.namespace, &cfg.name)?;
    let _spinner = spawn_spinner(&mut node)?;

    let t = &cfg.topics;
    let mut skel_sub: Subscription<Skeleton> =
        subscription(&mut node, &cfg.resolve(&t.skeleton), &cfg.input_qos)?;
    let mut obj_sub: Subscription<Objects> =
        subscription(&mut node, &cfg.resolve(&t.objects), &cfg.input_qos)?;
    let outs = Outs {
        actions: publisher(&mut node, &cfg.resolve(&t.actions), &cfg.output_qos)?,
        segments: publisher(&mut node, &cfg.resolve(&t.segments), &cfg.output_qos)?,
        markers: if cfg.markers.enabled {
            Some(publisher(
                &mut node,
                &cfg.resolve(&t.markers),
                &cfg.output_qos,
            )?)
        } else {
            None
        },
        diagnostics: publisher(&mut node, &cfg.resolve(&t.diagnostics), &cfg.output_qos)?,
        errors: 0,
    };

    let mut poll = Poll::new().map_err(|e| Error::ros("mio poll", e))?;
    poll.registry()
        .register(&mut skel_sub, SKELETON, Interest::READABLE)
        .map_err(|e| Error::ros("registering the skeleton subscription", e))?;
    poll.registry()
        .register(&mut obj_sub, OBJECTS, Interest::READABLE)
        .map_err(|e| Error::ros("registering the objects subscription", e))?;

    let bp = cfg.backpressure;
    let queue = Arc::new(InputQueue::new(
        bp.policy,
        bp.max_queued_frames,
        bp.max_queued_objects,
        pipeline.config().hop,
    ));
    let core = NodeCore::new(cfg, layout, pipeline);
    let worker = {
        let queue = queue.clone();
        let cfg = cfg.clone();
        let hw = format!("{}{}", node.namespace(), cfg.name);
        std::thread::Builder::new()
            .name("owas-infer".into())
            .spawn(move || inference_loop(&cfg, core, outs, &queue, &hw))
            .map_err(|e| Error::ros("spawning the inference thread", e))?
    };

    tracing::info!(
        node = %node.fully_qualified_name(),
        domain,
        skeleton = %cfg.resolve(&t.skeleton),
        objects = %cfg.resolve(&t.objects),
        actions = %cfg.resolve(&t.actions),
        "owas node running"
    );
    if let Some(tx) = ready {
        let _ = tx.send(());
    }

    let mut events = Events::with_capacity(16);
    while !stop.load(Ordering::SeqCst) {
        if let Err(e) = poll.poll(&mut events, Some(Duration::from_millis(50))) {
            if e.kind() != std::io::ErrorKind::Interrupted {
                tracing::warn!("poll: {e}");
            }
        }
        // Edge-triggered readiness: drain both subscriptions every round, whatever fired.
        take_round(&skel_sub, &obj_sub, &queue);
    }
    tracing::info!("owas node stopping: flushing the pipeline");
    take_round(&skel_sub, &obj_sub, &queue);
    queue.close();
    let report = worker
        .join()
        .map_err(|_| Error::Ros("inference thread panicked".into()))?;
    // Let the DDS thread deliver the last reliable samples before the writers go away.
    std::thread::sleep(Duration::from_millis(300));
    node.stop_spinner();
    let mut report = report;
    report.queue = queue.stats();
    tracing::info!(
        frames = report.pipeline.frames_decided,
        skipped = report.queue.frames_skipped_backpressure,
        "owas node stopped"
    );
    Ok(report)
}

/// Takes everything both subscriptions hold and queues it in publication order: by the
/// samples' source timestamps (the publishers' send times), skeleton first on equal times.
/// A bag played into the node is published in log-time order, so the node sees it in the
/// order the replay feeds it however the samples were batched on the way; draining one topic
/// wholly before the other would let a burst of skeletons run ahead of their objects. A
/// sample without a source timestamp is placed by its header stamp.
fn take_round(skel: &Subscription<Skeleton>, objs: &Subscription<Objects>, queue: &InputQueue) {
    let now = Instant::now();
    // The replay's reorder buffer, unbounded over one round: released by send time, ties in
    // push order (skeletons are pushed first).
    let mut order = LogOrder::new(usize::MAX);
    let send_ns = |t: i64| u64::try_from(t).unwrap_or(0);
    for (m, t) in drain(skel, queue, |m| m.header.stamp.to_nanos()) {
        order.push(send_ns(t), Input::Skeleton(m, now));
    }
    for (m, t) in drain(objs, queue, |m| m.header.stamp.to_nanos()) {
        order.push(send_ns(t), Input::Objects(m, now));
    }
    for (_, input) in order.drain() {
        queue.push(input);
    }
}

/// Takes every sample a subscription holds (at most a few rounds' worth: the DDS history is
/// keep-last), each with its send time in ns (`stamp` of the message when the sample has no
/// source timestamp); undecodable samples are counted and skipped.
fn drain<M: 'static + serde::de::DeserializeOwned>(
    sub: &Subscription<M>,
    queue: &InputQueue,
    stamp: impl Fn(&M) -> i64,
) -> Vec<(M, i64)> {
    let mut out = Vec::new();
    loop {
        match sub.take() {
            Ok(Some((m, info))) => {
                let sent = info
                    .source_timestamp()
                    .map_or_else(|| stamp(&m), |t| t.to_nanos());
                out.push((m, sent));
            }
            Ok(None) => break,
            Err(e) => {
                queue.count_decode_error();
                let n = queue.stats().decode_errors;
                if n <= 3 {
                    tracing::warn!("sample dropped: {e:?}");
                }
                // A sample that cannot be decoded is consumed; go on with the next one, but
                // return now and then so a flood of garbage cannot starve the loop.
                if n % 1024 == 0 {
                    break;
                }
            }
        }
    }
    out
}

fn inference_loop(
    cfg: &NodeConfig,
    mut core: NodeCore,
    mut outs: Outs,
    queue: &InputQueue,
    hardware_id: &str,
) -> NodeReport {
    let gap = Duration::from_secs_f64(cfg.stream_gap_s);
    let period = Duration::from_secs_f64(cfg.diagnostics_period_s);
    let mut next_diag = Instant::now() + period;
    loop {
        let batch = queue.pop_all(Duration::from_millis(20));
        let Some(batch) = batch else { break };
        for input in batch {
            let o = core.handle(input);
            outs.publish(o);
        }
        let now = Instant::now();
        if core.stream_open() && core.last_input().is_some_and(|t| now - t > gap) {
            tracing::info!("no input for {:.1} s: ending the stream", gap.as_secs_f64());
            let o = core.end_stream();
            outs.publish(o);
        }
        if now >= next_diag {
            next_diag = now + period;
            let d = core.diagnostics(wall_time(), &queue.stats(), hardware_id);
            Outs::publish_one(&mut outs.errors, &outs.diagnostics, d, "diagnostics");
        }
    }
    let o = core.end_stream();
    outs.publish(o);
    let d = core.diagnostics(wall_time(), &queue.stats(), hardware_id);
    Outs::publish_one(&mut outs.errors, &outs.diagnostics, d, "diagnostics");
    NodeReport {
        node: core.stats(),
        pipeline: core.pipeline().stats(),
        rejects: core.total_rejects(),
        queue: queue.stats(),
        publish_errors: outs.errors,
        inference_ms: core.inference_ms(),
    }
}
