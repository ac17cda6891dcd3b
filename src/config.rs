//! Reading config files, and the runtime configuration shared by `owas replay`, `owas eval`
//! and the ROS 2 node (`config/bimacs.yaml`, `config/h2o.yaml` are the documented examples).
//!
//! Every config file of owas (runtime, training, synthetic data) is read by one loader,
//! [`load`]: the YAML becomes a value tree, `--set KEY=VALUE` overrides ([`Override`]) are
//! written onto that tree, the type's own preparation runs ([`Loadable::prepare`]), and the
//! tree is deserialised and checked ([`Loadable::check`]). Overrides go onto the tree rather
//! than onto the typed struct so that they are checked exactly like the file's own keys:
//! unknown keys and values of the wrong type are errors naming the file and the key path.
//!
//! In the runtime config every key is optional. A model file carries its own layout, classes
//! and calibrated novelty threshold, so the config only states what the deployment decides:
//! window and hop, sync tolerances, which novelty score to threshold (and optionally a
//! threshold override), the pseudo-class clusterer and the output frame id.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_norway::Value;

use crate::checkpoint::ModelMeta;
use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::metrics::ClassSets;
use crate::openworld::{ClusterConfig, ClusterM, NoveltyDetector, ScoreKind};
use crate::stream::PipelineConfig;

/// A config type that [`load`] can read.
pub trait Loadable: DeserializeOwned {
    /// Adjusts the value tree (file plus overrides) before it is deserialised, for defaults
    /// that serde attributes cannot express, e.g. ones that depend on another key. The error
    /// text is prefixed with the config's origin.
    fn prepare(_tree: &mut Value) -> std::result::Result<(), String> {
        Ok(())
    }

    /// Checks the deserialised values for consistency.
    fn check(&self) -> Result<()>;
}

/// One override of a config key: a dotted key path (`pipeline.hop`; a number indexes a list
/// the file holds, `data.train.0`) and a YAML value, written as `KEY=VALUE` on the command line.
#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    key: String,
    value: Value,
}

impl Override {
    /// An override of `key` with a typed value, for command-line flags that are shorthands of
    /// `--set`.
    pub fn new(key: &str, value: impl Serialize) -> Result<Self> {
        check_key(key)?;
        let value = serde_norway::to_value(value)
            .map_err(|e| Error::Config(format!("--set {key}: {e}")))?;
        Ok(Override {
            key: key.to_string(),
            value,
        })
    }

    /// The dotted key path.
    pub fn key(&self) -> &str {
        &self.key
    }

    /// The value written at the key.
    pub fn value(&self) -> &Value {
        &self.value
    }

    /// Writes the value into `tree`, creating the mappings on the way.
    fn apply(&self, tree: &mut Value) -> std::result::Result<(), String> {
        let mut node = tree;
        for (i, seg) in self.key.split('.').enumerate() {
            if node.is_null() {
                *node = Value::Mapping(Default::default());
            }
            node = child(node, seg).map_err(|what| {
                let parent = self.key.split('.').take(i).collect::<Vec<_>>().join(".");
                format!("`{parent}` is {what}")
            })?;
        }
        *node = self.value.clone();
        Ok(())
    }
}

/// The entry `seg` of a mapping (created as null when missing) or of a list (`seg` an index;
/// one past the end appends); the error says what `node` is instead.
fn child<'a>(node: &'a mut Value, seg: &str) -> std::result::Result<&'a mut Value, String> {
    match node {
        Value::Mapping(m) => Ok(m
            .entry(Value::String(seg.to_string()))
            .or_insert(Value::Null)),
        Value::Sequence(list) => {
            let len = list.len();
            match seg.parse::<usize>() {
                Ok(idx) if idx <= len => {
                    if idx == len {
                        list.push(Value::Null);
                    }
                    Ok(&mut list[idx])
                }
                _ => Err(format!(
                    "a list of {len}; `{seg}` is not an index 0..={len}"
                )),
            }
        }
        other => Err(format!(
            "{}, not a mapping with key `{seg}`",
            kind_of(other)
        )),
    }
}

