# KITTI odometry 00-10: left camera, intrinsics from calib.txt, timestamps from times.txt. No loop closure (paper's "Ours").
base: default
data:
  reader: auto
  camera: auto
loop:
  proximity: false
  classical: false
  proximity_flow_thresh: 32.0
