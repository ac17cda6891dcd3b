//! Model files: safetensors with the model's description in the header metadata.
//!
//! A model file must describe itself: the metadata key `owas.model` holds a JSON
//! [`ModelMeta`] (architecture, layout, output classes, novel classes, calibrated novelty
//! threshold, training provenance). Tensors use the reference implementation's names, so the
//! weights can be read by any safetensors tool. Extra tensors (optimizer state in training
//! checkpoints) live under the `train.` prefix and are ignored when a model is loaded. The
//! feature statistics of the feature-based novelty scores ([`crate::novelty`]) live under the
//! `novelty.` prefix, described by [`ModelMeta::feature_stats`].

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::model::{Config, Model};
use crate::novelty::{FeatureStats, FeatureStatsInfo, ScoreSelection};
use crate::openworld::{NoveltyDetector, ScoreKind};

/// Value of the `format` metadata key of every owas model file.
pub const FORMAT: &str = "owas-model";
/// Version of the metadata schema (2 added the feature statistics, the per-score thresholds
/// and the score selection; 3 the per-class score normalisation, whose thresholds an older
/// reader would apply to raw scores, so it must refuse the file; earlier files read as files
/// without what came later).
pub const VERSION: u32 = 3;

/// Everything about a model that is not a weight.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelMeta {
    /// Architecture and output classes.
    pub model: Config,
    /// Classes held out of training (names), detected as novel at test time.
    #[serde(default)]
    pub novel_classes: Vec<String>,
    /// Novelty detector calibrated on validation ID frames, when calibrated: the model's
    /// default score and its threshold.
    #[serde(default)]
    pub novelty: Option<NoveltyDetector>,
    /// A calibrated threshold for each score the model offers (same target recall), so that
    /// the runtime config may pick any of them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub thresholds: Vec<NoveltyDetector>,
    /// The feature statistics stored as `novelty.*` tensors, when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub feature_stats: Option<FeatureStatsInfo>,
    /// How the default score was chosen on validation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score_selection: Option<ScoreSelection>,
    /// Target ID recall the threshold was calibrated for.
    #[serde(default)]
    pub calibration_recall: Option<f64>,
    /// The thresholds of the offline protocol (whole sequences at once, see
    /// [`crate::config::Protocol`]), measured on the same validation bags at the same target
    /// recall with the same feature statistics; the first is the default score's.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub offline_thresholds: Vec<NoveltyDetector>,
    /// Free-form provenance: training config, epoch, validation metrics, seed.
    #[serde(default)]
    pub training: Option<serde_json::Value>,
}

impl ModelMeta {
    /// Metadata for an untrained model.
    pub fn new(model: Config) -> Self {
        Self {
            model,
            novel_classes: Vec::new(),
            novelty: None,
            thresholds: Vec::new(),
            feature_stats: None,
            score_selection: None,
            calibration_recall: None,
            offline_thresholds: Vec::new(),
            training: None,
        }
    }

    /// The layout this model is for.
    pub fn layout(&self) -> Result<Layout> {
        Layout::by_name(&self.model.layout)
    }

    /// The calibrated detector for `kind`: the default one or one of [`ModelMeta::thresholds`].
    pub fn detector_for(&self, kind: ScoreKind) -> Option<NoveltyDetector> {
        self.novelty
            .iter()
            .chain(&self.thresholds)
            .find(|d| d.kind == kind)
            .cloned()
    }

    /// The calibrated threshold of `kind` under `protocol` (see [`ModelMeta::detector_for`]).
    pub fn detector_under(
        &self,
        kind: ScoreKind,
        protocol: crate::config::Protocol,
    ) -> Option<NoveltyDetector> {
        match protocol {
            crate::config::Protocol::Online => self.detector_for(kind),
            crate::config::Protocol::Offline => self
                .offline_thresholds
                .iter()
                .find(|d| d.kind == kind)
                .cloned(),
        }
    }
}

/// Writes `model` with `meta` (and optional extra tensors, named `train.*`) to `path`
/// atomically ([`crate::fsutil`]), so a kill never leaves a half-written model.
pub fn save(
    path: &Path,
    model: &Model,
    meta: &ModelMeta,
    extra: &[(String, Tensor)],
) -> Result<()> {
    save_with_stats(path, model, meta, None, extra)
}

