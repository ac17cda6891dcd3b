# Synthetic open-world benchmark, H2O layout (50 nodes: 2 x 21 hand joints + the 8 box
# corners of the manipulated object; metres in the bags; camera frame of the head-mounted
# camera, OpenCV axes x right, y down, z forward; 30 fps).
#   owas synth --layout h2o --config config/synth_h2o.yaml --out DIR
# Every key is optional: a missing key takes the value shown here (the built-in default).
# Lengths below are in millimetres (converted to metres on output), times in seconds.
# Any key can be overridden on the command line: --set noise_mm=[1,3] --set subjects=5

layout: h2o

# Master seed; the data set is a pure function of this file.
seed: 7

# Subjects 1..=subjects (the real data set has four).
subjects: 4

# The test split is every recording of this subject (as subject 4 in the official split);
# only its takes contain the novel classes (put in cocoa, put in cappuccino, apply lotion,
# apply spray, read book, read espresso, spray spray, squeeze lotion).
test_subject: 4

# Recordings per (subject, task); one recording per task from the training subjects is held
# out as the validation split.
takes_per_task: 3

# Tasks to generate (one per object); empty = all eight: book, espresso, lotion, spray, milk,
# cocoa, chips, cappuccino. The test subject runs variants with the novel actions.
tasks: []

# Left-handed subjects: the left hand grabs and manipulates, the right one assists.
left_handed: [3]

# Per-subject hand scale range (bone lengths, rest pose).
scale: [0.85, 1.15]

# Per-subject tempo factor range (multiplies every duration).
tempo: [0.75, 1.35]

# Per-subject Gaussian noise sigma range of hand joints and box corners, mm.
noise_mm: [2.0, 6.0]

# Fraction of hand-joint observations missing (confidence 0, coordinates 0), in bursts of
# dropout_burst frames on average.
dropout: 0.02
dropout_burst: 4.0

# Fraction of frames in which the object pose is missing (empty Objects message), in bursts
# of flicker_burst frames on average.
flicker: 0.01
flicker_burst: 4.0

# Label boundaries move by up to this many frames.
label_jitter: 3

# Similar classes share parameter ranges: 0 = disjoint (spray = fast, deep index presses;
# squeeze = slower, shallower whole-hand closing), 1 = both from the union.
overlap: 0.5

# Range of the background gaps between actions, seconds (takes start and end with
# gap + 0.5 .. gap + 1 s of background).
gap_s: [0.3, 1.2]

# Bimacs only (mirrored left-hand sequences); H2O sequences carry both hands already.
both_hands: false

# Scale of the head-mounted camera's drift (about 8 mm and 2 degrees at 1); 0 = static.
camera_motion: 1.0

# Every subject runs the novel variants and the test-only tasks, not only the test
# subject, so the novel classes occur in train/ and val/ too and a training config's
# data.novel_classes decides what is held out (hold-out studies, e.g. one model per number
# of held-out classes in README, "How many new actions?"). The test split is the same
# either way. false = the paper's protocol.
novel_in_train: false