impl FromStr for Override {
    type Err = Error;

    /// Parses `KEY=VALUE`; the value is YAML (`3`, `[2, 4]`, `{a: 1}`, `~`; empty is null).
    fn from_str(s: &str) -> Result<Self> {
        let (key, value) = s
            .split_once('=')
            .ok_or_else(|| Error::Config(format!("--set `{s}`: expected KEY=VALUE")))?;
        let key = key.trim();
        check_key(key)?;
        let value: Value = serde_norway::from_str(value)
            .map_err(|e| Error::Config(format!("--set {key}: the value is not YAML: {e}")))?;
        Ok(Override {
            key: key.to_string(),
            value,
        })
    }
}

impl fmt::Display for Override {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let v = serde_norway::to_string(&self.value).unwrap_or_default();
        write!(f, "{}={}", self.key, v.trim_end())
    }
}

fn check_key(key: &str) -> Result<()> {
    if key.is_empty() || key.split('.').any(str::is_empty) {
        return Err(Error::Config(format!(
            "--set `{key}`: a key is names joined by dots, e.g. pipeline.hop"
        )));
    }
    Ok(())
}

fn kind_of(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Sequence(_) => "a list",
        Value::Mapping(_) => "a mapping",
        Value::Tagged(_) => "a tagged value",
    }
}

/// Reads the config at `path` (none: every key takes its default), applies `sets` in order,
/// then prepares, deserialises and checks it. Errors name the file and the key.
pub fn load<T: Loadable>(path: Option<&Path>, sets: &[Override]) -> Result<T> {
    match path {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| Error::io(p, e))?;
            load_str(&text, &p.display().to_string(), sets)
        }
        None => load_str("", "the built-in defaults", sets),
    }
}

/// [`load`] from YAML text; `origin` names it in errors.
pub fn load_str<T: Loadable>(text: &str, origin: &str, sets: &[Override]) -> Result<T> {
    let bad = |e: String| Error::Config(format!("{origin}: {e}"));
    let mut tree: Value = serde_norway::from_str(text).map_err(|e| bad(e.to_string()))?;
    match &tree {
        Value::Null => tree = Value::Mapping(Default::default()),
        Value::Mapping(_) => {}
        other => {
            return Err(bad(format!(
                "expected a mapping of keys, found {}",
                kind_of(other)
            )))
        }
    }
    for s in sets {
        s.apply(&mut tree)
            .map_err(|e| bad(format!("--set {}: {e}", s.key)))?;
    }
    T::prepare(&mut tree).map_err(bad)?;
    let cfg: T = serde_path_to_error::deserialize(tree).map_err(|e| {
        let path = e.path().to_string();
        // An error at or below a key that an override wrote is the override's doing (the
        // path of an unknown key ends with that key; list items are `a[0]` in the path and
        // `a.0` in a key).
        let dotted = path.replace('[', ".").replace(']', "");
        let culprit = sets.iter().rev().find(|s| {
            let k = s.key.as_str();
            dotted == k || dotted.starts_with(&format!("{k}."))
        });
        let msg = e.into_inner().to_string();
        match culprit {
            Some(s) => bad(format!("--set {s}: {path}: {msg}")),
            None if path == "." => bad(msg),
            None => bad(format!("{path}: {msg}")),
        }
    })?;
    cfg.check().map_err(|e| match e {
        Error::Config(m) => bad(m),
        other => bad(other.to_string()),
    })?;
    Ok(cfg)
}

/// Novelty decision settings.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NoveltyConfig {
    /// Score to threshold: `max_softmax`, `max_logit`, `energy`, `mahalanobis` or `knn` (the
    /// last two need the model's feature statistics). `None` = the model's default score
    /// (`max_softmax` for a model without calibration).
    pub score: Option<ScoreKind>,
    /// Threshold override (novel iff score > threshold); `None` = the model's calibrated one.
    pub threshold: Option<f32>,
}

