# Per-frame decisions for the frames decided since the last message (topic /owas/actions).

# Time of publication and the frame id of the input.
std_msgs/Header header
# One decision per frame, in stamp order.
FrameAction[] frames
