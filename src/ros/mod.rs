//! The ROS 2 node (`owas node`) and everything else that speaks DDS.
//!
//! - [`NodeConfig`]: names, topics, remaps, QoS, back-pressure and stream-restart knobs (the
//!   `node:` section of a runtime config).
//! - [`core`]: the DDS-free heart of the node ([`NodeCore`]): it drives the one online
//!   [`crate::stream::Pipeline`] exactly as the replay does, closes segments, builds markers
//!   and diagnostics, and never stops on bad input.
//! - [`queue`]: the bounded input queue between the DDS thread and the inference thread,
//!   with the configurable overload policy.
//! - [`node`]: the ros2-client node (participant, topics, threads, signals).
//! - [`publish`]: publishing a bag's inputs and owas's outputs (for `owas replay --publish`).
//! - [`std_msgs`]: `visualization_msgs/MarkerArray` and `diagnostic_msgs/DiagnosticArray`.
//!
//! Every DDS participant is built for an explicit domain ([`domain_id`]): ros2-client's
//! `Context::new` would ignore `ROS_DOMAIN_ID`.

pub mod args;
pub mod core;
pub mod node;
pub mod params;
pub mod publish;
pub mod queue;
pub mod rosout;
pub mod sources;
pub use crate::msg::std_msgs;

use std::collections::BTreeMap;
use std::time::Duration;

use ros2_client::{Context, MessageTypeName, Name, Node, NodeName, NodeOptions, QosProfile};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::msg::RosMessage;

pub use self::core::{NodeCore, NodeStats, Outputs};
pub use self::node::{run_node, NodeHandle, NodeReport};
pub use self::queue::{InputQueue, Overload, QueueStats};

/// Reliability of a topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reliability {
    /// No retransmission (sensor-data style).
    BestEffort,
    /// Retransmit until acknowledged.
    Reliable,
}

/// QoS of one direction (inputs or outputs). Durability is always volatile: a
/// transient-local reader would never match a volatile writer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QosConfig {
    /// Best effort or reliable.
    pub reliability: Reliability,
    /// Keep-last history depth.
    pub depth: usize,
}

impl QosConfig {
    /// Sensor-data style: best effort, keep last 10.
    pub fn sensor_data() -> Self {
        QosConfig {
            reliability: Reliability::BestEffort,
            depth: 10,
        }
    }
    /// rclpy's usual profile: reliable, keep last 10.
    pub fn reliable() -> Self {
        QosConfig {
            reliability: Reliability::Reliable,
            depth: 10,
        }
    }
    /// The ros2-client profile.
    pub fn profile(&self) -> QosProfile {
        use ros2_client::qos::{Durability, History, WhenFull};
        let base = QosProfile::publisher_default()
            .durability(Durability::Volatile)
            .history(History::KeepLast {
                depth: self.depth.max(1),
            });
        match self.reliability {
            Reliability::BestEffort => base.reliability_best_effort(),
            // A full reliable history waits briefly for acknowledgements rather than failing.
            Reliability::Reliable => {
                base.reliability_reliable(WhenFull::Wait(Duration::from_millis(100)))
            }
        }
    }
}

impl Default for QosConfig {
    fn default() -> Self {
        Self::reliable()
    }
}

/// Topic names (before remapping). Relative names resolve in the node's namespace.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TopicsConfig {
    /// Input `owas_msgs/Skeleton`.
    pub skeleton: String,
    /// Input `owas_msgs/Objects`.
    pub objects: String,
    /// Output `owas_msgs/ActionSegmentation`.
    pub actions: String,
    /// Output `owas_msgs/ActionSegment`, one per closed segment.
    pub segments: String,
    /// Output `visualization_msgs/MarkerArray`.
    pub markers: String,
    /// Output `diagnostic_msgs/DiagnosticArray`.
    pub diagnostics: String,
}

impl TopicsConfig {
    /// The owas topics relative to the node's namespace (`owas/skeleton`, …: `/NS/owas/...`),
    /// `/diagnostics` as usual; for several nodes side by side in one domain.
    pub fn relative() -> Self {
        TopicsConfig {
            skeleton: "owas/skeleton".into(),
            objects: "owas/objects".into(),
            actions: "owas/actions".into(),
            segments: "owas/segments".into(),
            markers: "owas/markers".into(),
            ..Default::default()
        }
    }
}

impl Default for TopicsConfig {
    fn default() -> Self {
        TopicsConfig {
            skeleton: crate::topics::SKELETON_TOPIC.into(),
            objects: crate::topics::OBJECTS_TOPIC.into(),
            actions: crate::topics::ACTIONS_TOPIC.into(),
            segments: crate::topics::SEGMENTS_TOPIC.into(),
            markers: crate::topics::MARKERS_TOPIC.into(),
            diagnostics: "/diagnostics".into(),
        }
    }
}