/// Which implementation runs the model's forward pass.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Engine {
    /// `model::fast`: the eval-mode GEMM path (BatchNorm folded), several times faster on
    /// the CPU.
    #[default]
    Fast,
    /// The candle model as trained (reference; slower).
    Candle,
}

/// The runtime configuration (see the module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RuntimeConfig {
    /// Layout the deployment expects (`bimacs`, `h2o`); `None` = the model's. A model for
    /// another layout is refused.
    pub layout: Option<String>,
    /// Model file; relative paths are relative to the working directory. The command line's
    /// `--model` overrides it.
    pub model: Option<PathBuf>,
    /// `frame_id` of the published headers.
    pub frame_id: String,
    /// Forward-pass implementation.
    pub engine: Engine,
    /// Online (the node's pipeline) or offline (whole sequences at once; replay and eval).
    pub protocol: Protocol,
    /// Window, hop, lookahead and frame assembly.
    pub pipeline: PipelineConfig,
    /// Novelty score and threshold.
    pub novelty: NoveltyConfig,
    /// Online pseudo-class clustering of novel frames. `m: auto` (the default) finds the
    /// number of pseudo-classes as the stream goes; `m = 0` means the number of novel classes
    /// the model was trained without.
    pub cluster: ClusterConfig,
    /// The ROS 2 node (`owas node`): names, topics, QoS, back-pressure.
    #[serde(default)]
    pub node: crate::ros::NodeConfig,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        RuntimeConfig {
            layout: None,
            model: None,
            frame_id: "camera".to_string(),
            engine: Engine::default(),
            protocol: Protocol::default(),
            pipeline: PipelineConfig::default(),
            novelty: NoveltyConfig::default(),
            cluster: ClusterConfig {
                m: ClusterM::Auto,
                ..ClusterConfig::default()
            },
            node: crate::ros::NodeConfig::default(),
        }
    }
}

impl RuntimeConfig {
    /// Reads and validates a YAML config file ([`load`] without overrides).
    pub fn from_file(path: &Path) -> Result<Self> {
        load(Some(path), &[])
    }

    /// Parses and validates YAML text; `origin` names it in errors.
    pub fn from_yaml(text: &str, origin: &str) -> Result<Self> {
        load_str(text, origin, &[])
    }

    /// Checks the values for consistency.
    pub fn validate(&self) -> Result<()> {
        if let Some(l) = &self.layout {
            Layout::by_name(l)?;
        }
        self.pipeline.validate()?;
        if let Some(t) = self.novelty.threshold {
            if !t.is_finite() {
                return Err(Error::Config(format!(
                    "novelty.threshold must be finite, got {t}"
                )));
            }
        }
        if self.frame_id.is_empty() {
            return Err(Error::Config("frame_id must not be empty".into()));
        }
        self.cluster.validate().map_err(Error::Config)?;
        Ok(())
    }

    /// The novelty detector for `meta`: the configured threshold, else the model's calibrated
    /// one. A model without calibration and no configured threshold is an error that says so.
    pub fn detector(&self, meta: &ModelMeta, model_path: &Path) -> Result<NoveltyDetector> {
        if self.protocol == Protocol::Offline && self.novelty.threshold.is_none() {
            let kind = self
                .novelty
                .score
                .or(meta.novelty.as_ref().map(|d| d.kind))
                .unwrap_or_default();
            return meta.detector_under(kind, Protocol::Offline).ok_or_else(|| {
                Error::Config(format!(
                    "{} has no offline-protocol threshold for {} (calibrate it again with \
                         `owas calibrate`, or set novelty.threshold)",
                    model_path.display(),
                    kind.name()
                ))
            });
        }
        match (self.novelty.threshold, &meta.novelty) {
            (Some(threshold), cal) => {
                let kind = self
                    .novelty
                    .score
                    .or(cal.as_ref().map(|d| d.kind))
                    .unwrap_or_default();
                Ok(NoveltyDetector { kind, threshold })
            }
            (None, Some(cal)) => match self.novelty.score {
                Some(kind) if kind != cal.kind => meta.detector_for(kind).ok_or_else(|| {
                    let offered: Vec<&str> = std::iter::once(cal)
                        .chain(&meta.thresholds)
                        .map(|d| d.kind.name())
                        .collect();
                    Error::Config(format!(
                        "novelty.score is {}, but {} has calibrated thresholds only for {}; \
                         set novelty.threshold for {} or pick one of those",
                        kind.name(),
                        model_path.display(),
                        offered.join(", "),
                        kind.name()
                    ))
                }),
                _ => Ok(cal.clone()),
            },
            (None, None) => Err(Error::Config(format!(
                "model {} has no calibrated novelty threshold (it was saved without \
                 calibration); set novelty.threshold in the runtime config",
                model_path.display()
            ))),
        }
    }

