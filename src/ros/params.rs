//! The node's ROS 2 parameters.
//!
//! Every key of the `pipeline`, `novelty`, `cluster` and `node` sections of the runtime
//! config is a declared parameter under its dotted name (`pipeline.hop`,
//! `node.backpressure.policy`), plus ROS's own `use_sim_time`. The values are those the node
//! runs with: the pipeline's settings, and the novelty score and threshold in effect (the
//! model's calibrated ones unless the config overrides them), not the config's `null`s.
//!
//! The node serves the six `rcl_interfaces` parameter services itself rather than through
//! ros2-client's built-in ones, because those describe every parameter as
//! "(description missing, not implemented)" and cannot mark one read-only; `ros2 param
//! describe` should say what a key means and whether it can change while the node runs.
//!
//! What can change live: the novelty threshold, the decision smoothing, the back-pressure
//! policy and bounds, the stream gap, the diagnostics period and `use_sim_time`. Everything
//! else shapes the model's input or the DDS entities and needs a restart; a set of it is
//! refused with that reason, as is a value that does not parse or validate. Both are counted.

use std::collections::BTreeMap;

use ros2_client::parameters::{raw, ParameterValue};
use ros2_client::rcl_interfaces as rcl;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{Error, Result};
use crate::openworld::{ClusterConfig, NoveltyDetector, ScoreKind};
use crate::stream::{Pipeline, PipelineConfig, SmoothingConfig};

use super::{BackpressureConfig, NodeConfig};

/// ROS's own parameter for the `/clock` time source.
pub const USE_SIM_TIME: &str = "use_sim_time";

/// The novelty section as the node runs it: both values resolved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct NoveltyInEffect {
    score: ScoreKind,
    threshold: f32,
}

/// The four sections, as one tree the parameters are the leaves of.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Sections {
    pipeline: PipelineConfig,
    novelty: NoveltyInEffect,
    cluster: ClusterConfig,
    node: NodeConfig,
}

/// The settings that change while the node runs, as the inference thread applies them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiveSettings {
    /// Novelty threshold (novel iff score > threshold).
    pub threshold: f32,
    /// Decision smoothing.
    pub smoothing: SmoothingConfig,
    /// Overload policy and queue bounds.
    pub backpressure: BackpressureConfig,
    /// No input for this long ends the stream.
    pub stream_gap_s: f64,
    /// Period of `/diagnostics`.
    pub diagnostics_period_s: f64,
    /// Stamp diagnostics with `/clock` instead of the wall clock.
    pub use_sim_time: bool,
}

/// Parameter requests answered, by outcome.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ParamStats {
    /// Service requests answered (all six services).
    pub requests: u64,
    /// Parameters set.
    pub sets_applied: u64,
    /// Sets refused (unknown name, not live, wrong type, invalid value).
    pub sets_refused: u64,
}