/// [`save`] with the feature statistics; `meta.feature_stats` must be set exactly when
/// `stats` is given.
pub fn save_with_stats(
    path: &Path,
    model: &Model,
    meta: &ModelMeta,
    stats: Option<&FeatureStats>,
    extra: &[(String, Tensor)],
) -> Result<()> {
    if meta.feature_stats.is_some() != stats.is_some() {
        return Err(Error::Other(
            "model metadata and feature statistics disagree on whether there are statistics".into(),
        ));
    }
    let mut tensors: Vec<(String, Tensor)> = model
        .named_vars()
        .into_iter()
        .map(|(n, v)| (n, v.as_tensor().clone()))
        .collect();
    for (n, t) in extra {
        if !n.starts_with("train.") {
            return Err(Error::Other(format!(
                "extra tensor `{n}` must be named train.*"
            )));
        }
        tensors.push((n.clone(), t.clone()));
    }
    if let Some(st) = stats {
        tensors.extend(st.tensors()?);
    }
    let mut md = HashMap::new();
    md.insert("format".to_string(), FORMAT.to_string());
    md.insert("owas.version".to_string(), VERSION.to_string());
    md.insert(
        "owas.model".to_string(),
        serde_json::to_string(meta).map_err(|e| Error::Other(format!("model metadata: {e}")))?,
    );
    let views: Vec<(String, Tensor)> = tensors
        .into_iter()
        .map(|(n, t)| Ok((n, t.to_device(&Device::Cpu)?.contiguous()?)))
        .collect::<Result<_>>()?;
    let bytes = safetensors::serialize(views.iter().map(|(n, t)| (n.as_str(), t)), Some(md))
        .map_err(|e| Error::Other(format!("serialising {}: {e}", path.display())))?;
    crate::fsutil::write_atomic(path, &bytes)
}

fn not_a_model(path: &Path, reason: impl Into<String>) -> Error {
    Error::NotAModel {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Reads only the metadata of a model file.
pub fn read_meta(path: &Path) -> Result<ModelMeta> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    meta_of(path, &bytes)
}

fn meta_of(path: &Path, bytes: &[u8]) -> Result<ModelMeta> {
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| not_a_model(path, format!("not a safetensors file ({e})")))?;
    let md = header
        .metadata()
        .as_ref()
        .ok_or_else(|| not_a_model(path, "no metadata in the header"))?;
    match md.get("format") {
        Some(f) if f == FORMAT => {}
        Some(f) => {
            return Err(not_a_model(
                path,
                format!("metadata format is `{f}`, expected `{FORMAT}`"),
            ))
        }
        None => {
            return Err(not_a_model(
                path,
                "safetensors file without an owas model description",
            ))
        }
    }
    let v: u32 = md
        .get("owas.version")
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| not_a_model(path, "missing owas.version"))?;
    if v > VERSION {
        return Err(not_a_model(
            path,
            format!("model format version {v} is newer than this owas ({VERSION})"),
        ));
    }
    let json = md
        .get("owas.model")
        .ok_or_else(|| not_a_model(path, "missing owas.model"))?;
    let meta: ModelMeta = serde_json::from_str(json)
        .map_err(|e| not_a_model(path, format!("bad owas.model metadata: {e}")))?;
    meta.model.validate()?;
    Ok(meta)
}

/// A loaded model file: the model, its metadata and any `train.*` tensors.
pub struct Loaded {
    pub model: Model,
    pub meta: ModelMeta,
    pub extra: HashMap<String, Tensor>,
    /// Feature statistics, when the file has them.
    pub stats: Option<FeatureStats>,
}

