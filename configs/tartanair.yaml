# TartanAir: fx fy cx cy = 320 320 320 240; ground truth NED permuted to the camera convention.
base: default
data:
  reader: auto
loop:
  proximity_flow_thresh: 18.0