/// What the node does when inference falls behind the input (see [`queue`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BackpressureConfig {
    /// Overload policy.
    pub policy: Overload,
    /// Most skeleton messages (frames) waiting for the inference thread.
    pub max_queued_frames: usize,
    /// Most objects messages waiting for the inference thread.
    pub max_queued_objects: usize,
}

impl Default for BackpressureConfig {
    fn default() -> Self {
        BackpressureConfig {
            policy: Overload::SkipHops,
            max_queued_frames: 30,
            max_queued_objects: 60,
        }
    }
}

pub use crate::stream::MarkersConfig;

/// The `node:` section of a runtime config: everything about the ROS 2 node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NodeConfig {
    /// Node name.
    pub name: String,
    /// Node namespace (`/` = root).
    pub namespace: String,
    /// DDS domain; `None` = `ROS_DOMAIN_ID`, else 0.
    pub domain_id: Option<u16>,
    /// Topic names.
    pub topics: TopicsConfig,
    /// Topic remaps, `from` → `to` (ROS `from:=to`), applied to the names above.
    pub remap: BTreeMap<String, String>,
    /// QoS of the subscriptions.
    pub input_qos: QosConfig,
    /// QoS of the publications.
    pub output_qos: QosConfig,
    /// Header `frame_id` of the outputs; empty = the runtime config's `frame_id` (what the
    /// replay writes), or the skeleton messages' frame id where there is none.
    pub frame_id: String,
    /// Overload policy between the DDS thread and the inference thread.
    pub backpressure: BackpressureConfig,
    /// No input for this long ends the stream: the pipeline is flushed and the open segment
    /// closed (a publisher that disappeared); the next input starts a new stream.
    pub stream_gap_s: f64,
    /// A skeleton stamp this far before the previous one starts a new stream (a bag that
    /// loops, a restarted publisher); smaller backward steps are rejected and counted.
    pub stamp_reset_s: f64,
    /// Period of `/diagnostics`.
    pub diagnostics_period_s: f64,
    /// Markers.
    pub markers: MarkersConfig,
    /// Stamp the node's own messages with `/clock` (ROS's `use_sim_time` parameter).
    pub use_sim_time: bool,
    /// The message types of the inputs on `topics.skeleton` and `topics.objects`: owas_msgs,
    /// or what body trackers and detectors publish (TF, markers, pose arrays).
    pub sources: sources::SourcesConfig,
}

impl Default for NodeConfig {
    fn default() -> Self {
        NodeConfig {
            name: "owas".into(),
            namespace: "/".into(),
            domain_id: None,
            topics: TopicsConfig::default(),
            remap: BTreeMap::new(),
            input_qos: QosConfig::sensor_data(),
            output_qos: QosConfig::reliable(),
            frame_id: String::new(),
            backpressure: BackpressureConfig::default(),
            stream_gap_s: 2.0,
            stamp_reset_s: 2.0,
            diagnostics_period_s: 1.0,
            markers: MarkersConfig::default(),
            use_sim_time: false,
            sources: sources::SourcesConfig::default(),
        }
    }
}

impl NodeConfig {
    /// The stamp-reset rule in ns (see [`NodeConfig::stamp_reset_s`]).
    pub fn stamp_reset_ns(&self) -> i64 {
        (self.stamp_reset_s * 1e9) as i64
    }

    /// How the node frames its session: its `frame_id` and markers, the stamp-reset rule,
    /// and no reordering (inputs are queued in arrival order, see [`node`]).
    pub fn session_config(&self) -> crate::stream::SessionConfig {
        crate::stream::SessionConfig {
            frame_id: self.frame_id.clone(),
            reorder_window: 0,
            stamp_reset_ns: Some(self.stamp_reset_ns()),
            markers: self.markers.clone(),
        }
    }

