//! The ros2-client node: participant, subscriptions, publishers and threads around
//! [`NodeCore`].
//!
//! Threads:
//! - the calling thread takes samples off the two subscriptions (mio poll), turns tracker
//!   messages into owas_msgs ([`Sources`]) and puts them in the bounded [`InputQueue`]; it
//!   never waits for inference;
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

use ros2_client::parameters::ParameterValue;
use ros2_client::rcl_interfaces as rcl;
use ros2_client::{Name, Node, Publisher, Server, ServiceMapping, ServiceTypeName, Subscription};
use rustdds::mio1::{Events, Interest, Poll, Token};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::msg::{ActionSegment, ActionSegmentation, Objects, RosMessage, Skeleton};
use crate::stream::{LogOrder, Pipeline, PipelineStats, RejectCounts};

use super::core::{wall_time, NodeCore, NodeStats, Outputs};
use super::params::{parameter_event, LiveSettings, ParamStats, Params};
use super::queue::{Input, InputQueue, QueueStats};
use super::sources::{ObjectsFormat, SkeletonFormat, SourceStats, Sources};
use super::{new_node, publisher, spawn_spinner, subscription, NodeConfig};
use crate::msg::std_msgs::{Clock, DiagnosticArray, KeyValue, MarkerArray, PoseArray, TFMessage};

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
    /// Parameter service requests, sets applied and refused.
    #[serde(default)]
    pub parameters: ParamStats,
    /// What the input sources made and ignored (tracker messages, the body followed).
    #[serde(default)]
    pub sources: SourceStats,
    /// Publishers on the input topics whose QoS cannot serve the node's subscriptions.
    #[serde(default)]
    pub incompatible_qos_publishers: u64,
    /// Subscriptions on the output topics that request what the node's publishers do not
    /// offer (transient-local durability, say), so they get nothing.
    #[serde(default)]
    pub incompatible_qos_subscriptions: u64,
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
    // Shared with the main loop, which watches their matches (QosWatch).
    actions: Arc<Publisher<ActionSegmentation>>,
    segments: Arc<Publisher<ActionSegment>>,
    markers: Option<Arc<Publisher<MarkerArray>>>,
    diagnostics: Arc<Publisher<DiagnosticArray>>,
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
const CLOCK: Token = Token(3);
const PARAMS: Token = Token(4);

type Srv<Req, Resp> = Server<Req, Resp>;

/// The six `rcl_interfaces` parameter services (see [`super::params`] for why the node
/// serves them itself).
struct ParamServices {
    get: Srv<rcl::GetParametersRequest, rcl::GetParametersResponse>,
    get_types: Srv<rcl::GetParameterTypesRequest, rcl::GetParameterTypesResponse>,
    set: Srv<rcl::SetParametersRequest, rcl::SetParametersResponse>,
    set_atomically: Srv<rcl::SetParametersRequest, rcl::SetParametersAtomicallyResponse>,
    list: Srv<rcl::ListParametersRequest, rcl::ListParametersResponse>,
    describe: Srv<rcl::DescribeParametersRequest, rcl::DescribeParametersResponse>,
    events: Publisher<ros2_client::parameters::raw::ParameterEvent>,
}