/// Why a key exists, for `ros2 param describe`. Every parameter has one (a test checks).
fn description(name: &str) -> Option<&'static str> {
    Some(match name {
        USE_SIM_TIME => "Stamp the node's own messages (diagnostics) with /clock (rosgraph_msgs/Clock, as `ros2 bag play --clock` publishes it) instead of the wall clock",
        "pipeline.window" => "Window T in frames: the model sees the last T frames",
        "pipeline.hop" => "Frames between inferences; each inference decides the newest hop frames of its window",
        "pipeline.lookahead" => "Later frames a frame waits for before it is decided (lookahead / fps seconds of latency)",
        "pipeline.start" => "While a stream is younger than one window: pad (copies of the first frame in front), wait or short",
        "pipeline.fusion" => "How the inferences covering a frame before its decision combine: mean (average) or last",
        "pipeline.novelty_pool" => "Frames of the current predicted-class run whose mean novelty score is thresholded (0 or 1 = each frame's own; the thresholds must be calibrated at the same value)",
        "pipeline.smoothing.novel_enter" => "Frames in a row scored novel before the novelty flag turns on (1 = no smoothing)",
        "pipeline.smoothing.novel_exit" => "Frames in a row scored known before the novelty flag turns off (1 = no smoothing)",
        "pipeline.smoothing.min_frames" => "Frames in a row of a new known class before the published label changes (1 = no smoothing)",
        "pipeline.sync.slop_ns" => "Largest |skeleton stamp - objects stamp| that still pairs into one frame, ns",
        "pipeline.sync.max_wait_ns" => "How long (on the skeleton stream) a skeleton waits for its objects before it becomes a frame without them, ns",
        "pipeline.sync.max_pending" => "Most skeletons waiting for their objects at once",
        "pipeline.sync.max_objects_buffer" => "Most objects messages kept for pairing at once",
        "novelty.score" => "Novelty score that is thresholded: max_softmax, max_logit, energy, mahalanobis or knn",
        "novelty.threshold" => "A frame is novel iff its novelty score exceeds this (the model's calibrated value unless configured)",
        "cluster.m" => "Number of pseudo-classes the novel frames are grouped into: auto (found online) or a number (0 = the model's novel classes)",
        "cluster.open.radius" => "m: auto. A novel frame joins the nearest pseudo-class within this many known-class spreads of its centroid",
        "cluster.open.min_support" => "m: auto. Novel frames that must gather within the radius before a pseudo-class opens",
        "cluster.open.horizon" => "m: auto. Novel frames a frame of no pseudo-class waits for its group before it is forgotten",
        "cluster.open.known_margin" => "m: auto. A group opens only if its mean is farther than this many radii from every known class mean",
        "cluster.open.merge" => "m: auto. Pseudo-classes closer than this many radii merge into the older id",
        "cluster.open.max_classes" => "m: auto. Most pseudo-classes open at once",
        "cluster.open.ttl" => "m: auto. A pseudo-class no frame joined for this many novel frames closes; 0 = never",
        "cluster.seed" => "Seed of the clusterer's random choices (k-means++ seeding, reservoir replacement)",
        "cluster.memory" => "Novel features kept for re-fitting, as a uniform sample over the whole stream",
        "cluster.recent" => "Most recent novel features kept for re-fitting, so that a late class is represented",
        "cluster.warmup" => "Novel features seen before the first fit; until then every novel frame gets pseudo-class 0",
        "cluster.refit_every" => "Re-fit the centroids after this many assignments",
        "cluster.n_init" => "K-means restarts per re-fit, besides the warm start",
        "cluster.max_weight" => "Cap on a centroid's sample count in the online update (centroids keep following drift)",
        "cluster.pool" => "A novel frame is clustered by the mean feature of the last this many frames of its novel run (1 = each frame alone)",
        "node.name" => "Node name",
        "node.namespace" => "Node namespace",
        "node.domain_id" => "DDS domain the node runs on",
        "node.topics.skeleton" => "Input topic of the skeletons, of the type node.sources.skeleton.format names (owas_msgs/Skeleton by default)",
        "node.topics.objects" => "Input topic of the objects, of the type node.sources.objects.format names (owas_msgs/Objects by default)",
        "node.topics.actions" => "Output topic, owas_msgs/ActionSegmentation (per-frame labels, novelty scores, pseudo-classes)",
        "node.topics.segments" => "Output topic, owas_msgs/ActionSegment (one message when a segment closes)",
        "node.topics.markers" => "Output topic, visualization_msgs/MarkerArray (skeleton and label for RViz or Foxglove)",
        "node.topics.diagnostics" => "Output topic, diagnostic_msgs/DiagnosticArray",
        "node.remap" => "Topic remaps, each from:=to",
        "node.input_qos.reliability" => "Reliability of the subscriptions: best_effort or reliable",
        "node.input_qos.depth" => "Keep-last history depth of the subscriptions",
        "node.output_qos.reliability" => "Reliability of the publications: best_effort or reliable",
        "node.output_qos.depth" => "Keep-last history depth of the publications",
        "node.frame_id" => "Header frame_id of the outputs; empty = the skeleton messages' own",
        "node.backpressure.policy" => "When inference falls behind: skip_hops (drop whole hops of the oldest frames) or drop_oldest (one frame)",
        "node.backpressure.max_queued_frames" => "Most skeleton messages waiting for inference",
        "node.backpressure.max_queued_objects" => "Most objects messages waiting for inference",
        "node.stream_gap_s" => "No input for this long ends the stream (the pipeline is flushed, the open segment closed), s",
        "node.stamp_reset_s" => "A skeleton stamp this far before the previous one starts a new stream, s",
        "node.diagnostics_period_s" => "Period of /diagnostics, s",
        "node.markers.enabled" => "Publish markers",
        "node.markers.scale" => "Factor from layout units to metres; not set = from the layout's unit",
        "node.markers.joint_size" => "Joint sphere diameter in the markers, m",
        "node.markers.text_size" => "Label text height in the markers, m",
        "node.sources.skeleton.format" => "Skeleton message type: owas (owas_msgs/Skeleton), tf (tf2_msgs/TFMessage, one frame per joint) or markers (visualization_msgs/MarkerArray, one marker per joint)",
        "node.sources.skeleton.joint_map" => "Tracker joint names to layout joints: a shipped map (openpose_body25, azure_kinect, mediapipe_hands) or a map file; empty = the layout's own names",
        "node.sources.skeleton.tf_parent_frame" => "TF: only transforms from this parent frame are joints; empty = any parent",
        "node.sources.skeleton.tf_frame_pattern" => "TF: child frame name of a joint, with {joint} (tracker joint name) and optionally {body} (body id)",
        "node.sources.skeleton.tf_frame_timeout_s" => "TF: a frame whose transforms stopped arriving is complete after this long, s",
        "node.sources.skeleton.marker_id_stride" => "Markers: marker id = body id x stride + joint index",
        "node.sources.skeleton.body" => "Body to follow with several people in view: nearest, most_confident or fixed",
        "node.sources.skeleton.body_id" => "The body id the fixed rule follows",
        "node.sources.objects.format" => "Objects message type: owas (owas_msgs/Objects) or pose_array (geometry_msgs/PoseArray with a label per pose)",
        "node.sources.objects.labels" => "pose_array: the object class of each pose, in order",
        _ => return None,
    })
}

