# Hold-out study of the number of novel classes (README, "How many new actions?"): the
# small Bimacs model of config/train_bimacs_small.yaml trained with 3 class(es) held out,
# [screw, drink, wipe], on the synthetic benchmark made with every class in training:
#   owas synth --layout bimacs --seed 404 --set novel_in_train=true --out data/holdout_b404
#   owas train --config config/holdout/bimacs_m3.yaml
# Seed 404 is a benchmark seed that nothing was tuned on; the README's other seeds train with
# --set "data.train=[data/holdout_bS/train]" --set "data.val=[data/holdout_bS/val]".
# The shipped model's schedule: 20 epochs at lr decay 0.95, about 28 minutes per model with
# two trained side by side on 2 cores, RAYON_NUM_THREADS=1 each. The README's earlier rows
# had 8 epochs at decay 0.85: --set optim.epochs=8 --set optim.lr_decay=0.85.

# Graph layout: bimacs (26 nodes) or h2o (50 nodes).
layout: bimacs
# Seed of the weight initialisation and of every random choice in training.
seed: 1
# Output folder: best.safetensors (the model), last.safetensors (for --resume),
# metrics.jsonl (one line per epoch) and curves.png.
output: runs/holdout_m3
# Start from a model file's weights instead of a fresh initialisation (to fine-tune, or to
# train a finished model on); it must have this config's architecture and held-out
# classes, and the optimiser starts fresh. Omitted = fresh weights (`owas train --init`).
# init: models/some_model.safetensors

data:
  # Bags or folders of bags (searched recursively for *.mcap).
  train: [data/holdout_b404/train]
  val: [data/holdout_b404/val]
  # Training windows: `window` frames cut every `stride` frames (the paper: 120 / 10).
  window: 120
  stride: 40
  # Extra windows per take that reach before its first frame (with window/6, window/2 and
  # 5·window/6 real frames for 3), front-padded with copies of the first frame exactly as
  # the pipeline pads a young stream (pipeline.start: pad); 0 = none.
  start_windows: 3
  # Novel classes held out of training; omitted = the layout's (screw, drink, wipe).
  novel_classes: [screw, drink, wipe]
  # Frame assembly from the skeleton and objects topics (the node's settings).
  sync:
    slop_ns: 20000000
    max_wait_ns: 250000000
    max_pending: 64
    max_objects_buffer: 256

model:
  # Encoder: pgcn (EPGCN's attention graph conv), stgcn (ST-GCN), agcn (the joint stream of
  # 2s-AGCN) or ctrgcn (CTR-GCN); under decoder pgcn the last three are the paper's
  # ST-GCN+TPP, AGCN+TPP and CTR-GCN+TPP (config/compare/). The fast engine implements
  # all but ctrgcn, which runs on candle.
  encoder: pgcn
  # teu = EPGCN (TEU decoder + TPP + node-mean 1x1 classifier); pgcn = the JPU baseline.
  decoder: teu
  # Classifier: omitted = the decoder's own (mean1x1 for teu, joint for pgcn).
  # classifier: mean1x1
  # Encoder stage widths (full size: 64, 128, 256).
  encoder_widths: [8, 16, 32]
  # JPU width (pgcn only; full size 64).
  jpu_width: 8
  # TEU width c (full size 134); feat has 2c channels.
  teu_width: 16

loss:
  # Mixup on inputs, lambda ~ Beta(alpha, alpha).
  mixup: true
  mixup_alpha: 0.2
  # Temporal clustering loss on the decoder features (L_intra + L_inter).
  temporal_clustering: true
  # Which features it acts on: decoder (EPGCN) or g4 (an ablation row).
  tc_on: decoder
  tc:
    gamma: 0.9     # EMA factor of the class means
    delta: 1.0     # delta in 1 / (||mu_i - mu_j||^2 + delta)
    anchor: 20.0   # class means start at anchor * e_i
    beta: 1.0      # weight of the clustering term

optim:
  lr: 0.1
  momentum: 0.9
  nesterov: true
  weight_decay: 0.001
  # Learning rate multiplier per epoch.
  lr_decay: 0.95
  batch_size: 16
  epochs: 20

augment:
  # Rotation about the vertical axis (degrees), scale range and shift (mm for bimacs).
  rotation_deg: 10.0
  scale: [0.9, 1.1]
  shift: 50.0

calibration:
  # Default novelty score: max_softmax (1 - max probability), max_logit, energy,
  # mahalanobis or knn (feature scores). With feature_stats it is the fallback: another
  # score becomes the default only if it separates held-out validation classes by at least
  # 2 AUROC points more (see README, "Novelty scores").
  score: max_softmax
  # Share of validation in-distribution frames that must stay "known".
  target_id_recall: 0.95
  # After training, measure the decoder-feature statistics of the best model through the
  # online pipeline on the training bags (class means, shared covariance, k-NN bank),
  # calibrate a threshold for every score and choose the default one on validation.
  feature_stats: true
  # Runtime config whose pipeline (window, hop, lookahead, start, fusion, smoothing) decides
  # the calibration frames: the deployment's, so that the thresholds hold where the model
  # runs. null = the built-in runtime defaults. Its sync settings are data.sync's.
  runtime: config/bimacs.yaml
  # Normalise every score per predicted class (minus the mean, over the spread, of the
  # validation known frames the model gave that class) before the threshold is set, so that
  # naturally uncertain classes do not flag their own frames. Applies with feature_stats.
  class_norm: true