impl ParamServices {
    fn new(node: &mut Node, ctx: &ros2_client::Context) -> Result<Self> {
        let fqn = node.fully_qualified_name();
        // rclcpp's service QoS: reliable, volatile, keep last 10.
        let qos = super::QosConfig::reliable().profile();
        macro_rules! server {
            ($srv:literal, $ty:literal) => {{
                let name = Name::new(&fqn, $srv)
                    .map_err(|e| Error::Ros(format!("service name {fqn}/{}: {e:?}", $srv)))?;
                node.create_server(
                    ServiceMapping::Enhanced,
                    &name,
                    &ServiceTypeName::new("rcl_interfaces", $ty),
                    qos.clone(),
                    qos.clone(),
                )
                .map_err(|e| Error::ros(format!("parameter service {fqn}/{}", $srv), e))?
            }};
        }
        Ok(ParamServices {
            get: server!("get_parameters", "GetParameters"),
            get_types: server!("get_parameter_types", "GetParameterTypes"),
            set: server!("set_parameters", "SetParameters"),
            set_atomically: server!("set_parameters_atomically", "SetParametersAtomically"),
            list: server!("list_parameters", "ListParameters"),
            describe: server!("describe_parameters", "DescribeParameters"),
            events: node
                .create_publisher(&ctx.get_parameter_events_topic(), None)
                .map_err(|e| Error::ros("publisher on /parameter_events", e))?,
        })
    }

    fn register(&mut self, poll: &Poll) -> Result<()> {
        let servers: [&mut dyn rustdds::mio1::event::Source; 6] = [
            &mut self.get,
            &mut self.get_types,
            &mut self.set,
            &mut self.set_atomically,
            &mut self.list,
            &mut self.describe,
        ];
        for s in servers {
            poll.registry()
                .register(s, PARAMS, Interest::READABLE)
                .map_err(|e| Error::ros("registering a parameter service", e))?;
        }
        Ok(())
    }

    /// Answers every pending request; returns the live settings when a set changed them.
    fn serve(&self, params: &mut Params, fqn: &str) -> Option<LiveSettings> {
        let mut changed: Vec<(String, ParameterValue)> = Vec::new();
        macro_rules! each {
            ($srv:expr, |$req:ident| $answer:expr) => {
                loop {
                    match $srv.receive_request() {
                        Ok(Some((id, $req))) => {
                            params.count_request();
                            let resp = $answer;
                            if let Err(e) = $srv.send_response(id, resp) {
                                tracing::warn!("parameter service response failed: {e:?}");
                            }
                        }
                        Ok(None) => break,
                        Err(e) => {
                            tracing::warn!("parameter service request unreadable: {e:?}");
                            break;
                        }
                    }
                }
            };
        }
        each!(self.list, |req| rcl::ListParametersResponse {
            result: params.list(&req.prefixes, req.depth),
        });
        each!(self.get, |req| rcl::GetParametersResponse {
            values: req
                .names
                .iter()
                .map(|n| params
                    .get(n)
                    .cloned()
                    .unwrap_or(ParameterValue::NotSet)
                    .into())
                .collect(),
        });
        each!(self.get_types, |req| rcl::GetParameterTypesResponse {
            values: req
                .names
                .iter()
                .map(|n| {
                    params
                        .get(n)
                        .map_or(0, ParameterValue::to_parameter_type_raw)
                })
                .collect(),
        });
        each!(self.describe, |req| rcl::DescribeParametersResponse {
            values: req.names.iter().map(|n| params.describe(n)).collect(),
        });
        each!(self.set, |req| rcl::SetParametersResponse {
            results: req
                .parameter
                .into_iter()
                .map(|p| {
                    let name = p.name.clone();
                    match params.set(&p.name, p.value.into()) {
                        Ok(v) => {
                            changed.push((name, v));
                            ok_result()
                        }
                        Err(why) => refused(why),
                    }
                })
                .collect(),
        });
        each!(self.set_atomically, |req| {
            let list = req
                .parameter
                .into_iter()
                .map(|p| (p.name, ParameterValue::from(p.value)))
                .collect();
            rcl::SetParametersAtomicallyResponse {
                result: match params.set_atomically(list) {
                    Ok(v) => {
                        changed.extend(v);
                        ok_result()
                    }
                    Err(why) => refused(why),
                },
            }
        });
        if changed.is_empty() {
            return None;
        }
        for (name, value) in &changed {
            tracing::info!(parameter = %name, value = ?value, "parameter set");
        }
        let event = parameter_event(fqn, wall_time(), changed);
        if let Err(e) = self.events.publish(event) {
            tracing::warn!("publishing the parameter event failed: {e:?}");
        }
        Some(params.live())
    }
}