/// Loads a model file onto `device`.
pub fn load(path: &Path, device: &Device) -> Result<Loaded> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let meta = meta_of(path, &bytes)?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .map_err(|e| not_a_model(path, format!("unreadable tensors: {e}")))?;
    let model = Model::init(&meta.model, device)?;
    let mut extra = HashMap::new();
    let mut missing = Vec::new();
    for (name, _) in model.named_vars() {
        match tensors.get(&name) {
            Some(t) => model.set_var(&name, t).map_err(|e| {
                not_a_model(
                    path,
                    format!("{e} (file does not match its own description)"),
                )
            })?,
            None => missing.push(name),
        }
    }
    if !missing.is_empty() {
        return Err(not_a_model(
            path,
            format!("{} tensors missing, e.g. `{}`", missing.len(), missing[0]),
        ));
    }
    let stats = match &meta.feature_stats {
        Some(info) => Some(
            FeatureStats::from_tensors(&tensors, info.knn_k)
                .map_err(|e| not_a_model(path, e.to_string()))?,
        ),
        None => None,
    };
    if let (Some(s), Some(info)) = (&stats, &meta.feature_stats) {
        if s.dim() != meta.model.feat_dim()
            || info.dim != s.dim()
            || s.num_classes() > meta.model.num_classes()
        {
            return Err(not_a_model(
                path,
                format!(
                    "feature statistics of dimension {} for {} classes do not fit the model \
                     ({} feature channels, {} classes)",
                    s.dim(),
                    s.num_classes(),
                    meta.model.feat_dim(),
                    meta.model.num_classes()
                ),
            ));
        }
        // A normalisation with fewer columns would leave some predicted classes' raw scores
        // against a threshold on normalised ones.
        for kind in s.normalised_scores() {
            let cols = s.norm(kind).map_or(0, |n| n.mean.len());
            if cols != meta.model.num_classes() {
                return Err(not_a_model(
                    path,
                    format!(
                        "feature statistics: `novelty.class_norm.{}` has {cols} classes for a \
                         model with {}",
                        kind.name(),
                        meta.model.num_classes()
                    ),
                ));
            }
        }
    }
    for (name, t) in tensors {
        if name.starts_with("train.") {
            extra.insert(name, t.to_device(device)?);
        }
    }
    Ok(Loaded {
        model,
        meta,
        extra,
        stats,
    })
}

/// Loads a model and checks that it was made for `layout`.
pub fn load_for_layout(path: &Path, layout: &str, device: &Device) -> Result<Loaded> {
    let meta = read_meta(path)?;
    if meta.model.layout != layout {
        return Err(Error::LayoutMismatch {
            path: path.to_path_buf(),
            model: meta.model.layout.clone(),
            wanted: layout.to_string(),
        });
    }
    load(path, device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Mode;

    fn tiny(layout: &str) -> Config {
        let l = Layout::by_name(layout).unwrap();
        let mut c = Config::epgcn(
            layout,
            l.known_classes()
                .iter()
                .map(|&i| l.class_names[i].clone())
                .collect(),
        );
        c.encoder_widths = [8, 8, 16];
        c.teu_width = 8;
        c
    }

    #[test]
    fn round_trip_keeps_weights_and_meta() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.safetensors");
        let m = Model::init(&tiny("bimacs"), &Device::Cpu).unwrap();
        let mut meta = ModelMeta::new(m.net.config().clone());
        meta.novel_classes = vec!["screw".into()];
        meta.novelty = Some(NoveltyDetector {
            kind: Default::default(),
            threshold: 0.25,
        });
        save(
            &p,
            &m,
            &meta,
            &[(
                "train.step".into(),
                Tensor::new(&[3f32], &Device::Cpu).unwrap(),
            )],
        )
        .unwrap();
        let l = load(&p, &Device::Cpu).unwrap();
        assert_eq!(l.meta, meta);
        assert!(l.extra.contains_key("train.step"));
        let x = Tensor::randn(0f32, 1.0, (1, 3, 8, 26), &Device::Cpu).unwrap();
        let a = m.net.forward_t(&x, Mode::Eval).unwrap().logits;
        let b = l.model.net.forward_t(&x, Mode::Eval).unwrap().logits;
        let d = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(d, 0.0);
    }

    #[test]
    fn other_layout_and_non_models_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.safetensors");
        let m = Model::init(&tiny("h2o"), &Device::Cpu).unwrap();
        save(&p, &m, &ModelMeta::new(m.net.config().clone()), &[]).unwrap();
        let e = load_for_layout(&p, "bimacs", &Device::Cpu).err().unwrap();
        assert!(matches!(e, Error::LayoutMismatch { .. }), "{e}");
        assert!(e.to_string().contains("h2o") && e.to_string().contains("bimacs"));

        let junk = dir.path().join("junk.safetensors");
        std::fs::write(&junk, b"definitely not a model").unwrap();
        assert!(matches!(
            load(&junk, &Device::Cpu).err().unwrap(),
            Error::NotAModel { .. }
        ));

        // A valid safetensors file without owas metadata.
        let plain = dir.path().join("plain.safetensors");
        let t = Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap();
        candle_core::safetensors::save(&HashMap::from([("w".to_string(), t)]), &plain).unwrap();
        let e = load(&plain, &Device::Cpu).err().unwrap();
        assert!(e.to_string().contains("not an owas model"), "{e}");
    }
}