    /// Checks names and knobs.
    pub fn validate(&self) -> Result<()> {
        NodeName::new(&self.namespace, &self.name).map_err(|e| {
            Error::Config(format!(
                "bad node name `{}` in namespace `{}`: {e:?}",
                self.name, self.namespace
            ))
        })?;
        for t in [
            &self.topics.skeleton,
            &self.topics.objects,
            &self.topics.actions,
            &self.topics.segments,
            &self.topics.markers,
            &self.topics.diagnostics,
        ] {
            topic_name(&self.resolve(t))?;
        }
        self.sources.validate()?;
        if self.backpressure.max_queued_frames == 0 || self.backpressure.max_queued_objects == 0 {
            return Err(Error::Config(
                "node backpressure queue sizes must be >= 1".into(),
            ));
        }
        for (what, v) in [
            ("stream_gap_s", self.stream_gap_s),
            ("stamp_reset_s", self.stamp_reset_s),
            ("diagnostics_period_s", self.diagnostics_period_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::Config(format!("node {what} must be > 0, got {v}")));
            }
        }
        Ok(())
    }

    /// Adds remaps given as ROS `from:=to` strings.
    pub fn add_remaps<'a>(&mut self, rules: impl IntoIterator<Item = &'a str>) -> Result<()> {
        for r in rules {
            let (from, to) = r
                .split_once(":=")
                .ok_or_else(|| Error::Config(format!("remap `{r}` is not of the form from:=to")))?;
            if from.is_empty() || to.is_empty() {
                return Err(Error::Config(format!("remap `{r}` has an empty side")));
            }
            self.remap.insert(from.to_string(), to.to_string());
        }
        Ok(())
    }

    /// The name a topic is remapped to (the name itself without a rule). A rule matches the
    /// name as written or as resolved in the namespace.
    pub fn resolve(&self, topic: &str) -> String {
        let full = self.qualify(topic);
        for (from, to) in &self.remap {
            if from == topic || self.qualify(from) == full {
                return to.clone();
            }
        }
        topic.to_string()
    }

    /// The fully qualified form of a topic name in the node's namespace.
    pub fn qualify(&self, topic: &str) -> String {
        if topic.starts_with('/') {
            topic.to_string()
        } else if self.namespace == "/" || self.namespace.is_empty() {
            format!("/{topic}")
        } else {
            format!("{}/{topic}", self.namespace.trim_end_matches('/'))
        }
    }

    /// The DDS domain: the configured one, else `ROS_DOMAIN_ID`, else 0.
    pub fn domain(&self) -> Result<u16> {
        match self.domain_id {
            Some(d) => Ok(d),
            None => domain_id(),
        }
    }
}

/// The DDS domain from `ROS_DOMAIN_ID` (0 when unset or empty).
pub fn domain_id() -> Result<u16> {
    match std::env::var("ROS_DOMAIN_ID") {
        Ok(s) if !s.trim().is_empty() => {
            let d: u16 = s
                .trim()
                .parse()
                .map_err(|_| Error::Config(format!("ROS_DOMAIN_ID `{s}` is not a number")))?;
            // RTPS port arithmetic leaves room for domains 0..=232 only.
            if d > 232 {
                return Err(Error::Config(format!(
                    "ROS_DOMAIN_ID {d} is out of range 0..=232"
                )));
            }
            Ok(d)
        }
        _ => Ok(0),
    }
}

/// A ros2-client context on `domain` (`Context::new` would always use domain 0).
pub fn context(domain: u16) -> Result<Context> {
    let dp = rustdds::DomainParticipantBuilder::new(domain)
        .build()
        .map_err(|e| Error::ros(format!("DDS participant on domain {domain}"), e))?;
    Context::from_domain_participant(dp)
        .map_err(|e| Error::ros(format!("ROS 2 context on domain {domain}"), e))
}

/// A node named `name` in `namespace`, with a `/rosout` publisher ([`rosout`]) and without
/// ros2-client's parameter services (the owas node serves its own, see [`params`]).
pub fn new_node(ctx: &Context, namespace: &str, name: &str) -> Result<Node> {
    let nn = NodeName::new(namespace, name)
        .map_err(|e| Error::Config(format!("bad node name `{namespace}` `{name}`: {e:?}")))?;
    ctx.new_node(
        nn,
        NodeOptions::new()
            .enable_rosout(true)
            .start_parameter_services(false),
    )
    .map_err(|e| Error::ros(format!("creating node {name}"), e))
}

/// Runs the node's spinner (discovery and matching bookkeeping, needed for publisher and
/// subscription counts) on its own thread; it ends when the node is dropped.
pub fn spawn_spinner(node: &mut Node) -> Result<std::thread::JoinHandle<()>> {
    let spinner = node.spinner().map_err(|e| Error::ros("node spinner", e))?;
    std::thread::Builder::new()
        .name("ros-spinner".into())
        .spawn(move || {
            if let Err(e) = futures::executor::block_on(spinner.spin()) {
                tracing::warn!("ROS spinner ended: {e:?}");
            }
        })
        .map_err(|e| Error::ros("spawning the spinner thread", e))
}