fn ok_result() -> ros2_client::parameters::raw::SetParametersResult {
    ros2_client::parameters::raw::SetParametersResult {
        successful: true,
        reason: String::new(),
    }
}

fn refused(reason: String) -> ros2_client::parameters::raw::SetParametersResult {
    ros2_client::parameters::raw::SetParametersResult {
        successful: false,
        reason,
    }
}

/// The `/clock` subscription, registered with `poll`; `None` (logged) if it cannot be made.
fn clock_subscription(node: &mut Node, poll: &Poll) -> Option<Subscription<Clock>> {
    let made = subscription::<Clock>(node, "/clock", &super::QosConfig::sensor_data()).and_then(
        |mut s| {
            poll.registry()
                .register(&mut s, CLOCK, Interest::READABLE)
                .map_err(|e| Error::ros("registering the /clock subscription", e))?;
            Ok(s)
        },
    );
    match made {
        Ok(s) => Some(s),
        Err(e) => {
            tracing::warn!("no /clock subscription, diagnostics stay on the wall clock: {e}");
            None
        }
    }
}

/// The latest `/clock` time in ns, or -1 before any.
#[derive(Debug, Default)]
struct SimClock(std::sync::atomic::AtomicI64);

impl SimClock {
    fn now(&self) -> Option<i64> {
        let ns = self.0.load(Ordering::Relaxed);
        (ns >= 0).then_some(ns)
    }
}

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
    // Before any DDS entity exists: a source that does not fit the layout is a config error.
    let mut sources = Sources::new(&cfg.sources, layout)?;
    let domain = cfg.domain()?;
    let ctx = super::context(domain)?;
    let mut node = new_node(&ctx, &cfg.namespace, &cfg.name)?;
    let spinner = spawn_spinner(&mut node)?;
    let fqn = node.fully_qualified_name();
    let _rosout = super::rosout::Installed::new(node.logging_handle());
    let mut params = Params::new(cfg, &pipeline)?;
    let mut services = ParamServices::new(&mut node, &ctx)?;
    let sim_clock = Arc::new(SimClock(std::sync::atomic::AtomicI64::new(-1)));
    // ros2-client's spinner declares /clock with another type (builtin_interfaces/Time), so
    // our rosgraph_msgs/Clock reader makes rustdds log an inconsistent topic: it is created
    // only once use_sim_time is on.
    let mut clock_sub: Option<Subscription<Clock>> = None;
    let t = &cfg.topics;
    let mut skel_sub = SkeletonSub::new(&mut node, cfg)?;
    let mut obj_sub = ObjectsSub::new(&mut node, cfg)?;
    let outs = Outs {
        actions: Arc::new(publisher(
            &mut node,
            &cfg.resolve(&t.actions),
            &cfg.output_qos,
        )?),
        segments: Arc::new(publisher(
            &mut node,
            &cfg.resolve(&t.segments),
            &cfg.output_qos,
        )?),
        markers: if cfg.markers.enabled {
            Some(Arc::new(publisher(
                &mut node,
                &cfg.resolve(&t.markers),
                &cfg.output_qos,
            )?))
        } else {
            None
        },
        diagnostics: Arc::new(publisher(
            &mut node,
            &cfg.resolve(&t.diagnostics),
            &cfg.output_qos,
        )?),
        errors: 0,
    };

    let mut poll = Poll::new().map_err(|e| Error::ros("mio poll", e))?;
    skel_sub
        .register(&poll)
        .map_err(|e| Error::ros("registering the skeleton subscription", e))?;
    obj_sub
        .register(&poll)
        .map_err(|e| Error::ros("registering the objects subscription", e))?;
    services.register(&poll)?;
    if params.live().use_sim_time {
        clock_sub = clock_subscription(&mut node, &poll);
    }

    let bp = cfg.backpressure;
    let queue = Arc::new(InputQueue::new(
        bp.policy,
        bp.max_queued_frames,
        bp.max_queued_objects,
        pipeline.config().hop,
    ));
    let core = NodeCore::new(cfg, layout, pipeline);
    let (live_tx, live_rx) = std::sync::mpsc::channel::<LiveSettings>();
    let param_stats = Arc::new(std::sync::Mutex::new(ParamStats::default()));
    let source_stats = Arc::new(std::sync::Mutex::new(sources.stats()));
    let incompatible = Arc::new(Incompatible::default());
    let q = |topic: &String| cfg.qualify(&cfg.resolve(topic));
    let mut watched = vec![
        (q(&t.skeleton), Endpoint::Skeleton),
        (q(&t.objects), Endpoint::Objects),
        (q(&t.actions), Endpoint::output(&outs.actions)),
        (q(&t.segments), Endpoint::output(&outs.segments)),
        (q(&t.diagnostics), Endpoint::output(&outs.diagnostics)),
    ];
    if let Some(m) = &outs.markers {
        watched.push((q(&t.markers), Endpoint::output(m)));
    }
    let mut qos_watch = QosWatch::new(
        watched,
        cfg.input_qos.reliability,
        cfg.output_qos.reliability,
    );
    let worker = {
        let queue = queue.clone();
        let hw = format!("{}{}", node.namespace(), cfg.name);
        let ctl = Control {
            live: params.live(),
            updates: live_rx,
            sim_clock: sim_clock.clone(),
            param_stats: param_stats.clone(),
            source_stats: source_stats.clone(),
            incompatible: incompatible.clone(),
            report_sources: cfg.sources != super::sources::SourcesConfig::default(),
            // An owas skeleton is one body: there is nothing to choose.
            body_rule: match cfg.sources.skeleton.format {
                SkeletonFormat::Owas => None,
                _ => Some(cfg.sources.skeleton.body),
            },
        };
        std::thread::Builder::new()
            .name("owas-infer".into())
            .spawn(move || inference_loop(core, outs, &queue, &hw, ctl))
            .map_err(|e| Error::ros("spawning the inference thread", e))?
    };

    tracing::info!(
        node = %node.fully_qualified_name(),
        domain,
        skeleton = %cfg.resolve(&t.skeleton),
        skeleton_format = ?cfg.sources.skeleton.format,
        objects = %cfg.resolve(&t.objects),
        objects_format = ?cfg.sources.objects.format,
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
        take_round(&skel_sub, &obj_sub, &mut sources, &queue);
        if let Ok(mut st) = source_stats.lock() {
            *st = sources.stats();
        }
        if let Some([p, s]) = qos_watch.check(&node, &skel_sub, &obj_sub) {
            incompatible.publishers.store(p, Ordering::Relaxed);
            incompatible.subscriptions.store(s, Ordering::Relaxed);
        }
        if let Some(c) = &clock_sub {
            while let Ok(Some((m, _))) = c.take() {
                sim_clock.0.store(m.clock.to_nanos(), Ordering::Relaxed);
            }
        }
        if let Some(live) = services.serve(&mut params, &fqn) {
            if live.use_sim_time && clock_sub.is_none() {
                clock_sub = clock_subscription(&mut node, &poll);
            }
            let bp = live.backpressure;
            queue.set_limits(bp.policy, bp.max_queued_frames, bp.max_queued_objects);
            let _ = live_tx.send(live);
        }
        if let Ok(mut st) = param_stats.lock() {
            *st = params.stats();
        }
    }
    tracing::info!("owas node stopping: flushing the pipeline");
    take_round(&skel_sub, &obj_sub, &mut sources, &queue);
    for sk in sources.flush_tf(Instant::now() + Duration::from_secs(3600)) {
        queue.push(Input::Skeleton(sk, Instant::now()));
    }
    if let Ok(mut st) = source_stats.lock() {
        *st = sources.stats();
    }
    queue.close();
    let report = worker
        .join()
        .map_err(|_| Error::Ros("inference thread panicked".into()))?;
    // Let the DDS thread deliver the last reliable samples before the writers go away.
    std::thread::sleep(Duration::from_millis(300));
    // Dropping the node stops its spinner; waiting for that releases the participant before
    // this returns. (`stop_spinner` as well would make the drop log an error about the
    // spinner's closed channel.)
    drop(services);
    drop(clock_sub);
    drop(skel_sub);
    drop(obj_sub);
    drop(_rosout);
    drop(node);
    if spinner.join().is_err() {
        tracing::warn!("the ROS spinner thread panicked");
    }
    let mut report = report;
    report.queue = queue.stats();
    report.parameters = params.stats();
    report.sources = sources.stats();
    report.incompatible_qos_publishers = incompatible.publishers.load(Ordering::Relaxed);
    report.incompatible_qos_subscriptions = incompatible.subscriptions.load(Ordering::Relaxed);
    tracing::info!(
        frames = report.pipeline.frames_decided,
        skipped = report.queue.frames_skipped_backpressure,
        "owas node stopped"
    );
    Ok(report)
}

