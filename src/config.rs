//! The runtime configuration shared by `owas replay`, `owas eval` and the ROS 2 node
//! (`config/bimacs.yaml`, `config/h2o.yaml` are the documented examples).
//!
//! Every key is optional. A model file carries its own layout, classes and calibrated novelty
//! threshold, so the config only states what the deployment decides: window and hop, sync
//! tolerances, which novelty score to threshold (and optionally a threshold override), the
//! pseudo-class clusterer and the output frame id.
//!
//! Unknown keys are errors, reported with the file, the key path and the line.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::checkpoint::ModelMeta;
use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::metrics::ClassSets;
use crate::openworld::{ClusterConfig, NoveltyDetector, ScoreKind};
use crate::stream::PipelineConfig;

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
    /// Window, hop, lookahead and frame assembly.
    pub pipeline: PipelineConfig,
    /// Novelty score and threshold.
    pub novelty: NoveltyConfig,
    /// Online pseudo-class clustering of novel frames. `m = 0` (the default) means the number
    /// of novel classes the model was trained without.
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
            pipeline: PipelineConfig::default(),
            novelty: NoveltyConfig::default(),
            cluster: ClusterConfig {
                m: 0,
                ..ClusterConfig::default()
            },
            node: crate::ros::NodeConfig::default(),
        }
    }
}

impl RuntimeConfig {
    /// Reads and validates a YAML config file; errors name the file, the key and the line.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::from_yaml(&text, &path.display().to_string())
    }

    /// Parses and validates YAML text; `origin` names it in errors.
    pub fn from_yaml(text: &str, origin: &str) -> Result<Self> {
        let bad = |e: String| Error::Config(format!("{origin}: {e}"));
        let mut value: serde_norway::Value =
            serde_norway::from_str(text).map_err(|e| bad(e.to_string()))?;
        if value.is_null() {
            value = serde_norway::Value::Mapping(Default::default());
        }
        if let Some(cluster) = value.get_mut("cluster") {
            prepare_cluster(cluster).map_err(bad)?;
        }
        let cfg: RuntimeConfig = serde_norway::from_value(value).map_err(|e| bad(e.to_string()))?;
        cfg.validate().map_err(|e| bad(e.to_string()))?;
        Ok(cfg)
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
        Ok(())
    }

    /// The novelty detector for `meta`: the configured threshold, else the model's calibrated
    /// one. A model without calibration and no configured threshold is an error that says so.
    pub fn detector(&self, meta: &ModelMeta, model_path: &Path) -> Result<NoveltyDetector> {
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
    /// (`m = 0` becomes their number, at least 1).
    pub fn cluster_for(&self, classes: &ClassSets) -> ClusterConfig {
        let mut c = self.cluster.clone();
        if c.m == 0 {
            c.m = classes.novel.len().max(1);
        }
        c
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

/// `ClusterConfig` accepts unknown keys and defaults a missing `m` to its own default; here an
/// unknown key is an error and a missing `m` means "the model's novel classes" (0). The known
/// keys are read off a serialised default, so fields added later are accepted automatically.
fn prepare_cluster(v: &mut serde_norway::Value) -> std::result::Result<(), String> {
    if v.is_null() {
        *v = serde_norway::Value::Mapping(Default::default());
    }
    let known = serde_norway::to_value(ClusterConfig::default()).map_err(|e| e.to_string())?;
    let known: Vec<String> = known
        .as_mapping()
        .map(|m| {
            m.keys()
                .filter_map(|k| k.as_str().map(str::to_string))
                .collect()
        })
        .unwrap_or_default();
    let Some(map) = v.as_mapping_mut() else {
        return Err("cluster: expected a mapping".into());
    };
    for k in map.keys() {
        let name = k.as_str().unwrap_or("<non-string key>");
        if !known.iter().any(|n| n == name) {
            return Err(format!(
                "cluster: unknown field `{name}`, expected one of {}",
                known
                    .iter()
                    .map(|n| format!("`{n}`"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
    }
    if !map.contains_key("m") {
        map.insert("m".into(), 0u64.into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_text_gives_defaults() {
        let c = RuntimeConfig::from_yaml("", "t").unwrap();
        assert_eq!(c, RuntimeConfig::default());
        assert_eq!(c.cluster.m, 0);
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
    fn cluster_m_defaults_to_novel_count_unless_given() {
        let c = RuntimeConfig::from_yaml("cluster:\n  seed: 4\n", "t").unwrap();
        assert_eq!(c.cluster.m, 0);
        assert_eq!(c.cluster.seed, 4);
        let sets = ClassSets {
            known: vec![0, 1],
            novel: vec![2, 3, 4],
        };
        assert_eq!(c.cluster_for(&sets).m, 3);
        let c = RuntimeConfig::from_yaml("cluster:\n  m: 7\n", "t").unwrap();
        assert_eq!(c.cluster_for(&sets).m, 7);
    }

    #[test]
    fn shipped_configs_parse_and_state_the_defaults() {
        // Each file promises that a missing key takes the value it shows: apart from the
        // layout-specific lines, it must equal the built-in defaults.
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
        let d = RuntimeConfig {
            layout: b.layout.clone(),
            model: b.model.clone(),
            ..RuntimeConfig::default()
        };
        assert_eq!(b, d);
        let h = RuntimeConfig::from_yaml(include_str!("../config/h2o.yaml"), "h2o.yaml").unwrap();
        assert_eq!(h.layout.as_deref(), Some("h2o"));
        let mut d = RuntimeConfig {
            layout: h.layout.clone(),
            ..RuntimeConfig::default()
        };
        d.pipeline.sync.slop_ns = 12_000_000;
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
