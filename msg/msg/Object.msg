# One detected object.

# Class label as named in the layout (e.g. knife, milk).
string label
# Tracker instance id, stable while the object stays in view.
int32 instance_id
# Box centre in metres.
geometry_msgs/Point center
# Either empty or the 8 box corners, corner k at bits ((k>>2)&1, (k>>1)&1, k&1).
geometry_msgs/Point[] corners
# Detection confidence in [0, 1].
float32 confidence