/// The skeleton subscription, of the type the source's format names.
enum SkeletonSub {
    Owas(Subscription<Skeleton>),
    Tf(Subscription<TFMessage>),
    Markers(Subscription<MarkerArray>),
}

impl SkeletonSub {
    fn new(node: &mut Node, cfg: &NodeConfig) -> Result<Self> {
        let topic = cfg.resolve(&cfg.topics.skeleton);
        let q = &cfg.input_qos;
        Ok(match cfg.sources.skeleton.format {
            SkeletonFormat::Owas => SkeletonSub::Owas(subscription(node, &topic, q)?),
            SkeletonFormat::Tf => SkeletonSub::Tf(subscription(node, &topic, q)?),
            SkeletonFormat::Markers => SkeletonSub::Markers(subscription(node, &topic, q)?),
        })
    }

    /// Publishers matched.
    fn matched(&self, node: &Node) -> usize {
        match self {
            SkeletonSub::Owas(s) => s.get_publisher_count(node),
            SkeletonSub::Tf(s) => s.get_publisher_count(node),
            SkeletonSub::Markers(s) => s.get_publisher_count(node),
        }
    }

    fn register(&mut self, poll: &Poll) -> std::io::Result<()> {
        let r = poll.registry();
        match self {
            SkeletonSub::Owas(s) => r.register(s, SKELETON, Interest::READABLE),
            SkeletonSub::Tf(s) => r.register(s, SKELETON, Interest::READABLE),
            SkeletonSub::Markers(s) => r.register(s, SKELETON, Interest::READABLE),
        }
    }
}