    /// The clusterer settings for a model whose novel classes are `classes.novel`
    /// (`m = 0` becomes their number, at least 1). `m: auto` stays unless the model has no
    /// feature statistics (`has_stats`), which it needs: then it falls back to the novel
    /// classes' number, with a warning.
    pub fn cluster_for(&self, classes: &ClassSets, has_stats: bool) -> ClusterConfig {
        let mut c = self.cluster.clone();
        let novel = classes.novel.len().max(1);
        match c.m {
            ClusterM::Fixed(0) => c.m = ClusterM::Fixed(novel),
            ClusterM::Auto if !has_stats => {
                tracing::warn!(
                    m = novel,
                    "cluster.m: auto needs the model's feature statistics, which it lacks \
                     (`owas calibrate` adds them): clustering into the novel classes' number"
                );
                c.m = ClusterM::Fixed(novel);
            }
            _ => {}
        }
        c
    }
}

/// How frames are decided: the node's way, or the paper's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Protocol {
    /// The online pipeline as configured (window, hop, lookahead, start, fusion,
    /// smoothing): frame by frame, as the node decides.
    #[default]
    Online,
    /// Each sequence through the model at once, every frame decided from that one output
    /// (the paper's protocol; see [`PipelineConfig::offline`]). Replay and eval only.
    Offline,
}

impl Protocol {
    /// `online` / `offline`.
    pub fn name(self) -> &'static str {
        match self {
            Protocol::Online => "online",
            Protocol::Offline => "offline",
        }
    }
}

/// Which layout classes a model knows (its output classes, by name, in model order) and which
/// are novel (the model's `novel_classes`; the layout's default novel classes the model does
/// not know when the file names none).
pub fn class_sets(layout: &Layout, meta: &ModelMeta) -> Result<ClassSets> {
    let id = |name: &String| {
        layout.class_id(name).ok_or_else(|| {
            Error::Config(format!(
                "model class `{name}` is not a class of layout `{}`",
                layout.name
            ))
        })
    };
    let known: Vec<usize> = meta.model.classes.iter().map(id).collect::<Result<_>>()?;
    let novel: Vec<usize> = if meta.novel_classes.is_empty() {
        layout
            .novel_classes
            .iter()
            .copied()
            .filter(|c| !known.contains(c))
            .collect()
    } else {
        meta.novel_classes.iter().map(id).collect::<Result<_>>()?
    };
    if let Some(c) = novel.iter().find(|c| known.contains(c)) {
        return Err(Error::Config(format!(
            "class `{}` is both a model class and novel",
            layout.class_names[*c]
        )));
    }
    Ok(ClassSets { known, novel })
}

impl Loadable for RuntimeConfig {
    fn prepare(tree: &mut Value) -> std::result::Result<(), String> {
        if let Some(cluster) = tree.get_mut("cluster") {
            prepare_cluster(cluster);
        }
        Ok(())
    }

    fn check(&self) -> Result<()> {
        self.validate()
    }
}