/// Whether a parameter changes while the node runs.
fn is_live(name: &str) -> bool {
    matches!(
        name,
        USE_SIM_TIME
            | "novelty.threshold"
            | "pipeline.smoothing.novel_enter"
            | "pipeline.smoothing.novel_exit"
            | "pipeline.smoothing.min_frames"
            | "node.backpressure.policy"
            | "node.backpressure.max_queued_frames"
            | "node.backpressure.max_queued_objects"
            | "node.stream_gap_s"
            | "node.diagnostics_period_s"
    )
}

/// The config key of a parameter (`use_sim_time` lives in the node section).
fn config_key(name: &str) -> String {
    if name == USE_SIM_TIME {
        "node.use_sim_time".to_string()
    } else {
        name.to_string()
    }
}

/// The parameter name of a config key.
fn param_name(key: &str) -> String {
    if key == "node.use_sim_time" {
        USE_SIM_TIME.to_string()
    } else {
        key.to_string()
    }
}

/// Whether `name` is one of the node's parameters (for `--ros-args -p`).
pub fn is_parameter(name: &str) -> bool {
    description(name).is_some()
}

/// The node's parameters and the rules for setting them.
#[derive(Debug, Clone)]
pub struct Params {
    sections: Sections,
    values: BTreeMap<String, ParameterValue>,
    stats: ParamStats,
}

impl Params {
    /// The parameters of a node that runs `pipeline` with `node`.
    pub fn new(node: &NodeConfig, pipeline: &Pipeline) -> Result<Self> {
        Self::from_parts(
            node,
            pipeline.config(),
            pipeline.novelty().detector(),
            pipeline.clusterer().config(),
        )
    }

    /// The parameters of a node with these settings.
    pub fn from_parts(
        node: &NodeConfig,
        pipeline: &PipelineConfig,
        detector: &NoveltyDetector,
        cluster: &ClusterConfig,
    ) -> Result<Self> {
        let mut node = node.clone();
        node.domain_id = Some(node.domain()?);
        let sections = Sections {
            pipeline: pipeline.clone(),
            novelty: NoveltyInEffect {
                score: detector.kind,
                threshold: detector.threshold,
            },
            cluster: cluster.clone(),
            node,
        };
        let values = flatten_sections(&sections)?;
        Ok(Params {
            sections,
            values,
            stats: ParamStats::default(),
        })
    }

