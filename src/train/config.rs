//! The training config (`config/train_*.yaml`): its sections, defaults and validation.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::layout::Layout;
use crate::loss::TcConfig;
use crate::model::{ClassifierKind, Config as ModelConfig, DecoderKind, EncoderKind};
use crate::openworld::ScoreKind;
use crate::stream::SyncConfig;

/// Where training data comes from and how it is cut.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Bags or folders of bags (`*.mcap`, searched recursively) for training.
    pub train: Vec<PathBuf>,
    /// Bags or folders of bags for validation.
    pub val: Vec<PathBuf>,
    /// Window length in frames.
    #[serde(default = "d_window")]
    pub window: usize,
    /// Frames between window starts.
    #[serde(default = "d_stride")]
    pub stride: usize,
    /// Windows per take reaching before its first frame, front-padded as the pipeline pads
    /// the start of a stream (`pipeline.start: pad`), so that regime is trained for.
    #[serde(default = "d_start_windows")]
    pub start_windows: usize,
    /// Novel classes (names) held out of training; default: the layout's.
    #[serde(default)]
    pub novel_classes: Option<Vec<String>>,
    /// Frame assembly from messages (the node's settings).
    #[serde(default)]
    pub sync: SyncConfig,
}
fn d_window() -> usize {
    120
}
fn d_stride() -> usize {
    10
}
fn d_start_windows() -> usize {
    3
}

/// The architecture to train (the classes come from the layout's known classes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArchConfig {
    /// Encoder network: pgcn (EPGCN's), stgcn or agcn (the paper's comparison systems).
    #[serde(default)]
    pub encoder: EncoderKind,
    pub decoder: DecoderKind,
    #[serde(default)]
    pub classifier: Option<ClassifierKind>,
    pub encoder_widths: [usize; 3],
    #[serde(default = "d_jpu")]
    pub jpu_width: usize,
    #[serde(default = "d_teu")]
    pub teu_width: usize,
}
fn d_jpu() -> usize {
    64
}
fn d_teu() -> usize {
    134
}

/// Which features the temporal clustering loss acts on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TcOn {
    /// The decoder map averaged over nodes (`feat`; EPGCN).
    Decoder,
    /// Encoder tap G4 averaged over nodes (an ablation row).
    G4,
}

impl TcOn {
    /// Width of these features in a model of `model`.
    pub fn feat_dim(self, model: &ModelConfig) -> usize {
        match self {
            TcOn::Decoder => model.feat_dim(),
            TcOn::G4 => model.encoder_widths[0],
        }
    }
}

/// Loss terms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    /// Mixup on inputs.
    pub mixup: bool,
    /// α of λ ~ Beta(α, α).
    #[serde(default = "d_alpha")]
    pub mixup_alpha: f64,
    /// The temporal clustering loss.
    pub temporal_clustering: bool,
    #[serde(default = "d_tc_on")]
    pub tc_on: TcOn,
    #[serde(default)]
    pub tc: TcConfig,
}
fn d_alpha() -> f64 {
    0.2
}
fn d_tc_on() -> TcOn {
    TcOn::Decoder
}

/// Optimiser and schedule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    pub lr: f64,
    pub momentum: f64,
    pub nesterov: bool,
    pub weight_decay: f64,
    /// Learning rate factor per epoch.
    pub lr_decay: f64,
    pub batch_size: usize,
    pub epochs: usize,
}

/// Random augmentation of each training window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AugmentConfig {
    /// Rotation about the vertical (y) axis, uniform in ±degrees.
    pub rotation_deg: f64,
    /// Scale, uniform in [lo, hi].
    pub scale: [f64; 2],
    /// Shift per axis, uniform in ±shift (data units: mm for bimacs, m for h2o).
    pub shift: f64,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            rotation_deg: 10.0,
            scale: [0.9, 1.1],
            shift: 0.0,
        }
    }
}

/// Novelty threshold calibration after training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationConfig {
    /// The default score; with `feature_stats`, the fallback that stays default unless
    /// another score separates held-out validation classes clearly better.
    pub score: ScoreKind,
    /// Fraction of validation ID frames that must stay known.
    pub target_id_recall: f64,
    /// Measure the decoder-feature statistics of the best model through the online pipeline
    /// (training bags), calibrate every score and choose the default one on validation
    /// ([`crate::novelty`]).
    #[serde(default = "d_true")]
    pub feature_stats: bool,
    /// Runtime config whose pipeline (window, hop, lookahead, start, fusion, smoothing)
    /// decides the calibration frames, i.e. the deployment's; `None` = the built-in runtime
    /// defaults. Its sync settings are replaced by `data.sync`.
    #[serde(default)]
    pub runtime: Option<PathBuf>,
    /// Normalise every score per predicted class before its threshold is set
    /// ([`crate::novelty::ScoreNorm`]); applies with `feature_stats`.
    #[serde(default = "d_true")]
    pub class_norm: bool,
}

