//! A model ready to run: loading, engine choice, and the [`WindowModel`]s behind every
//! pipeline.
//!
//! [`Runtime`] resolves a [`RuntimeConfig`] against a model file (layout check, classes,
//! novelty detector, clusterer settings) once; the node, the replay, the evaluation, the
//! calibration and the latency benchmark all build their pipelines and sessions from it, so
//! they run the same model the same way. Two engines compute the same function:
//! - `fast` ([`FastRunner`]): [`FastEpgcn`], BatchNorm folded into the convolutions and
//!   every layer a GEMM; the default.
//! - `candle` ([`CandleRunner`]): the candle model as trained, in eval mode; the reference.
//!
//! Both take the window as the stream holds it (`[t, V, 3]` coordinates) and return plain
//! vectors.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::Device;

use crate::checkpoint::{self, ModelMeta};
use crate::config::{class_sets, Engine, RuntimeConfig};
use crate::error::Result;
use crate::layout::Layout;
use crate::metrics::ClassSets;
use crate::model::fast::FastEpgcn;
use crate::model::runner::batch_input;
use crate::model::{Epgcn, Mode, Model};
use crate::novelty::{FeatureStats, Novelty};
use crate::openworld::{ClusterConfig, NoveltyDetector};
use crate::stream::{Pipeline, PipelineConfig, Session, SessionConfig, WindowModel, WindowOutput};

/// A loaded model with everything the pipeline needs, resolved from a [`RuntimeConfig`].
pub struct Runtime {
    /// The configuration as given (with the model path in effect).
    pub config: RuntimeConfig,
    /// The model file (or, for a model made in memory, what it is called in logs).
    pub model_path: PathBuf,
    /// The model file's metadata.
    pub meta: ModelMeta,
    /// The model's layout.
    pub layout: Layout,
    /// Known (model order) and novel layout classes.
    pub classes: ClassSets,
    /// Names of the model's classes, in model order.
    pub class_names: Vec<String>,
    /// The novelty decision in effect.
    pub detector: NoveltyDetector,
    /// Clusterer settings in effect (`m` resolved).
    pub cluster: ClusterConfig,
    /// The model's feature statistics, when it has them.
    pub stats: Option<Arc<FeatureStats>>,
    net: Epgcn,
    fast: Option<Arc<FastEpgcn>>,
    device: Device,
}

impl Runtime {
    /// Loads the model named by `model` (or else by the config) for the config's layout.
    pub fn load(config: &RuntimeConfig, model: Option<&Path>) -> Result<Self> {
        let path = model
            .map(Path::to_path_buf)
            .or_else(|| config.model.clone())
            .ok_or_else(|| {
                crate::Error::Config(
                    "no model given (use --model or `model:` in the config)".into(),
                )
            })?;
        let device = Device::Cpu;
        let loaded = match &config.layout {
            Some(l) => checkpoint::load_for_layout(&path, l, &device)?,
            None => checkpoint::load(&path, &device)?,
        };
        Self::from_model(config, loaded.model, loaded.meta, loaded.stats, path)
    }

    /// A runtime around a model already in memory (the latency benchmark's untrained one);
    /// `origin` names it in logs and reports.
    pub fn from_model(
        config: &RuntimeConfig,
        model: Model,
        meta: ModelMeta,
        stats: Option<FeatureStats>,
        origin: PathBuf,
    ) -> Result<Self> {
        let layout = meta.layout()?;
        if let Some(l) = &config.layout {
            if l != &layout.name {
                return Err(crate::Error::LayoutMismatch {
                    path: origin,
                    model: layout.name.clone(),
                    wanted: l.clone(),
                });
            }
        }
        let classes = class_sets(&layout, &meta)?;
        let detector = config.detector(&meta, &origin)?;
        let stats = stats.map(Arc::new);
        // Refuses a feature score for a model without statistics before anything runs.
        Novelty::new(detector.clone(), stats.clone())?;
        let cluster = config.cluster_for(&classes, stats.is_some());
        let mut config = config.clone();
        let fast = match config.engine {
            Engine::Fast if FastEpgcn::covers(model.net.config()) => {
                Some(Arc::new(FastEpgcn::from_model(&model)?))
            }
            Engine::Fast => {
                // The model still runs, on the reference path; the report and the log say so.
                tracing::warn!(
                    encoder = model.net.config().encoder.name(),
                    "the fast engine does not implement this encoder: running on candle"
                );
                config.engine = Engine::Candle;
                None
            }
            Engine::Candle => None,
        };
        config.model = Some(origin.clone());
        if config.protocol == crate::config::Protocol::Offline {
            config.pipeline = config.pipeline.offline();
        } else if let Some(f) = &meta.feature_stats {
            let p = &config.pipeline;
            // 0 and 1 both mean frame scores.
            let (fp, pp) = (f.novelty_pool.max(1), p.novelty_pool.max(1));
            if config.novelty.threshold.is_none()
                && (f.window, f.hop, f.lookahead, fp) != (p.window, p.hop, p.lookahead, pp)
            {
                tracing::warn!(
                    "the model's thresholds were calibrated at window {}, hop {}, lookahead {}, \
                     novelty_pool {}; this pipeline runs at {}, {}, {}, {}: ID recall may miss \
                     its target (`owas calibrate` with this config measures them again)",
                    f.window,
                    f.hop,
                    f.lookahead,
                    fp,
                    p.window,
                    p.hop,
                    p.lookahead,
                    pp
                );
            }
        }
        tracing::info!(
            model = %origin.display(),
            layout = %layout.name,
            engine = ?config.engine,
            known = classes.known.len(),
            novel = classes.novel.len(),
            score = ?detector.kind,
            threshold = detector.threshold,
            "model loaded"
        );
        Ok(Runtime {
            class_names: meta.model.classes.clone(),
            config,
            model_path: origin,
            layout,
            classes,
            detector,
            cluster,
            stats,
            net: model.net,
            fast,
            device: model.device,
            meta,
        })
    }

