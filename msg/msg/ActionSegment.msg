# A closed segment of frames with one decision (topic /owas/segments).

# Time of publication and the frame id of the input.
std_msgs/Header header
# Stamp of the first frame of the segment.
builtin_interfaces/Time start
# Stamp of the last frame of the segment.
builtin_interfaces/Time end
# Known class id, or the pseudo-class id (>= number of known classes) for novel segments.
int32 label_id
# Human-readable name of label_id.
string label_name
# True when the segment was judged novel.
bool novel
# Pseudo-class id for novel segments, -1 otherwise.
int32 pseudo_class
# Number of frames in the segment.
uint32 num_frames
# Mean novelty score over the segment's frames.
float32 mean_novelty_score