/// Peers whose QoS cannot match the node's endpoints, counted by [`QosWatch`].
#[derive(Debug, Default)]
struct Incompatible {
    /// Publishers on the input topics.
    publishers: std::sync::atomic::AtomicU64,
    /// Subscriptions on the output topics.
    subscriptions: std::sync::atomic::AtomicU64,
}

/// The node's endpoint on a watched topic: one of its subscriptions (the peers are
/// publishers) or one of its publishers (the peers are subscriptions), with its match count.
enum Endpoint {
    Skeleton,
    Objects,
    /// An output publisher's matched subscriptions (the publisher is shared with the
    /// inference thread, which publishes on it).
    Output(Box<dyn Fn(&Node) -> usize>),
}

impl Endpoint {
    fn output<M: serde::Serialize + 'static>(p: &Arc<Publisher<M>>) -> Self {
        let p = p.clone();
        Endpoint::Output(Box::new(move |node| p.get_subscription_count(node)))
    }

    fn is_output(&self) -> bool {
        matches!(self, Endpoint::Output(_))
    }
}

/// Peers that were discovered on the node's topics but do not match. rustdds refuses a
/// pairing whose QoS cannot work (a best-effort publisher for a reliable subscription, a
/// transient-local subscription for a volatile publisher) and ros2-client 0.12 does not pass
/// the DDS incompatible-QoS statuses on, so the node compares discovery with its matches
/// every second: a difference that lasts two checks is a QoS mismatch, logged and counted as
/// rclcpp does with the statuses.
struct QosWatch {
    watched: Vec<Watched>,
    input_reliability: super::Reliability,
    output_reliability: super::Reliability,
    /// Incompatible publishers (on inputs) and subscriptions (on outputs) so far.
    totals: [u64; 2],
    next: Instant,
}

