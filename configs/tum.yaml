# TUM RGB-D fr1: fx fy cx cy = 517.3 516.5 318.6 255.3, distortion 0.2624 -0.9531 -0.0054 0.0026 1.1633 (chosen by the reader).
base: default
data:
  reader: auto
  tum_camera: auto
loop:
  proximity_flow_thresh: 64.0
