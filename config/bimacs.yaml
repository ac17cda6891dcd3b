# Runtime configuration for the Bimacs layout (26 nodes: 12 body joints + 14 object
# centres, mm, 15 fps), read by `owas replay`, `owas eval` and `owas node`:
#   owas replay BAGS... --model MODEL --config config/bimacs.yaml
# Every key is optional: a missing key takes its built-in default, which is the value shown
# here except where a comment says "built-in default" (lookahead, smoothing, the novelty
# pool and the pseudo-class settings: this file is the deployment the shipped model was
# calibrated and measured for).
# Unknown keys are errors. Times are in nanoseconds, lengths in frames.
# Any key can be overridden on the command line: --set pipeline.hop=8 --set node.name=owas2

# Layout the deployment expects. A model trained for another layout is refused.
# Leave it out (or null) to accept whatever layout the model file names.
layout: bimacs

# Model file (self-describing safetensors: layout, classes, novel classes, calibrated
# threshold). Relative paths are relative to the working directory. `--model` (shorthand
# for --set model=PATH) overrides it.
# The shipped model (see README):
model: models/epgcn_bimacs_small.safetensors

# frame_id of the headers of /owas/actions and /owas/segments.
frame_id: camera

# Forward pass: fast (the GEMM path with BatchNorm folded into the convs, several times
# faster on a CPU) or candle (the model as trained; the reference the fast path is tested
# against).
engine: fast

# How frames are decided: online (the pipeline below, frame by frame, as the node decides)
# or offline (each sequence through the model at once, the paper's protocol; replay and
# eval only, with the model's offline thresholds). `owas eval --protocol` picks it too.
protocol: online

pipeline:
  # Window T: the model sees the last `window` frames (8 s at 15 fps; the training windows
  # have the same length).
  window: 120
  # Run the model every `hop` frames and decide the newest frames of the window. Smaller
  # means lower latency and more compute (one inference per `hop` frames).
  hop: 10
  # Frames a decision waits for, to see some future context (adds lookahead / fps seconds
  # of latency). hop + lookahead must not exceed window. 15 = 1 s: chosen from the
  # latency / F1 / h-score table in README.md (built-in default 0).
  lookahead: 15
  # While a stream is younger than one window: pad (fill the window in front with copies
  # of the first frame, as training pads windows reaching before a take's start), wait (no
  # inference until the window is full; the first full window decides the frames before
  # it, up to one window of latency once per stream) or short (the model sees only the
  # frames there are: a regime it was never trained on).
  start: pad
  # A frame is covered by every inference until it is decided (lookahead / hop + 1 of
  # them): mean (average their logits and features) or last (the deciding one only).
  fusion: mean
  # Novelty over the action: a frame's novelty score is the mean raw score of the last this
  # many frames of its run of the same predicted class, up to the newest frame decided or in
  # the lookahead (no added latency); 0 or 1 = each frame's own score. The thresholds must be
  # calibrated at the same value (the shipped model's are: `owas info`). 60 frames = 4 s,
  # chosen on the tuning seed 7 among 0, 30, 60 and 120 (README, "Decisions from all the
  # evidence").
  novelty_pool: 60
  # Causal smoothing of the decisions, in frames; 1 = off. Frames keep the current state
  # until a change has lasted, so smoothing adds no latency, only later switches.
  # Counted with the later frames already seen within the lookahead, so with enough
  # lookahead a confirmed change is taken where it starts. (Built-in defaults: 1, 1, 1.)
  # Here 15/4/8: chosen on the tuning seed 7 (the default benchmark's test split) as the
  # best F1@50 + end-to-end ACC_OOD over novel_enter 3-30, novel_exit 4-15, min_frames 4-15,
  # with the shipped model's per-class normalised scores (README, "Decisions from all the
  # evidence"). A novelty flag needs 1 s of novel-scored frames, most of them within the
  # lookahead, so short bursts of false alarms no longer cut known segments. With
  # novelty_pool 60 it stayed the best of 1/1/8, 3/8/8 and 15/4/8.
  smoothing:
    novel_enter: 15   # frames in a row scored novel before the novelty flag turns on
    novel_exit: 4     # frames in a row scored known before it turns off
    min_frames: 8     # frames in a row of a new known class before the label changes
  # Pairing of skeleton and objects messages into graph frames.
  sync:
    # Largest |skeleton stamp - objects stamp| that still pairs (also used to match ground
    # truth labels to frames). 20 ms is well under half the 66 ms frame period.
    slop_ns: 20000000
    # A skeleton waits at most this long (measured on the skeleton stream) for its objects
    # before it becomes a frame with zero object nodes. Must be >= slop_ns.
    max_wait_ns: 250000000
    # Most skeletons waiting for objects at once (bounds memory).
    max_pending: 64
    # Most objects messages kept for pairing at once (bounds memory).
    max_objects_buffer: 256

