# Azure Kinect Body Tracking SDK joints (k4abt_joint_id_t), as the Azure Kinect ROS driver
# publishes them: one visualization_msgs/MarkerArray per capture on /body_tracking_data, one
# marker per joint with id = body id × 100 + joint index, positions in metres in the depth
# camera frame.
#
# `joints` is the SDK's index order; `layouts` maps each owas layout joint to a tracker joint
# (or a list, averaged). See openpose_body25.yaml for the format.
name: azure_kinect
joints: [PELVIS, SPINE_NAVEL, SPINE_CHEST, NECK, CLAVICLE_LEFT, SHOULDER_LEFT, ELBOW_LEFT,
         WRIST_LEFT, HAND_LEFT, HANDTIP_LEFT, THUMB_LEFT, CLAVICLE_RIGHT, SHOULDER_RIGHT,
         ELBOW_RIGHT, WRIST_RIGHT, HAND_RIGHT, HANDTIP_RIGHT, THUMB_RIGHT, HIP_LEFT, KNEE_LEFT,
         ANKLE_LEFT, FOOT_LEFT, HIP_RIGHT, KNEE_RIGHT, ANKLE_RIGHT, FOOT_RIGHT, HEAD, NOSE,
         EYE_LEFT, EAR_LEFT, EYE_RIGHT, EAR_RIGHT]
layouts:
  bimacs:
    Nose: NOSE
    Neck: NECK
    RShoulder: SHOULDER_RIGHT
    RElbow: ELBOW_RIGHT
    RWrist: WRIST_RIGHT
    # BODY_25's MidHip is the midpoint of the hips; the SDK's pelvis sits slightly higher.
    MidHip: [HIP_LEFT, HIP_RIGHT]
    RHip: HIP_RIGHT
    LHip: HIP_LEFT
    REye: EYE_RIGHT
    LEye: EYE_LEFT
    REar: EAR_RIGHT
    LEar: EAR_LEFT