    /// Every parameter name, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.values.keys().map(String::as_str)
    }

    /// The value of a parameter.
    pub fn get(&self, name: &str) -> Option<&ParameterValue> {
        self.values.get(name)
    }

    /// The live settings as they stand.
    pub fn live(&self) -> LiveSettings {
        let s = &self.sections;
        LiveSettings {
            threshold: s.novelty.threshold,
            smoothing: s.pipeline.smoothing,
            backpressure: s.node.backpressure,
            stream_gap_s: s.node.stream_gap_s,
            diagnostics_period_s: s.node.diagnostics_period_s,
            use_sim_time: s.node.use_sim_time,
        }
    }

    /// Request counters.
    pub fn stats(&self) -> ParamStats {
        self.stats
    }

    /// Counts one service request.
    pub fn count_request(&mut self) {
        self.stats.requests += 1;
    }

    /// The descriptor `ros2 param describe` shows.
    pub fn describe(&self, name: &str) -> raw::ParameterDescriptor {
        let Some(value) = self.values.get(name) else {
            return raw::ParameterDescriptor {
                name: name.to_string(),
                r#type: 0,
                description: "no such parameter on this node".into(),
                additional_constraints: String::new(),
                read_only: true,
                dynamic_typing: false,
                floating_point_range: vec![],
                integer_range: vec![],
            };
        };
        let live = is_live(name);
        raw::ParameterDescriptor {
            name: name.to_string(),
            r#type: ParameterValue::to_parameter_type_raw(value),
            description: description(name).unwrap_or_default().to_string(),
            additional_constraints: if live {
                "changes while the node runs".into()
            } else {
                "fixed while the node runs: restart it with --ros-args -p NAME:=VALUE or the \
                 config file"
                    .into()
            },
            read_only: !live,
            // A parameter that is not set (markers.scale) may be given any number.
            dynamic_typing: matches!(value, ParameterValue::NotSet),
            floating_point_range: vec![],
            integer_range: vec![],
        }
    }

    /// Sets one parameter. `Ok` carries the changed value in the form the node stores
    /// (for the parameter event); `Err` is the reason for the refusal. Both are counted.
    pub fn set(
        &mut self,
        name: &str,
        value: ParameterValue,
    ) -> std::result::Result<ParameterValue, String> {
        let r = self.try_set(name, value);
        match r {
            Ok(_) => self.stats.sets_applied += 1,
            Err(ref why) => {
                self.stats.sets_refused += 1;
                tracing::warn!(parameter = name, "parameter set refused: {why}");
            }
        }
        r
    }

    /// Sets several parameters, all or none.
    pub fn set_atomically(
        &mut self,
        params: Vec<(String, ParameterValue)>,
    ) -> std::result::Result<Vec<(String, ParameterValue)>, String> {
        let mut trial = self.clone();
        let mut changed = Vec::with_capacity(params.len());
        for (name, value) in params {
            match trial.try_set(&name, value) {
                Ok(v) => changed.push((name, v)),
                Err(why) => {
                    self.stats.sets_refused += 1;
                    tracing::warn!(parameter = %name, "atomic parameter set refused: {why}");
                    return Err(format!("{name}: {why}"));
                }
            }
        }
        trial.stats = self.stats;
        trial.stats.sets_applied += changed.len() as u64;
        *self = trial;
        Ok(changed)
    }

    fn try_set(
        &mut self,
        name: &str,
        value: ParameterValue,
    ) -> std::result::Result<ParameterValue, String> {
        let Some(current) = self.values.get(name) else {
            return Err(format!("no parameter `{name}` on this node"));
        };
        if !is_live(name) {
            return Err(format!(
                "`{name}` cannot change while the node runs: restart it with --ros-args -p \
                 {name}:=VALUE (or in the config file)"
            ));
        }
        let json = to_json(name, current, &value)?;
        let mut tree = serde_json::to_value(&self.sections).map_err(|e| e.to_string())?;
        let key = config_key(name);
        let mut node = &mut tree;
        for seg in key.split('.') {
            node = node
                .get_mut(seg)
                .ok_or_else(|| format!("`{name}` is not in the node's settings"))?;
        }
        *node = json;
        let sections: Sections =
            serde_json::from_value(tree).map_err(|e| format!("bad value for `{name}`: {e}"))?;
        sections
            .pipeline
            .validate()
            .and_then(|()| sections.node.validate())
            .map_err(bare)?;
        if !sections.novelty.threshold.is_finite() {
            return Err(format!(
                "novelty.threshold must be finite, got {}",
                sections.novelty.threshold
            ));
        }
        let values = flatten_sections(&sections).map_err(bare)?;
        let stored = values
            .get(name)
            .cloned()
            .ok_or_else(|| format!("`{name}` vanished from the settings"))?;
        self.sections = sections;
        self.values = values;
        Ok(stored)
    }

    /// Answers `list_parameters` as rclcpp does: without prefixes, the names with fewer than
    /// `depth` dots (0 = any); with prefixes, the names equal to one or under `prefix.`
    /// within `depth` further levels. `prefixes` of the answer are the names' namespaces.
    pub fn list(&self, prefixes: &[String], depth: u64) -> rcl::ListParametersResult {
        let within = |s: &str| depth == 0 || (s.matches('.').count() as u64) < depth;
        let mut result = rcl::ListParametersResult {
            names: vec![],
            prefixes: vec![],
        };
        for name in self.values.keys() {
            let all = prefixes.is_empty() && within(name);
            let under = prefixes.iter().any(|p| {
                name == p
                    || name
                        .strip_prefix(p.as_str())
                        .and_then(|rest| rest.strip_prefix('.'))
                        .is_some_and(|rest| within(&format!(".{rest}")))
            });
            if all || under {
                result.names.push(name.clone());
                if let Some((ns, _)) = name.rsplit_once('.') {
                    if !result.prefixes.iter().any(|p| p == ns) {
                        result.prefixes.push(ns.to_string());
                    }
                }
            }
        }
        result
    }
}

