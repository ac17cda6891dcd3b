# Synthetic open-world benchmark, Bimacs layout (26 nodes: 12 body joints + 14 object
# centres; mm; camera frame x right, y up, z = -depth; 15 fps).
#   owas synth --layout bimacs --config config/synth_bimacs.yaml --out DIR
# Every key is optional: a missing key takes the value shown here (the built-in default).
# Lengths are in millimetres, times in seconds. Any key can be overridden on the command
# line: --set noise_mm=[2,4] --set tasks=[cooking]

layout: bimacs

# Master seed. The whole data set is a pure function of this file: every recording draws
# from its own stream keyed by (seed, subject, task, take).
seed: 7

# Subjects 1..=subjects. Each has a body scale, tempo, handedness, noise level, elbow swivel
# and a personal style (stroke frequencies and amplitudes of every action).
subjects: 6

# The test split is every recording of this subject; it is the only subject whose takes
# contain the novel classes (screw, drink, wipe).
test_subject: 1

# Recordings per (subject, task). Each recording gives two sequences (see both_hands).
# From the training subjects, one recording per task is held out as the validation split.
takes_per_task: 3

# Tasks to generate; empty = all nine: cooking, cooking_with_bowls, pouring, wiping,
# cereals, hard_drive, free_hard_drive, hammering, sawing. wiping and hard_drive exist only
# for the test subject; pouring (drink) and free_hard_drive (screw) get novel steps there.
tasks: []

# Left-handed subjects: their dominant (tool) hand is the left one, so their tool actions
# show up in the mirrored left-hand sequences. The real data set has one of six.
left_handed: [4]

# Per-subject body scale factor range (limb and torso lengths, reach distances).
scale: [0.85, 1.15]

# Per-subject tempo factor range; every primitive's duration is multiplied by it.
tempo: [0.75, 1.35]

# Per-subject Gaussian sensor noise sigma range, mm (objects get 0.7 of it).
noise_mm: [5.0, 15.0]

# Fraction of joint observations missing (confidence 0, coordinates 0), in bursts ...
dropout: 0.03
# ... of this mean length in frames.
dropout_burst: 4.0

# Fraction of object observations missing (the object is absent from the message), in
# bursts of flicker_burst frames on average.
flicker: 0.02
flicker_burst: 4.0

# Label boundaries move by up to this many frames (real annotations are not crisp).
label_jitter: 2

# Similar known classes share parameter ranges: 0 = disjoint (cut strokes short, fast and
# vertical; saw strokes long, slow and along depth; stir wide circles), 1 = both draw from
# the union of the two ranges, and stroke directions mix halfway. Novel classes (screw,
# drink, wipe) always keep their own ranges.
overlap: 0.5

# Range of the idle gaps between primitives, seconds (takes start and end with
# gap + 1 .. gap + 2 s of idle).
gap_s: [0.3, 1.5]

# Emit the left-hand sequence of every recording too: the scene mirrored (x negated), the
# left arm in the right-arm slots and left/right joint pairs swapped, as in the authors'
# processed data. false = right-hand sequences only.
both_hands: true

# H2O only (head-mounted camera motion); ignored for Bimacs.
camera_motion: 0.0

# Every subject runs the novel variants and the test-only tasks, not only the test
# subject, so the novel classes occur in train/ and val/ too and a training config's
# data.novel_classes decides what is held out (hold-out studies, e.g. one model per number
# of held-out classes in README, "How many new actions?"). The test split is the same
# either way. false = the paper's protocol.
novel_in_train: false
