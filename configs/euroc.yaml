# EuRoC MAV: cam0 from sensor.yaml, undistorted; ground truth in the left-camera frame.
base: default
data:
  reader: auto
loop:
  proximity_flow_thresh: 64.0