/// An error's message without the "config error:" prefix, for a SetParametersResult.
fn bare(e: Error) -> String {
    match e {
        Error::Config(m) => m,
        other => other.to_string(),
    }
}

/// The parameter value given for `name` (currently `current`) as JSON for the settings tree.
/// An integer is accepted for a double (`ros2 param set x 2`); any other change of type is
/// refused, as rclcpp refuses it.
fn to_json(
    name: &str,
    current: &ParameterValue,
    value: &ParameterValue,
) -> std::result::Result<Value, String> {
    use ParameterValue as P;
    let same_type = matches!(current, P::NotSet)
        || std::mem::discriminant(current) == std::mem::discriminant(value);
    let j = match (current, value) {
        (P::Double(_), P::Integer(i)) => Value::from(*i as f64),
        (_, P::NotSet) => Value::Null,
        _ if same_type => match value {
            P::Boolean(b) => Value::from(*b),
            P::Integer(i) => Value::from(*i),
            P::Double(x) => Value::from(*x),
            P::String(s) => Value::from(s.as_str()),
            P::BooleanArray(a) => Value::from(a.clone()),
            P::IntegerArray(a) => Value::from(a.clone()),
            P::DoubleArray(a) => Value::from(a.clone()),
            P::StringArray(a) => Value::from(a.clone()),
            P::ByteArray(a) => Value::from(a.clone()),
            P::NotSet => Value::Null,
        },
        _ => {
            return Err(format!(
                "`{name}` is of type {:?}, not {:?}",
                current.to_parameter_type(),
                value.to_parameter_type()
            ))
        }
    };
    // A double must be finite: JSON has no NaN, and serde_json would write null.
    if let P::Double(x) = value {
        if !x.is_finite() {
            return Err(format!("`{name}` must be finite, got {x}"));
        }
    }
    Ok(j)
}