fn d_true() -> bool {
    true
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        Self {
            score: ScoreKind::MaxSoftmax,
            target_id_recall: 0.95,
            feature_stats: true,
            runtime: None,
            class_norm: true,
        }
    }
}

/// A whole training run, as read from `config/*.yaml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub layout: String,
    pub seed: u64,
    /// Output folder: checkpoints and the metrics log (and `owas train` draws curves.png there).
    pub output: PathBuf,
    /// A model file whose weights the run starts from instead of a fresh initialisation (to
    /// fine-tune, or to train a finished model on); it must have this config's architecture,
    /// layout and held-out classes. The optimiser starts fresh. `--resume` takes precedence.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<PathBuf>,
    pub data: DataConfig,
    pub model: ArchConfig,
    pub loss: LossConfig,
    pub optim: OptimConfig,
    #[serde(default)]
    pub augment: AugmentConfig,
    #[serde(default)]
    pub calibration: CalibrationConfig,
}

impl TrainConfig {
    /// Reads and checks a YAML config ([`crate::config::load`] without overrides).
    pub fn from_file(path: &Path) -> Result<Self> {
        crate::config::load(Some(path), &[])
    }

    /// Consistency checks with messages that name the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(Error::Config(m.to_string()));
        let layout = Layout::by_name(&self.layout)?;
        if self.data.window == 0 || !self.data.window.is_multiple_of(4) {
            return bad("data.window must be a positive multiple of 4");
        }
        if self.data.stride == 0 {
            return bad("data.stride must be >= 1");
        }
        if self.optim.batch_size == 0 || self.optim.epochs == 0 {
            return bad("optim.batch_size and optim.epochs must be >= 1");
        }
        if !positive(self.optim.lr) || !(0.0..1.0).contains(&self.optim.momentum) {
            return bad("optim.lr must be > 0 and optim.momentum in [0, 1)");
        }
        if !positive(self.loss.mixup_alpha) {
            return bad("loss.mixup_alpha must be > 0");
        }
        let [lo, hi] = self.augment.scale;
        // Drawing a scale panics on bounds that are not finite and ordered (NaN included).
        let scale_ok = positive(lo) && lo <= hi && hi.is_finite();
        if !scale_ok {
            return bad("augment.scale must be [lo, hi] with 0 < lo <= hi");
        }
        if let Some(n) = &self.data.novel_classes {
            for c in n {
                if layout.class_id(c).is_none() {
                    return Err(Error::Config(format!(
                        "data.novel_classes: `{c}` is not a {} class",
                        layout.name
                    )));
                }
            }
        }
        self.model_config()?.validate()?;
        if self.calibration.score.needs_features() && !self.calibration.feature_stats {
            return bad("calibration.score needs calibration.feature_stats: true");
        }
        if self.loss.temporal_clustering {
            let d = self.tc_feat_dim()?;
            let k = self.known_classes()?.len();
            if d < k {
                return Err(Error::Config(format!(
                    "the clustering loss needs a feature width >= {k} classes, the model gives {d}"
                )));
            }
        }
        Ok(())
    }

    /// Names of the novel classes.
    pub fn novel_classes(&self) -> Result<Vec<String>> {
        let layout = Layout::by_name(&self.layout)?;
        Ok(match &self.data.novel_classes {
            Some(n) => n.clone(),
            None => layout
                .novel_classes
                .iter()
                .map(|&i| layout.class_names[i].clone())
                .collect(),
        })
    }

    /// Layout ids of the known classes, in layout order (= model class order).
    pub fn known_classes(&self) -> Result<Vec<usize>> {
        let layout = Layout::by_name(&self.layout)?;
        let novel = self.novel_classes()?;
        Ok((0..layout.num_classes())
            .filter(|&c| !novel.contains(&layout.class_names[c]))
            .collect())
    }

    /// Width of the features the temporal clustering loss acts on.
    pub fn tc_feat_dim(&self) -> Result<usize> {
        Ok(self.loss.tc_on.feat_dim(&self.model_config()?))
    }

    /// The model configuration this run trains.
    pub fn model_config(&self) -> Result<ModelConfig> {
        let layout = Layout::by_name(&self.layout)?;
        let classes = self
            .known_classes()?
            .iter()
            .map(|&c| layout.class_names[c].clone())
            .collect();
        Ok(ModelConfig {
            layout: self.layout.clone(),
            classes,
            encoder: self.model.encoder,
            decoder: self.model.decoder,
            classifier: self.model.classifier,
            encoder_widths: self.model.encoder_widths,
            jpu_width: self.model.jpu_width,
            teu_width: self.model.teu_width,
            in_channels: 3,
        })
    }
}

/// `x > 0`; false for NaN, which a negated `>` would let through.
fn positive(x: f64) -> bool {
    x > 0.0
}

impl crate::config::Loadable for TrainConfig {
    fn check(&self) -> Result<()> {
        self.validate()
    }
}
