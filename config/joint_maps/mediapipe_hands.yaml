# MediaPipe Hands landmarks (HandLandmark, 21 per hand), both hands, to the H2O layout's
# 42 hand joints. MediaPipe labels each hand by its handedness ("Left" / "Right"); a
# publisher names a landmark `<handedness>_<HandLandmark name>`, and a MarkerArray publisher
# numbers them in the order of `joints` (left hand 0–20, right hand 21–41), a hand's markers
# carrying the person's id × marker_id_stride. MediaPipe's landmarks match H2O's hand joints
# one to one (wrist, then four joints per finger from the base to the tip). MediaPipe
# assumes a mirrored (selfie) image when it labels handedness: with an unmirrored camera,
# publish the labels swapped or the hands come out exchanged.
#
# See openpose_body25.yaml for the format.
name: mediapipe_hands
joints:
  - Left_WRIST
  - Left_THUMB_CMC
  - Left_THUMB_MCP
  - Left_THUMB_IP
  - Left_THUMB_TIP
  - Left_INDEX_FINGER_MCP
  - Left_INDEX_FINGER_PIP
  - Left_INDEX_FINGER_DIP
  - Left_INDEX_FINGER_TIP
  - Left_MIDDLE_FINGER_MCP
  - Left_MIDDLE_FINGER_PIP
  - Left_MIDDLE_FINGER_DIP
  - Left_MIDDLE_FINGER_TIP
  - Left_RING_FINGER_MCP
  - Left_RING_FINGER_PIP
  - Left_RING_FINGER_DIP
  - Left_RING_FINGER_TIP
  - Left_PINKY_MCP
  - Left_PINKY_PIP
  - Left_PINKY_DIP
  - Left_PINKY_TIP
  - Right_WRIST
  - Right_THUMB_CMC
  - Right_THUMB_MCP
  - Right_THUMB_IP
  - Right_THUMB_TIP
  - Right_INDEX_FINGER_MCP
  - Right_INDEX_FINGER_PIP
  - Right_INDEX_FINGER_DIP
  - Right_INDEX_FINGER_TIP
  - Right_MIDDLE_FINGER_MCP
  - Right_MIDDLE_FINGER_PIP
  - Right_MIDDLE_FINGER_DIP
  - Right_MIDDLE_FINGER_TIP
  - Right_RING_FINGER_MCP
  - Right_RING_FINGER_PIP
  - Right_RING_FINGER_DIP
  - Right_RING_FINGER_TIP
  - Right_PINKY_MCP
  - Right_PINKY_PIP
  - Right_PINKY_DIP
  - Right_PINKY_TIP
layouts:
  h2o:
    LWrist: Left_WRIST
    LThumb1: Left_THUMB_CMC
    LThumb2: Left_THUMB_MCP
    LThumb3: Left_THUMB_IP
    LThumb4: Left_THUMB_TIP
    LIndex1: Left_INDEX_FINGER_MCP
    LIndex2: Left_INDEX_FINGER_PIP
    LIndex3: Left_INDEX_FINGER_DIP
    LIndex4: Left_INDEX_FINGER_TIP
    LMiddle1: Left_MIDDLE_FINGER_MCP
    LMiddle2: Left_MIDDLE_FINGER_PIP
    LMiddle3: Left_MIDDLE_FINGER_DIP
    LMiddle4: Left_MIDDLE_FINGER_TIP
    LRing1: Left_RING_FINGER_MCP
    LRing2: Left_RING_FINGER_PIP
    LRing3: Left_RING_FINGER_DIP
    LRing4: Left_RING_FINGER_TIP
    LLittle1: Left_PINKY_MCP
    LLittle2: Left_PINKY_PIP
    LLittle3: Left_PINKY_DIP
    LLittle4: Left_PINKY_TIP
    RWrist: Right_WRIST
    RThumb1: Right_THUMB_CMC
    RThumb2: Right_THUMB_MCP
    RThumb3: Right_THUMB_IP
    RThumb4: Right_THUMB_TIP
    RIndex1: Right_INDEX_FINGER_MCP
    RIndex2: Right_INDEX_FINGER_PIP
    RIndex3: Right_INDEX_FINGER_DIP
    RIndex4: Right_INDEX_FINGER_TIP
    RMiddle1: Right_MIDDLE_FINGER_MCP
    RMiddle2: Right_MIDDLE_FINGER_PIP
    RMiddle3: Right_MIDDLE_FINGER_DIP
    RMiddle4: Right_MIDDLE_FINGER_TIP
    RRing1: Right_RING_FINGER_MCP
    RRing2: Right_RING_FINGER_PIP
    RRing3: Right_RING_FINGER_DIP
    RRing4: Right_RING_FINGER_TIP
    RLittle1: Right_PINKY_MCP
    RLittle2: Right_PINKY_PIP
    RLittle3: Right_PINKY_DIP
    RLittle4: Right_PINKY_TIP
