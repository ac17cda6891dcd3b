# All objects seen in one frame (topic /owas/objects).

# Acquisition time of the frame and the frame the objects are expressed in.
std_msgs/Header header
# The detected objects, in no particular order.
Object[] objects