struct Watched {
    topic: String,
    endpoint: Endpoint,
    previous: usize,
    reported: usize,
}

impl QosWatch {
    fn new(
        topics: Vec<(String, Endpoint)>,
        input_reliability: super::Reliability,
        output_reliability: super::Reliability,
    ) -> Self {
        QosWatch {
            watched: topics
                .into_iter()
                .map(|(topic, endpoint)| Watched {
                    topic,
                    endpoint,
                    previous: 0,
                    reported: 0,
                })
                .collect(),
            input_reliability,
            output_reliability,
            totals: [0; 2],
            next: Instant::now() + Duration::from_secs(1),
        }
    }

    /// The counts so far (publishers, subscriptions), when a check ran.
    fn check(&mut self, node: &Node, skel: &SkeletonSub, objs: &ObjectsSub) -> Option<[u64; 2]> {
        let now = Instant::now();
        if now < self.next {
            return None;
        }
        self.next = now + Duration::from_secs(1);
        for w in &mut self.watched {
            let output = w.endpoint.is_output();
            let discovered = if output {
                node.subscription_count(&w.topic)
            } else {
                node.publisher_count(&w.topic)
            };
            // Asking for the matches before the first one logs an error in ros2-client.
            let matched = match &w.endpoint {
                _ if discovered == 0 => 0,
                Endpoint::Skeleton => skel.matched(node),
                Endpoint::Objects => objs.matched(node),
                Endpoint::Output(count) => count(node),
            };
            let unmatched = discovered.saturating_sub(matched);
            tracing::debug!(topic = %w.topic, discovered, matched, "qos watch");
            let lasting = unmatched.min(w.previous);
            if lasting > w.reported {
                let i = usize::from(output);
                self.totals[i] += (lasting - w.reported) as u64;
                if output {
                    tracing::warn!(
                        "New subscription discovered on topic '{}', requesting incompatible QoS. No messages will be sent to it (the publisher offers {:?}, volatile); {} so far",
                        w.topic,
                        self.output_reliability,
                        self.totals[i]
                    );
                } else {
                    tracing::warn!(
                        "New publisher discovered on topic '{}', offering incompatible QoS. No messages will be received from it (the subscription is {:?}); {} so far",
                        w.topic,
                        self.input_reliability,
                        self.totals[i]
                    );
                }
            }
            w.reported = lasting;
            w.previous = unmatched;
        }
        Some(self.totals)
    }
}

/// The objects subscription, of the type the source's format names.
enum ObjectsSub {
    Owas(Subscription<Objects>),
    Poses(Subscription<PoseArray>),
}

impl ObjectsSub {
    fn new(node: &mut Node, cfg: &NodeConfig) -> Result<Self> {
        let topic = cfg.resolve(&cfg.topics.objects);
        let q = &cfg.input_qos;
        Ok(match cfg.sources.objects.format {
            ObjectsFormat::Owas => ObjectsSub::Owas(subscription(node, &topic, q)?),
            ObjectsFormat::PoseArray => ObjectsSub::Poses(subscription(node, &topic, q)?),
        })
    }