    /// Runs the same model under another novelty rule from now on: `detector` with `stats`
    /// (calibration measures the scores of statistics it has not written yet this way). A
    /// feature score without statistics is refused, as at loading.
    pub fn set_novelty(
        &mut self,
        detector: NoveltyDetector,
        stats: Option<Arc<FeatureStats>>,
    ) -> Result<()> {
        Novelty::new(detector.clone(), stats.clone())?;
        self.cluster = self.config.cluster_for(&self.classes, stats.is_some());
        self.detector = detector;
        self.stats = stats;
        Ok(())
    }

    /// The model as a [`WindowModel`] for the configured engine (weights shared, not copied).
    pub fn window_model(&self) -> Box<dyn WindowModel + Send> {
        WorkerModels {
            fast: self.fast.clone(),
            net: self.net.clone(),
            device: self.device.clone(),
        }
        .model()
    }

    /// Window models for a worker thread (parallel replay): the fast engine's weights copied
    /// with a workspace of their own and `threads` GEMM threads; the candle engine's shared
    /// as they are.
    pub fn worker_models(&self, threads: usize) -> WorkerModels {
        WorkerModels {
            fast: self.fast.as_ref().map(|f| Arc::new(f.fork(threads))),
            net: self.net.clone(),
            device: self.device.clone(),
        }
    }

    /// A fresh pipeline around this model with the configured settings.
    pub fn pipeline(&self) -> Result<Pipeline> {
        self.pipeline_with(&self.config.pipeline)
    }

    /// A fresh pipeline around this model with other window, hop or sync settings (the
    /// latency benchmark's sweep).
    pub fn pipeline_with(&self, cfg: &PipelineConfig) -> Result<Pipeline> {
        self.pipeline_on(self.window_model(), cfg)
    }

    /// A fresh pipeline with `cfg` that runs `model` (a [`WindowModel`] over this runtime's
    /// network).
    fn pipeline_on(
        &self,
        model: Box<dyn WindowModel + Send>,
        cfg: &PipelineConfig,
    ) -> Result<Pipeline> {
        Pipeline::with_novelty(
            &self.layout,
            model,
            self.class_names.clone(),
            Novelty::new(self.detector.clone(), self.stats.clone())?,
            &self.cluster,
            cfg,
        )
    }

    /// A session around a fresh pipeline.
    pub fn session(&self, cfg: SessionConfig) -> Result<Session> {
        self.session_on(self.window_model(), cfg)
    }

    /// A session around a fresh pipeline with the configured settings that runs `model`
    /// (a [`WindowModel`] wrapping this runtime's network, as parallel replay's).
    pub fn session_on(
        &self,
        model: Box<dyn WindowModel + Send>,
        cfg: SessionConfig,
    ) -> Result<Session> {
        let pipeline = self.pipeline_on(model, &self.config.pipeline)?;
        Ok(Session::new(&self.layout, pipeline, cfg))
    }
}

/// Window models over one copy of a runtime's weights (see [`Runtime::worker_models`]).
pub struct WorkerModels {
    fast: Option<Arc<FastEpgcn>>,
    net: Epgcn,
    device: Device,
}

impl WorkerModels {
    /// A window model over these weights.
    pub fn model(&self) -> Box<dyn WindowModel + Send> {
        match &self.fast {
            Some(net) => Box::new(FastRunner::new(net.clone())),
            None => Box::new(CandleRunner {
                net: self.net.clone(),
                device: self.device.clone(),
            }),
        }
    }
}

/// [`FastEpgcn`] as a [`WindowModel`], on the window's own slice; pipelines of one
/// [`Runtime`] share its weights.
pub struct FastRunner {
    net: Arc<FastEpgcn>,
}

impl FastRunner {
    /// Wraps a fast network.
    pub fn new(net: Arc<FastEpgcn>) -> Self {
        FastRunner { net }
    }
}

impl WindowModel for FastRunner {
    fn infer(&mut self, coords: &[f32], t: usize) -> Result<WindowOutput> {
        let (logits, feat) = self.net.forward_window(coords, t)?;
        Ok(WindowOutput { logits, feat })
    }

    fn num_classes(&self) -> usize {
        self.net.config().num_classes()
    }

    fn feat_dim(&self) -> usize {
        self.net.config().feat_dim()
    }
}

/// The eval-mode candle model as a [`WindowModel`] (the reference engine).
pub struct CandleRunner {
    net: Epgcn,
    device: Device,
}

impl CandleRunner {
    /// Wraps a network (its weights are shared, not copied).
    pub fn new(net: Epgcn, device: Device) -> Self {
        CandleRunner { net, device }
    }
}

impl WindowModel for CandleRunner {
    fn infer(&mut self, coords: &[f32], t: usize) -> Result<WindowOutput> {
        let x = batch_input(&[coords], t, self.net.num_nodes(), &self.device)?;
        let out = self.net.forward_t(&x, Mode::Eval)?;
        Ok(WindowOutput {
            logits: out.logits.squeeze(0)?.flatten_all()?.to_vec1::<f32>()?,
            feat: out.feat.squeeze(0)?.flatten_all()?.to_vec1::<f32>()?,
        })
    }

    fn num_classes(&self) -> usize {
        self.net.config().num_classes()
    }

    fn feat_dim(&self) -> usize {
        self.net.config().feat_dim()
    }
}
