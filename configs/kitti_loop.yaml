# The paper's Ours* on KITTI: proximity and classical (ORB retrieval) loop closure, Sim(3) correction.
# Either detector can be switched off alone: --set loop.proximity=false | --set loop.classical=false.
# DPV-SLAM's values (../shared/REFERENCE.md); the plausibility bounds (max_drift_*) reject loops whose
# implied correction exceeds what the path between the two frames can have drifted.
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
  vocabulary: null  # the shipped loop/data/orb_vocab_1000.npz
  max_drift_fraction: 0.1
  max_drift_deg: 10.0
backend:
  # two Gauss-Newton iterations over the whole graph at the end: batches inserted at guesses from before a
  # pending loop correction converge (600 + 70 revisit: ATE 0.461 -> 0.203 m; demo loop unchanged, +8 s)
  final_refine: 2
