# The decision for one frame.

# Stamp of the input frame this decision is for.
builtin_interfaces/Time stamp
# Known class id, or the pseudo-class id (>= number of known classes) for novel frames.
int32 label_id
# Human-readable name of label_id.
string label_name
# True when the frame was judged to show an action outside the known classes.
bool novel
# Higher means more likely novel (1 - max softmax probability by default).
float32 novelty_score
# Max softmax probability over the known classes.
float32 known_confidence
# Pseudo-class id for novel frames, -1 otherwise.
int32 pseudo_class
