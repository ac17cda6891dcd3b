# OpenPose BODY_25 keypoints (3D, e.g. lifted or triangulated), to owas layout joints.
#
# `joints` lists the tracker's names in its own index order: a MarkerArray source reads the
# joint of marker id N as joints[N % marker_id_stride]; TF sources match these names in the
# child frame names. `layouts` maps, per owas layout, each layout joint to one tracker joint,
# or to a list of tracker joints whose mean position stands for it (present only when all
# are). A layout joint left out is reported missing (confidence 0) in every frame.
name: openpose_body25
joints: [Nose, Neck, RShoulder, RElbow, RWrist, LShoulder, LElbow, LWrist, MidHip, RHip, RKnee,
         RAnkle, LHip, LKnee, LAnkle, REye, LEye, REar, LEar, LBigToe, LSmallToe, LHeel,
         RBigToe, RSmallToe, RHeel]
layouts:
  # Bimacs' skeleton is the upper body of BODY_25 under the same names.
  bimacs:
    Nose: Nose
    Neck: Neck
    RShoulder: RShoulder
    RElbow: RElbow
    RWrist: RWrist
    MidHip: MidHip
    RHip: RHip
    LHip: LHip
    REye: REye
    LEye: LEye
    REar: REar
    LEar: LEar
