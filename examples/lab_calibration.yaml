# The calibration of examples/lab_rig.py's camera (robot_worker/calibration.py says what each
# field means). A lab writes its own from its camera's intrinsics and its hand-eye calibration,
# in FoldLoop's world frame: metres, z up, the table at z = 0, the robots at -y.
camera:
  width: 640
  height: 480
  intrinsics:
    - [525.0, 0.0, 320.0]
    - [0.0, 525.0, 240.0]
    - [0.0, 0.0, 1.0]
  extrinsics:  # camera-to-world: 1.8 m above the table's centre, looking straight down
    - [1.0, 0.0, 0.0, 0.0]
    - [0.0, -1.0, 0.0, 0.0]
    - [0.0, 0.0, -1.0, 1.8]
    - [0.0, 0.0, 0.0, 1.0]
table:  # normal . x = offset in the world frame, as measured (here: exactly z = 0)
  normal: [0.0, 0.0, 1.0]
  offset: 0.0
workspace:  # the box the garment and every grasp must stay in
  min: [-0.9, -0.8, -0.02]
  max: [0.9, 0.8, 0.6]