novelty:
  # Score that is thresholded: max_softmax (1 - max softmax probability, the paper's),
  # max_logit (-max logit), energy (-logsumexp of the logits), mahalanobis (squared
  # Mahalanobis distance of the frame's decoder feature to the nearest class mean) or knn
  # (distance of the normalised feature to its 10th nearest stored training feature). The
  # last two need feature statistics in the model file (`owas calibrate`; `owas info` lists
  # what a model carries). Leave it out to use the model's default score, chosen on
  # validation; a score the model has a calibrated threshold for needs no threshold here.
  # score: max_softmax
  # Threshold override: a frame is novel iff its score > threshold. Leave it out to use the
  # threshold calibrated on validation frames and stored in the model file; a model without
  # one is refused until a threshold is given here (or with --threshold).
  # threshold: 0.5

# Online clustering of novel frames into pseudo-classes (published label id =
# number of known classes + pseudo-class).
cluster:
  # Number of pseudo-classes M. auto = found as the stream goes: a pseudo-class opens when
  # novel frames form a persistent group far from every open one and from the known
  # classes (settings under `open`; needs a model with feature statistics, else it falls
  # back to the number below for 0). A number fixes M (the paper's protocol, online
  # K-means with the settings below); 0 = the number of novel classes the model was
  # trained without.
  m: auto
  # Seed of every random choice of the clusterer.
  seed: 0
  # Features kept for re-fits as a uniform sample over the whole stream ...
  memory: 768
  # ... and from the most recent frames, so that a class appearing late is represented.
  # Memory is (memory + recent) x feature size, whatever the stream's length.
  recent: 256
  # Novel frames seen before the first fit (until then every novel frame is novel-0).
  warmup: 32
  # Re-fit the centroids every this many novel frames.
  refit_every: 256
  # K-means restarts per re-fit.
  n_init: 3
  # Cap on a centroid's sample count in the online update (keeps following slow drift).
  max_weight: 1000
  # A novel frame is clustered by the mean feature of the last this many frames of its run
  # of novel frames, itself included (1 = each frame alone). One frame's feature follows
  # the phase of the motion; the mean over a second of one action does not. Causal: no
  # added latency. A frame decided known ends the run. (Built-in default 1; 30 chosen with
  # the `open` settings below, see there.)
  pool: 30
  # m: auto. Distances are measured in the space whitened by the known classes' shared
  # covariance, in units of their spread (the 90th percentile of the validation frames'
  # distance to their class mean, stored in the model file by calibration).
  # Here radius 0.8, min_support 60 and known_margin 0.9 (built-in defaults 1.0, 30, 1.2),
  # with pool 30: chosen on the tuning seed 7 over known_margin 0.9-1.1, radius 0.8-1.2,
  # pool 1/30 and min_support 30/60, by the online pseudo-class ACC_OOD of its test split,
  # among the settings that open no pseudo-class on seed 7's takes of known actions only
  # and whose one-step neighbours in the grid stay above 35 (README, "How many new
  # actions?").
  open:
    # A novel frame joins the nearest pseudo-class within radius x spread of its centroid.
    radius: 0.8
    # Novel frames that must gather within that radius before a pseudo-class opens (so a
    # single odd frame, or a burst shorter than this, opens nothing).
    min_support: 60
    # Novel frames a frame of no pseudo-class waits for its group before it is forgotten.
    horizon: 300
    # A group opens only if its mean lies farther than known_margin x radius x spread from
    # every known class mean (runs of false alarms of a known action gather near it).
    known_margin: 0.9
    # Pseudo-classes whose centroids come closer than merge x radius x spread become one;
    # the older id survives, the younger is never published again.
    merge: 0.5
    # Most pseudo-classes open at once (one more first merges the closest pair).
    max_classes: 16
    # A pseudo-class no frame joined for this many novel frames closes; 0 = never.
    ttl: 0

