# kitti_loop for long drives (KITTI 00-sized, thousands of frames with revisits): iSAM2 keeps the newest 200
# keyframes (older ones retire with their landmarks frozen; loop corrections still move them through the
# Sim(3) pose graph), so time and memory stay bounded. Landmark priors of 200 px keep iSAM2 solvable after
# the many corrections of a long revisit (2000 lost batches on the 4,500-frame city tour).
# The 4,500-frame tour (benchmarks/long_run.py, RESULTS.md) is measured with exactly these settings. On short
# drives every frame in iSAM2 is more accurate (600 + 100 revisit: 0.285 m with kitti_loop, 0.758 m with this).
# Three keyframes' batches go into one iSAM2 update, and every third keyframe is queried for classical loops:
# the map worker's work per keyframe falls to about half (600 + 100 revisit: iSAM2 52.5 -> 16.8 s, loop
# module 74.8 -> 38.2 s, ATE 0.791 -> 0.726 m; benchmarks/RESULTS.md, sixteenth round).
# Each keyframe hosts at most 32 landmarks in iSAM2, its best-observed patches (of ~54 it had inserted on
# average): on the tour (AMD EPYC box) iSAM2 update p99 / max 0.65 / 1.98 -> 0.47 / 1.03 s, waits 27 -> 21 %,
# ATE 4.57 -> 3.00 m (without loops 19.36 m either way); the map has half the points (completeness 16.7 ->
# 8.4 %, median point error 0.93 -> 0.99 m; benchmarks/RESULTS.md, eighteenth round).
# A loop corrects the map when the map disagrees with it by more than one keyframe step (about 0.95 m on the
# tour; the default, 3, was set when the loops' own translations were a median 1.8 m off: measured by PnP they
# are 0.04 m, p99 0.6 m): tour ATE 3.62 -> 2.71 m, 13 -> 25 corrections, waits 1.9 -> 3.8 % of the wall time
# (benchmarks/RESULTS.md, twentieth round).
base: kitti_loop
backend:
  active_keyframes: 200
  landmark_prior_px: 200
  update_every: 3
  max_landmarks_per_frame: 32
loop:
  retrieval_every: 3
  correct_min_steps: 1.0
