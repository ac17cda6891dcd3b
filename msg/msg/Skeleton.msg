# The tracked body or hand joints of one frame (topic /owas/skeleton).

# Acquisition time of the frame and the frame the positions are expressed in.
std_msgs/Header header
# Joint names in layout order; may be empty when the publisher uses layout order.
string[] joint_names
# Joint positions in metres, one per joint, in layout order.
geometry_msgs/Point[] positions
# Per-joint confidence in [0, 1]; 0 marks a joint that was not found.
float32[] confidence