/// A missing `cluster.m` means `auto`, not `ClusterConfig`'s own default, which serves
/// callers that state the clusterer in code.
fn prepare_cluster(v: &mut Value) {
    if v.is_null() {
        *v = Value::Mapping(Default::default());
    }
    if let Value::Mapping(map) = v {
        if !map.contains_key("m") {
            map.insert("m".into(), "auto".into());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sets(s: &[&str]) -> Vec<Override> {
        s.iter().map(|s| s.parse().unwrap()).collect()
    }

    #[test]
    fn set_writes_nested_keys_over_the_file() {
        let c: RuntimeConfig = load_str(
            "pipeline:\n  window: 32\n  hop: 16\n",
            "f.yaml",
            &sets(&[
                "pipeline.hop=8",
                "pipeline.sync.slop_ns=5",
                "novelty.threshold=0.25",
            ]),
        )
        .unwrap();
        assert_eq!((c.pipeline.window, c.pipeline.hop), (32, 8));
        assert_eq!(c.pipeline.sync.slop_ns, 5);
        assert_eq!(c.novelty.threshold, Some(0.25));
        // A later override of the same key wins; `~` is null.
        let c: RuntimeConfig = load_str(
            "novelty: {threshold: 1}\n",
            "f.yaml",
            &sets(&["novelty.threshold=~"]),
        )
        .unwrap();
        assert_eq!(c.novelty.threshold, None);
        let c: RuntimeConfig = load_str("", "t", &sets(&["frame_id=a", "frame_id=b"])).unwrap();
        assert_eq!(c.frame_id, "b");
    }

    #[test]
    fn set_takes_lists_and_list_indices() {
        let text = "layout: h2o\nsubjects: 5\nscale: [0.9, 1.1]\nleft_handed: [3]\n";
        let c: crate::data::synth::SynthConfig = load_str(
            text,
            "s.yaml",
            &sets(&["noise_mm=[2, 4]", "left_handed=[]"]),
        )
        .unwrap();
        assert_eq!(c.noise_mm, [2.0, 4.0]);
        assert!(c.left_handed.is_empty());
        // The rest still comes from the file's layout defaults.
        assert_eq!(c.camera_motion, 1.0);
        // A number indexes a list of the file; one past its end appends.
        let c: crate::data::synth::SynthConfig =
            load_str(text, "t", &sets(&["scale.1=1.5", "left_handed.1=2"])).unwrap();
        assert_eq!(c.scale, [0.9, 1.5]);
        assert_eq!(c.left_handed, vec![3, 2]);
        let e = load_str::<crate::data::synth::SynthConfig>(text, "t", &sets(&["scale.1=big"]))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("--set scale.1=big") && e.contains("scale[1]"),
            "{e}"
        );
        let e = load_str::<crate::data::synth::SynthConfig>(text, "t", &sets(&["scale.5=1"]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("scale") && e.contains("list of 2"), "{e}");
    }

    #[test]
    fn set_of_an_unknown_key_names_key_and_file() {
        let file = "pipeline:\n  window: 32\n";
        for key in [
            "pipeline.windw",
            "framid",
            "cluster.mm",
            "pipeline.sync.slopp_ns",
        ] {
            let e = load_str::<RuntimeConfig>(file, "f.yaml", &sets(&[&format!("{key}=3")]))
                .unwrap_err()
                .to_string();
            let last = key.rsplit('.').next().unwrap();
            assert!(
                e.contains("f.yaml") && e.contains(&format!("`{last}`")),
                "{e}"
            );
            assert!(e.contains(&format!("--set {key}")), "{e}");
        }
        // A key below a scalar is refused before deserialising.
        let e = load_str::<RuntimeConfig>(file, "f.yaml", &sets(&["pipeline.window.x=1"]))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("f.yaml") && e.contains("`pipeline.window` is a number"),
            "{e}"
        );
        // An unknown key of the file itself is not blamed on an override.
        let e = load_str::<RuntimeConfig>(
            "pipeline:\n  windw: 3\n",
            "g.yaml",
            &sets(&["pipeline.hop=8"]),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("g.yaml") && e.contains("windw") && !e.contains("--set"),
            "{e}"
        );
    }

    #[test]
    fn set_of_a_bad_value_names_key_and_file() {
        let e = load_str::<RuntimeConfig>("", "f.yaml", &sets(&["pipeline.hop=fast"]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("f.yaml") && e.contains("pipeline.hop"), "{e}");
        assert!(e.contains("invalid type"), "{e}");
        // Values that deserialise but fail the checks are named by the checks.
        let e = load_str::<RuntimeConfig>("", "f.yaml", &sets(&["pipeline.hop=0"]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("f.yaml") && e.contains("hop"), "{e}");
        // Not YAML, or not KEY=VALUE at all.
        let e = "a.b=[1".parse::<Override>().unwrap_err().to_string();
        assert!(e.contains("a.b") && e.contains("not YAML"), "{e}");
        assert!("novalue".parse::<Override>().is_err());
        assert!("a..b=1".parse::<Override>().is_err());
        assert!("=1".parse::<Override>().is_err());
    }

    #[test]
    fn typed_overrides_and_display() {
        let o = Override::new("model", Path::new("m.safetensors")).unwrap();
        assert_eq!(o.to_string(), "model=m.safetensors");
        let c: RuntimeConfig = load(None, &[o]).unwrap();
        assert_eq!(c.model.as_deref(), Some(Path::new("m.safetensors")));
        let o: Override = "pipeline.hop = 4".parse().unwrap();
        assert_eq!(
            (o.key(), o.to_string().as_str()),
            ("pipeline.hop", "pipeline.hop=4")
        );
    }

    #[test]
    fn a_missing_file_is_named() {
        let e = load::<RuntimeConfig>(Some(Path::new("/nonexistent/x.yaml")), &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/x.yaml"), "{e}");
        let e = load_str::<RuntimeConfig>("[1, 2]", "l.yaml", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("l.yaml") && e.contains("mapping"), "{e}");
    }

    #[test]
    fn empty_text_gives_defaults() {
        let c = RuntimeConfig::from_yaml("", "t").unwrap();
        assert_eq!(c, RuntimeConfig::default());
        assert_eq!(c.cluster.m, ClusterM::Auto);
    }

    #[test]
    fn unknown_keys_are_named() {
        let e = RuntimeConfig::from_yaml("pipeline:\n  windw: 3\n", "f.yaml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("f.yaml") && e.contains("windw"), "{e}");
        let e = RuntimeConfig::from_yaml("cluster:\n  mm: 3\n", "g.yaml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("g.yaml") && e.contains("`mm`"), "{e}");
        let e = RuntimeConfig::from_yaml("framid: x\n", "h.yaml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("framid"), "{e}");
    }

    #[test]
    fn cluster_m_defaults_to_auto_and_a_number_fixes_it() {
        let c = RuntimeConfig::from_yaml("cluster:\n  seed: 4\n", "t").unwrap();
        assert_eq!(c.cluster.m, ClusterM::Auto);
        assert_eq!(c.cluster.seed, 4);
        let sets = ClassSets {
            known: vec![0, 1],
            novel: vec![2, 3, 4],
        };
        assert_eq!(c.cluster_for(&sets, true).m, ClusterM::Auto);
        // Without feature statistics auto cannot run: the novel classes' number.
        assert_eq!(c.cluster_for(&sets, false).m, ClusterM::Fixed(3));
        let c = RuntimeConfig::from_yaml("cluster:\n  m: 7\n", "t").unwrap();
        assert_eq!(c.cluster_for(&sets, true).m, ClusterM::Fixed(7));
        let c = RuntimeConfig::from_yaml("cluster:\n  m: 0\n", "t").unwrap();
        assert_eq!(c.cluster_for(&sets, true).m, ClusterM::Fixed(3));
        let c = RuntimeConfig::from_yaml("cluster:\n  m: auto\n", "t").unwrap();
        assert_eq!(c.cluster.m, ClusterM::Auto);
        let e = RuntimeConfig::from_yaml("cluster:\n  m: many\n", "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("auto") && e.contains("many"), "{e}");
        let e = RuntimeConfig::from_yaml("cluster:\n  open:\n    radius: -1\n", "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("cluster.open.radius"), "{e}");
    }

    #[test]
    fn shipped_configs_parse_and_state_the_defaults() {
        // Each file promises that a missing key takes the value it shows: apart from the
        // layout-specific lines and those it marks as differing from the built-in defaults,
        // it must equal them.
        let b =
            RuntimeConfig::from_yaml(include_str!("../config/bimacs.yaml"), "bimacs.yaml").unwrap();
        assert_eq!(b.layout.as_deref(), Some("bimacs"));
        // The Bimacs file names the shipped model, so that `owas node --config` runs as is.
        assert_eq!(
            b.model.as_deref(),
            Some(std::path::Path::new(
                "models/epgcn_bimacs_small.safetensors"
            ))
        );
        let mut d = RuntimeConfig {
            layout: b.layout.clone(),
            model: b.model.clone(),
            ..RuntimeConfig::default()
        };
        // The deployment the shipped model was calibrated for (marked in the file).
        d.pipeline.lookahead = 15;
        d.pipeline.novelty_pool = 60;
        d.pipeline.smoothing = crate::stream::SmoothingConfig {
            novel_enter: 15,
            novel_exit: 4,
            min_frames: 8,
        };
        d.cluster.pool = 30;
        d.cluster.open.radius = 0.8;
        d.cluster.open.min_support = 60;
        d.cluster.open.known_margin = 0.9;
        assert_eq!(b, d);
        let h = RuntimeConfig::from_yaml(include_str!("../config/h2o.yaml"), "h2o.yaml").unwrap();
        assert_eq!(h.layout.as_deref(), Some("h2o"));
        assert_eq!(
            h.model.as_deref(),
            Some(std::path::Path::new("models/epgcn_h2o_small.safetensors"))
        );
        let mut d = RuntimeConfig {
            layout: h.layout.clone(),
            model: h.model.clone(),
            ..RuntimeConfig::default()
        };
        d.pipeline.sync.slop_ns = 12_000_000;
        // The Bimacs deployment's times at 30 fps (marked in the file).
        d.pipeline.lookahead = 30;
        d.pipeline.novelty_pool = 120;
        d.pipeline.smoothing = crate::stream::SmoothingConfig {
            novel_enter: 6,
            novel_exit: 16,
            min_frames: 16,
        };
        assert_eq!(h, d);
    }

    #[test]
    fn inconsistent_pipeline_is_refused() {
        let e = RuntimeConfig::from_yaml("pipeline:\n  window: 8\n  hop: 9\n", "p.yaml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("p.yaml") && e.contains("hop"), "{e}");
    }

    #[test]
    fn detector_prefers_override_and_explains_missing_calibration() {
        let l = Layout::bimacs();
        let classes = l
            .known_classes()
            .iter()
            .map(|&i| l.class_names[i].clone())
            .collect();
        let mut meta = ModelMeta::new(crate::model::Config::epgcn("bimacs", classes));
        let p = Path::new("m.safetensors");
        let c = RuntimeConfig::default();
        let e = c.detector(&meta, p).unwrap_err().to_string();
        assert!(e.contains("no calibrated novelty threshold"), "{e}");
        meta.novelty = Some(NoveltyDetector {
            kind: ScoreKind::Energy,
            threshold: -2.0,
        });
        assert_eq!(c.detector(&meta, p).unwrap().threshold, -2.0);
        let mut c2 = c.clone();
        c2.novelty.score = Some(ScoreKind::MaxSoftmax);
        assert!(c2.detector(&meta, p).is_err());
        c2.novelty.threshold = Some(0.3);
        let d = c2.detector(&meta, p).unwrap();
        assert_eq!((d.kind, d.threshold), (ScoreKind::MaxSoftmax, 0.3));
        let sets = class_sets(&l, &meta).unwrap();
        assert_eq!(sets.known, l.known_classes());
        assert_eq!(sets.novel, l.novel_classes);
    }
}
