# The paper's Ours* on KITTI: proximity and classical (ORB retrieval) loop closure, Sim(3) correction.
base: kitti
loop:
  proximity: true
  classical: true
  proximity_every: 15
  proximity_flow_thresh: 32.0
  min_separation: 30
  retrieval_score: 0.04
  retrieval_separation: 50
  temporal_consistency: 3
  min_inliers: 30
  ransac_iters: 400
  ransac_thresh: 0.1