fn flatten_sections(s: &Sections) -> Result<BTreeMap<String, ParameterValue>> {
    let tree = serde_json::to_value(s).map_err(|e| Error::Other(format!("parameters: {e}")))?;
    let mut out = BTreeMap::new();
    flatten("", &tree, &mut out);
    Ok(out)
}

fn flatten(prefix: &str, v: &Value, out: &mut BTreeMap<String, ParameterValue>) {
    let name = param_name(prefix);
    let leaf = match v {
        // Remap rules are keyed by topic names, which parameter names cannot hold.
        Value::Object(m) if prefix == "node.remap" => ParameterValue::StringArray(
            m.iter()
                .map(|(k, v)| format!("{k}:={}", v.as_str().unwrap_or_default()))
                .collect(),
        ),
        Value::Object(m) => {
            for (k, v) in m {
                let p = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&p, v, out);
            }
            return;
        }
        Value::Null => ParameterValue::NotSet,
        Value::Bool(b) => ParameterValue::Boolean(*b),
        Value::Number(n) => match n.as_i64() {
            Some(i) if !n.is_f64() => ParameterValue::Integer(i),
            _ => ParameterValue::Double(n.as_f64().unwrap_or(f64::NAN)),
        },
        Value::String(s) => ParameterValue::String(s.clone()),
        Value::Array(a) => {
            if a.iter().all(Value::is_boolean) {
                ParameterValue::BooleanArray(a.iter().filter_map(Value::as_bool).collect())
            } else if a.iter().all(|x| x.is_i64() || x.is_u64()) {
                ParameterValue::IntegerArray(a.iter().filter_map(Value::as_i64).collect())
            } else if a.iter().all(Value::is_number) {
                ParameterValue::DoubleArray(a.iter().filter_map(Value::as_f64).collect())
            } else {
                ParameterValue::StringArray(
                    a.iter()
                        .map(|x| x.as_str().map_or_else(|| x.to_string(), str::to_string))
                        .collect(),
                )
            }
        }
    };
    out.insert(name, leaf);
}