/// Waits until `count()` is positive or `timeout` passes; returns whether it became positive.
/// Every wait for DDS matching is bounded: an incompatible peer never matches.
pub fn wait_until(timeout: Duration, mut count: impl FnMut() -> bool) -> bool {
    let end = std::time::Instant::now() + timeout;
    loop {
        if count() {
            return true;
        }
        if std::time::Instant::now() >= end {
            return false;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Parses a topic name (absolute `/a/b` or relative `a/b`).
pub fn topic_name(topic: &str) -> Result<Name> {
    Name::parse(topic).map_err(|e| Error::Config(format!("bad topic name `{topic}`: {e:?}")))
}

/// The DDS type name of a message type (`owas_msgs/msg/Skeleton` → package and type).
pub fn type_name<M: RosMessage>() -> MessageTypeName {
    let mut parts = M::TYPE_NAME.split('/');
    let pkg = parts.next().unwrap_or("");
    let ty = parts.next_back().unwrap_or("");
    MessageTypeName::new(pkg, ty)
}

/// Creates a typed publisher on `topic`.
pub fn publisher<M: RosMessage>(
    node: &mut Node,
    topic: &str,
    qos: &QosConfig,
) -> Result<ros2_client::Publisher<M>> {
    let q = qos.profile();
    let t = node
        .create_topic(&topic_name(topic)?, type_name::<M>(), &q)
        .map_err(|e| Error::ros(format!("topic {topic}"), e))?;
    node.create_publisher(&t, Some(q))
        .map_err(|e| Error::ros(format!("publisher on {topic}"), e))
}

/// Creates a typed subscription on `topic`.
pub fn subscription<M: RosMessage + 'static>(
    node: &mut Node,
    topic: &str,
    qos: &QosConfig,
) -> Result<ros2_client::Subscription<M>> {
    let q = qos.profile();
    let t = node
        .create_topic(&topic_name(topic)?, type_name::<M>(), &q)
        .map_err(|e| Error::ros(format!("topic {topic}"), e))?;
    node.create_subscription(&t, Some(q))
        .map_err(|e| Error::ros(format!("subscription on {topic}"), e))
}

/// Whether this process runs in a network namespace whose only interface is loopback.
///
/// DDS discovery multicasts out of every interface; tests and benchmarks that speak DDS call
/// [`require_loopback_namespace`] so they can never send traffic off the machine.
/// `/proc/self/net/dev` lists the interfaces of the calling process's own namespace.
pub fn in_loopback_namespace() -> bool {
    match std::fs::read_to_string("/proc/self/net/dev") {
        Ok(text) => {
            let ifaces: Vec<&str> = text
                .lines()
                .skip(2)
                .filter_map(|l| l.split(':').next())
                .map(str::trim)
                .filter(|s| !s.is_empty())
                .collect();
            !ifaces.is_empty() && ifaces.iter().all(|i| *i == "lo")
        }
        Err(_) => false,
    }
}

/// Fails unless [`in_loopback_namespace`] (see `scripts/ci_ros.sh` for how to enter one).
pub fn require_loopback_namespace() -> Result<()> {
    if in_loopback_namespace() {
        Ok(())
    } else {
        Err(Error::Ros(
            "refusing to speak DDS outside a loopback-only network namespace; run inside \
             `unshare -n` (see scripts/ci_ros.sh)"
                .into(),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn remaps_match_written_and_resolved_names() {
        let mut c = NodeConfig {
            namespace: "/robot".into(),
            ..Default::default()
        };
        c.add_remaps(["skeleton:=/body/joints", "/owas/actions:=out"])
            .unwrap();
        assert_eq!(c.resolve("skeleton"), "/body/joints");
        assert_eq!(c.resolve("/robot/skeleton"), "/body/joints");
        assert_eq!(c.resolve("/owas/actions"), "out");
        assert_eq!(c.resolve("/owas/objects"), "/owas/objects");
        assert!(c.add_remaps(["nope"]).is_err());
        assert!(c.add_remaps([":=x"]).is_err());
        c.validate().unwrap();
    }

    #[test]
    fn config_parses_from_yaml_with_defaults() {
        let c: NodeConfig = serde_norway::from_str(
            "name: arm\ninput_qos: {reliability: reliable}\nbackpressure: {policy: drop_oldest}\n",
        )
        .unwrap();
        assert_eq!(c.name, "arm");
        assert_eq!(c.input_qos.reliability, Reliability::Reliable);
        assert_eq!(c.input_qos.depth, 10);
        assert_eq!(c.backpressure.policy, Overload::DropOldest);
        assert_eq!(c.output_qos, QosConfig::reliable());
        assert!(serde_norway::from_str::<NodeConfig>("nmae: x\n").is_err());
        let bad = NodeConfig {
            name: "9bad".into(),
            ..Default::default()
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn type_names_split_into_package_and_type() {
        let t = type_name::<crate::msg::Skeleton>();
        assert_eq!(t.package_name(), "owas_msgs");
        assert_eq!(t.type_name(), "Skeleton");
    }
}
