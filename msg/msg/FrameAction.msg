# The decision for one frame.

# Stamp of the input frame this decision is for.
builtin_interfaces/Time stamp
# Known class id; for a novel frame, number of known classes + pseudo_class, or -1 while
# the frame belongs to no pseudo-class yet (cluster.m: auto).
int32 label_id
# Human-readable name of label_id ("novel-<pseudo_class>", or "novel" without one).
string label_name
# True when the frame was judged to show an action outside the known classes.
bool novel
# Higher means more likely novel, under the model's novelty score (`owas info` names it:
# max_softmax, max_logit, energy, mahalanobis or knn).
float32 novelty_score
# Max softmax probability over the known classes.
float32 known_confidence
# Pseudo-class id (0, 1, ...) for a novel frame in a pseudo-class, -1 otherwise.
int32 pseudo_class
