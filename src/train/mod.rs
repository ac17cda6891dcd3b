//! Training EPGCN (and the ablation rows) on bags, through the same frame assembly as the node.
//!
//! Recipe (EPGCN-SPEC §5): SGD with Nesterov momentum and weight decay, exponential learning
//! rate decay per epoch, windows of `window` frames cut every `stride` frames from training
//! takes (windows touching a novel-class frame are dropped), random rotation / scale / shift,
//! Mixup with λ ~ Beta(α, α), cross-entropy ignoring unlabelled frames plus β·(L_intra + L_inter)
//! on the decoder features. Validation each epoch keeps the best checkpoint (accuracy, ties by
//! loss); the novelty threshold is calibrated on validation ID frames at the end.
//!
//! Every random choice of epoch `e` comes from a generator seeded with `(seed, e)`, so a run
//! resumed after epoch `e` continues exactly as the uninterrupted run would have.
//!
//! The parts: [`TrainConfig`] (the YAML config and its checks); [`TrainingData`] (bags read
//! into takes, the training windows) and [`Batcher`] (augmented, mixed [`Batch`]es); [`Sgd`]
//! (the one optimiser, with its learning rate schedule); [`Trainer`], whose
//! [`Trainer::step`] is the one training step, driven epoch by epoch by [`run`] (and by
//! [`time_epoch`] and the training benchmark).

mod config;
mod data;
mod optim;
mod trainer;

pub use config::{
    ArchConfig, AugmentConfig, CalibrationConfig, DataConfig, LossConfig, OptimConfig, TcOn,
    TrainConfig,
};
pub use data::{
    augment, cut_windows, load_sequences, load_sequences_salvaged, Batch, Batcher, DamagedBags,
    Mixup, Sequence, Split, TrainingData, WindowRef, NOVEL,
};
pub use optim::{Sgd, SgdConfig};
pub use trainer::{
    device_by_name, run, time_epoch, validate, EpochDone, EpochRecord, EpochTiming, RunOptions,
    StepResult, StepTimes, TrainSummary, Trainer, ValResult,
};

/// Bag discovery lives in [`crate::bag`]; re-exported for the commands that train.
pub use crate::bag::find_bags;
