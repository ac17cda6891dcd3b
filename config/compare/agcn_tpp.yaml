# Comparison system: AGCN+TPP (the paper's Table I)
# 2s-AGCN's joint stream (Shi et al. 2019) under PGCN's decoder (JPU + TPP +
# (1,V) classifier), cross-entropy only, as the paper trains the comparison systems;
# 5.42 M parameters at K = 14, V = 26 (`owas info` on this file).
# The paper's recipe (EPGCN-SPEC section 5): full-size widths, SGD with Nesterov momentum 0.9,
# weight decay 1e-3, batch 16, 60 epochs, lr 0.1 decayed by 0.95 per epoch, windows of 120
# frames every 10 frames. Data: the synthetic benchmark (`owas synth --layout bimacs --out
# data/synth_bimacs`) or an imported dataset (`owas import ...`).
# Train:  owas train --config config/compare/agcn_tpp.yaml

# Graph layout: bimacs (26 nodes) or h2o (50 nodes).
layout: bimacs
# Seed of the weight initialisation and of every random choice in training.
seed: 1
# Output folder: best.safetensors, last.safetensors (for --resume), metrics.jsonl, curves.png.
output: runs/compare/agcn_tpp
# Start from a model file's weights instead of a fresh initialisation (to fine-tune, or to
# train a finished model on); it must have this config's architecture and held-out
# classes, and the optimiser starts fresh. Omitted = fresh weights (`owas train --init`).
# init: models/some_model.safetensors

data:
  # Bags or folders of bags (searched recursively for *.mcap).
  train: [data/synth_bimacs/train]
  val: [data/synth_bimacs/val]
  # Windows of `window` frames cut every `stride` frames.
  window: 120
  stride: 10
  # Novel classes held out of training; omitted = the layout's default set.
  # novel_classes: []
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
  encoder: agcn
  # teu = EPGCN's TEU decoder (+ TPP + node-mean 1x1 classifier); pgcn = JPU + (1,V) classifier.
  decoder: pgcn
  # Encoder stage widths.
  encoder_widths: [64, 128, 256]
  # JPU projection width (pgcn).
  jpu_width: 64
  # TEU width c (teu); 134 gives 5.63 M parameters at K = 14, V = 26.
  teu_width: 134

loss:
  # Mixup on inputs, lambda ~ Beta(alpha, alpha).
  mixup: false
  mixup_alpha: 0.2
  # Temporal clustering loss (L_intra + L_inter, EMA class means with anchors).
  temporal_clustering: false
  # Features it acts on: decoder (the decoder map) or g4 (encoder tap G4).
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
  epochs: 60

augment:
  # Rotation about the vertical axis (degrees), scale range, shift (mm).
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
  # Normalise every score per predicted class (minus the mean, over the spread, of the
  # validation known frames the model gave that class) before the threshold is set, so that
  # naturally uncertain classes do not flag their own frames. Applies with feature_stats.
  class_norm: true