/// The parameter event for `changed` (values as stored), stamped `stamp`.
pub fn parameter_event(
    node: &str,
    stamp: crate::msg::Time,
    changed: Vec<(String, ParameterValue)>,
) -> raw::ParameterEvent {
    raw::ParameterEvent {
        stamp: ros2_client::builtin_interfaces::Time::from_nanos(stamp.to_nanos()),
        node: node.to_string(),
        new_parameters: vec![],
        changed_parameters: changed
            .into_iter()
            .map(|(name, value)| raw::Parameter {
                name,
                value: value.into(),
            })
            .collect(),
        deleted_parameters: vec![],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> Params {
        let node = NodeConfig {
            domain_id: Some(73),
            ..NodeConfig::default()
        };
        let det = NoveltyDetector {
            kind: ScoreKind::Energy,
            threshold: -4.0,
        };
        Params::from_parts(
            &node,
            &PipelineConfig::default(),
            &det,
            &ClusterConfig::default(),
        )
        .unwrap()
    }

    #[test]
    fn every_key_is_a_described_parameter() {
        let p = params();
        let names: Vec<&str> = p.names().collect();
        // A few keys from each section, and ROS's own.
        for n in [
            "pipeline.window",
            "pipeline.smoothing.novel_exit",
            "pipeline.sync.slop_ns",
            "novelty.threshold",
            "novelty.score",
            "cluster.m",
            "node.backpressure.policy",
            "node.topics.actions",
            "node.remap",
            "use_sim_time",
        ] {
            assert!(names.contains(&n), "{n} missing from {names:?}");
        }
        let undescribed: Vec<&&str> = names.iter().filter(|n| description(n).is_none()).collect();
        assert!(undescribed.is_empty(), "no description: {undescribed:?}");
        assert!(!names.contains(&"node.use_sim_time"));
        assert_eq!(
            p.get("pipeline.window"),
            Some(&ParameterValue::Integer(120))
        );
        assert_eq!(
            p.get("node.stream_gap_s"),
            Some(&ParameterValue::Double(2.0))
        );
        assert_eq!(
            p.get("novelty.score"),
            Some(&ParameterValue::String("energy".into()))
        );
        assert_eq!(p.get("node.domain_id"), Some(&ParameterValue::Integer(73)));
        assert_eq!(p.get("use_sim_time"), Some(&ParameterValue::Boolean(false)));
        let d = p.describe("pipeline.window");
        assert!(d.read_only && d.description.contains("Window"));
        assert!(!p.describe("novelty.threshold").read_only);
    }

    #[test]
    fn live_sets_apply_and_others_are_refused_with_a_reason() {
        let mut p = params();
        assert_eq!(
            p.set("novelty.threshold", ParameterValue::Double(-2.5)),
            Ok(ParameterValue::Double(-2.5))
        );
        assert_eq!(p.live().threshold, -2.5);
        p.set("pipeline.smoothing.min_frames", ParameterValue::Integer(6))
            .unwrap();
        assert_eq!(p.live().smoothing.min_frames, 6);
        p.set(
            "node.backpressure.policy",
            ParameterValue::String("drop_oldest".into()),
        )
        .unwrap();
        assert_eq!(
            p.live().backpressure.policy,
            super::super::Overload::DropOldest
        );
        // An integer for a double is taken as the double.
        assert_eq!(
            p.set("node.stream_gap_s", ParameterValue::Integer(3)),
            Ok(ParameterValue::Double(3.0))
        );
        p.set("use_sim_time", ParameterValue::Boolean(true))
            .unwrap();
        assert!(p.live().use_sim_time);

        let refusals = [
            ("pipeline.window", ParameterValue::Integer(60), "restart"),
            ("pipeline.nope", ParameterValue::Integer(1), "no parameter"),
            (
                "pipeline.smoothing.novel_enter",
                ParameterValue::Integer(0),
                ">= 1",
            ),
            (
                "node.backpressure.policy",
                ParameterValue::String("fast".into()),
                "bad value",
            ),
            (
                "novelty.threshold",
                ParameterValue::String("low".into()),
                "type",
            ),
            (
                "novelty.threshold",
                ParameterValue::Double(f64::NAN),
                "finite",
            ),
            (
                "node.diagnostics_period_s",
                ParameterValue::Double(-1.0),
                "> 0",
            ),
        ];
        let n_refusals = refusals.len() as u64;
        for (name, v, why) in refusals {
            let e = p.set(name, v).unwrap_err();
            assert!(e.contains(why), "{name}: {e}");
        }
        // Nothing refused changed anything.
        assert_eq!(p.live().threshold, -2.5);
        assert_eq!(
            p.get("pipeline.window"),
            Some(&ParameterValue::Integer(120))
        );
        assert_eq!(p.stats().sets_applied, 5);
        assert_eq!(p.stats().sets_refused, n_refusals);
    }

    #[test]
    fn atomic_sets_are_all_or_nothing() {
        let mut p = params();
        let e = p
            .set_atomically(vec![
                ("novelty.threshold".into(), ParameterValue::Double(1.0)),
                ("pipeline.hop".into(), ParameterValue::Integer(5)),
            ])
            .unwrap_err();
        assert!(e.starts_with("pipeline.hop"), "{e}");
        assert_eq!(p.live().threshold, -4.0);
        let ok = p
            .set_atomically(vec![
                ("novelty.threshold".into(), ParameterValue::Double(1.0)),
                (
                    "pipeline.smoothing.novel_exit".into(),
                    ParameterValue::Integer(4),
                ),
            ])
            .unwrap();
        assert_eq!(ok.len(), 2);
        assert_eq!(p.live().threshold, 1.0);
        assert_eq!(p.live().smoothing.novel_exit, 4);
        assert_eq!((p.stats().sets_applied, p.stats().sets_refused), (2, 1));
    }

    #[test]
    fn list_follows_rclcpp() {
        let p = params();
        let all = p.list(&[], 0);
        assert_eq!(all.names.len(), p.names().count());
        let top = p.list(&[], 1);
        assert_eq!(top.names, ["use_sim_time"]);
        let smoothing = p.list(&["pipeline.smoothing".to_string()], 0);
        assert_eq!(smoothing.names.len(), 3);
        assert_eq!(smoothing.prefixes, ["pipeline.smoothing"]);
    }
}