# The ROS 2 node (`owas node --config ...`). Command-line flags override these.
node:
  # Node name and namespace.
  name: owas
  namespace: /
  # DDS domain; null = the ROS_DOMAIN_ID environment variable (0 when unset).
  domain_id: null
  # Topic names (before remapping).
  topics:
    skeleton: /owas/skeleton      # owas_msgs/Skeleton in
    objects: /owas/objects        # owas_msgs/Objects in
    actions: /owas/actions        # owas_msgs/ActionSegmentation out
    segments: /owas/segments      # owas_msgs/ActionSegment out, when a segment closes
    markers: /owas/markers        # visualization_msgs/MarkerArray out (RViz, Foxglove)
    diagnostics: /diagnostics     # diagnostic_msgs/DiagnosticArray out
  # Remaps "from: to", as with --remap from:=to.
  remap: {}
  # Inputs: sensor-data style (best effort, keep last `depth`).
  input_qos:
    reliability: best_effort      # best_effort or reliable
    depth: 10
  # Outputs: reliable, keep last `depth`.
  output_qos:
    reliability: reliable
    depth: 10
  # frame_id of the markers; empty = the frame_id above.
  frame_id: ""
  # When inference falls behind: skip_hops (drop the oldest whole hop of queued frames) or
  # drop_oldest (drop single frames). Every dropped frame is counted in /diagnostics.
  backpressure:
    policy: skip_hops
    max_queued_frames: 30         # skeleton messages waiting for inference, at most
    max_queued_objects: 60        # objects messages waiting, at most
  # No input for this long (s) ends the stream: pending frames are decided and published.
  stream_gap_s: 2.0
  # A skeleton stamp this much (s) earlier than the last starts a new stream (bag restarted);
  # smaller steps back are rejected and counted.
  stamp_reset_s: 2.0
  # Period of /diagnostics (s).
  diagnostics_period_s: 1.0
  markers:
    enabled: true
    scale: null                   # layout units to metres; null = from the layout (mm: 0.001)
    joint_size: 0.04              # joint sphere diameter, m
    text_size: 0.08               # label text height, m
  # Stamp the node's own messages (diagnostics) with /clock instead of the wall clock, as
  # under `ros2 bag play --clock` (ROS's use_sim_time parameter).
  use_sim_time: false
  # The message types on topics.skeleton and topics.objects. TF, markers and poses are in
  # metres (REP-103) and scaled to the layout's unit; owas_msgs are in the layout's unit.
  sources:
    skeleton:
      # owas (owas_msgs/Skeleton), tf (tf2_msgs/TFMessage, one transform per joint: point
      # topics.skeleton at /tf) or markers (visualization_msgs/MarkerArray, one marker per
      # joint, as the Azure Kinect ROS driver's /body_tracking_data).
      format: owas
      # Tracker joint names to the layout's joints: a shipped map (openpose_body25 or azure_kinect for this layout;
      # config/joint_maps/) or a map file. Empty: the tracker uses the layout's names.
      joint_map: ""
      # tf: only transforms from this parent frame are joints; empty = any parent.
      tf_parent_frame: ""
      # tf: child frame of a joint; {joint} a tracker joint name, {body} the body id.
      tf_frame_pattern: "{joint}_{body}"
      # tf: a frame whose transforms stopped arriving is complete after this long (s).
      tf_frame_timeout_s: 0.1
      # markers: marker id = body id x stride + joint index.
      marker_id_stride: 100
      # With several people in view: nearest (to the sensor), most_confident, or fixed
      # (body_id). The body followed is reported in /diagnostics.
      body: nearest
      body_id: 0
    objects:
      # owas (owas_msgs/Objects) or pose_array (geometry_msgs/PoseArray, pose i the object
    #   labelled labels[i], NaN = not seen).
      format: owas
      labels: []