    /// Publishers matched.
    fn matched(&self, node: &Node) -> usize {
        match self {
            ObjectsSub::Owas(s) => s.get_publisher_count(node),
            ObjectsSub::Poses(s) => s.get_publisher_count(node),
        }
    }

    fn register(&mut self, poll: &Poll) -> std::io::Result<()> {
        let r = poll.registry();
        match self {
            ObjectsSub::Owas(s) => r.register(s, OBJECTS, Interest::READABLE),
            ObjectsSub::Poses(s) => r.register(s, OBJECTS, Interest::READABLE),
        }
    }
}

/// Takes everything both subscriptions hold and queues it in publication order: by the
/// samples' source timestamps (the publishers' send times), skeleton first on equal times.
/// A bag played into the node is published in log-time order, so the node sees it in the
/// order the replay feeds it however the samples were batched on the way; draining one topic
/// wholly before the other would let a burst of skeletons run ahead of their objects. A
/// sample without a source timestamp is placed by its header stamp. Tracker messages become
/// owas messages here; a TF frame is queued when the message that completes it is.
fn take_round(skel: &SkeletonSub, objs: &ObjectsSub, sources: &mut Sources, queue: &InputQueue) {
    let now = Instant::now();
    // The replay's reorder buffer, unbounded over one round: released by send time, ties in
    // push order (skeletons are pushed first).
    let mut order = LogOrder::new(usize::MAX);
    let send_ns = |t: i64| u64::try_from(t).unwrap_or(0);
    match skel {
        SkeletonSub::Owas(sub) => {
            for (m, t) in drain(sub, queue, |m| m.header.stamp.to_nanos()) {
                order.push(send_ns(t), Input::Skeleton(sources.skeleton(m), now));
            }
        }
        SkeletonSub::Tf(sub) => {
            let stamp = |m: &TFMessage| {
                m.transforms
                    .first()
                    .map_or(0, |t| t.header.stamp.to_nanos())
            };
            for (m, t) in drain(sub, queue, stamp) {
                for sk in sources.tf(&m, now) {
                    order.push(send_ns(t), Input::Skeleton(sk, now));
                }
            }
        }
        SkeletonSub::Markers(sub) => {
            let stamp =
                |m: &MarkerArray| m.markers.first().map_or(0, |k| k.header.stamp.to_nanos());
            for (m, t) in drain(sub, queue, stamp) {
                if let Some(sk) = sources.markers(&m) {
                    order.push(send_ns(t), Input::Skeleton(sk, now));
                }
            }
        }
    }
    match objs {
        ObjectsSub::Owas(sub) => {
            for (m, t) in drain(sub, queue, |m| m.header.stamp.to_nanos()) {
                order.push(send_ns(t), Input::Objects(m, now));
            }
        }
        ObjectsSub::Poses(sub) => {
            for (m, t) in drain(sub, queue, |m| m.header.stamp.to_nanos()) {
                order.push(send_ns(t), Input::Objects(sources.poses(&m), now));
            }
        }
    }
    for (_, input) in order.drain() {
        queue.push(input);
    }
    // TF frames whose transforms stopped (the last of a stream) follow what arrived.
    for sk in sources.flush_tf(now) {
        queue.push(Input::Skeleton(sk, now));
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
                if n.is_multiple_of(1024) {
                    break;
                }
            }
        }
    }
    out
}

/// What the inference thread needs besides its core: the live settings and their updates,
/// the simulated clock and the parameter counters for diagnostics.
struct Control {
    live: LiveSettings,
    updates: std::sync::mpsc::Receiver<LiveSettings>,
    sim_clock: Arc<SimClock>,
    param_stats: Arc<std::sync::Mutex<ParamStats>>,
    source_stats: Arc<std::sync::Mutex<SourceStats>>,
    incompatible: Arc<Incompatible>,
    /// Whether the inputs are not plain owas_msgs (then the source counters are reported).
    report_sources: bool,
    /// The multi-person rule, reported when the skeletons come from a tracker.
    body_rule: Option<super::sources::BodyRule>,
}

impl Control {
    /// Applies the settings that arrived since the last call.
    fn apply_updates(&mut self, core: &mut NodeCore) {
        while let Ok(live) = self.updates.try_recv() {
            let p = core.pipeline_mut();
            if let Err(e) = p.set_threshold(live.threshold) {
                tracing::warn!("threshold not applied: {e}");
            }
            if let Err(e) = p.set_smoothing(live.smoothing) {
                tracing::warn!("smoothing not applied: {e}");
            }
            core.set_stream_gap_s(live.stream_gap_s);
            self.live = live;
        }
    }

    /// The stamp of the node's own messages: `/clock` under `use_sim_time` once it ticked.
    fn now(&self) -> crate::msg::Time {
        match (self.live.use_sim_time, self.sim_clock.now()) {
            (true, Some(ns)) => crate::msg::Time::from_nanos(ns),
            _ => wall_time(),
        }
    }

    fn diagnostics(&self, core: &NodeCore, queue: &InputQueue, hw: &str) -> DiagnosticArray {
        let mut d = core.diagnostics(self.now(), &queue.stats(), hw);
        let st = self.param_stats.lock().map(|s| *s).unwrap_or_default();
        if let Some(status) = d.status.first_mut() {
            for (k, v) in [
                ("parameter_requests", st.requests),
                ("parameter_sets_applied", st.sets_applied),
                ("parameter_sets_refused", st.sets_refused),
                (
                    "incompatible_qos_publishers",
                    self.incompatible.publishers.load(Ordering::Relaxed),
                ),
                (
                    "incompatible_qos_subscriptions",
                    self.incompatible.subscriptions.load(Ordering::Relaxed),
                ),
            ] {
                status.values.push(KeyValue {
                    key: k.into(),
                    value: v.to_string(),
                });
            }
            if let Some(rule) = self.body_rule {
                status.values.push(KeyValue {
                    key: "body_rule".into(),
                    value: serde_json::to_value(rule)
                        .ok()
                        .and_then(|v| v.as_str().map(str::to_string))
                        .unwrap_or_default(),
                });
            }
            if self.report_sources {
                let st = self.source_stats.lock().map(|s| *s).unwrap_or_default();
                for (k, v) in st.key_values() {
                    status.values.push(KeyValue {
                        key: k.into(),
                        value: v,
                    });
                }
            }
        }
        d
    }
}

fn inference_loop(
    mut core: NodeCore,
    mut outs: Outs,
    queue: &InputQueue,
    hardware_id: &str,
    mut ctl: Control,
) -> NodeReport {
    let mut next_diag = Instant::now() + Duration::from_secs_f64(ctl.live.diagnostics_period_s);
    loop {
        ctl.apply_updates(&mut core);
        let gap = Duration::from_secs_f64(ctl.live.stream_gap_s);
        let period = Duration::from_secs_f64(ctl.live.diagnostics_period_s);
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
            let d = ctl.diagnostics(&core, queue, hardware_id);
            Outs::publish_one(&mut outs.errors, &outs.diagnostics, d, "diagnostics");
        }
    }
    let o = core.end_stream();
    outs.publish(o);
    let d = ctl.diagnostics(&core, queue, hardware_id);
    Outs::publish_one(&mut outs.errors, &outs.diagnostics, d, "diagnostics");
    NodeReport {
        node: core.stats(),
        pipeline: core.pipeline().stats(),
        rejects: core.total_rejects(),
        queue: queue.stats(),
        publish_errors: outs.errors,
        inference_ms: core.inference_ms(),
        parameters: ParamStats::default(),
        sources: SourceStats::default(),
        incompatible_qos_publishers: 0,
        incompatible_qos_subscriptions: 0,
    }
}
