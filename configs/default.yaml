# The embedded default: the weight-free classical frontend, iSAM2 backend, no loop closure.
# Every key not named here takes the value documented in dinovo_slam/config.py (REFERENCE.md's DPVO/DINO-VO values).
frontend:
  kind: classical
  patches_per_frame: 100   # DINO-VO default (DPVO uses 96)
  optimization_window: 10
  patch_lifetime: 13
  removal_window: 22
  keyframe_index: 4
  motion_damping: 0.5
  # per-kind keys live in frontend.classical / frontend.learned (dinovo_slam/config.py); a preset of
  # one kind sets only its own section, so that `--set frontend.kind=...` can switch it
backend:
  enabled: true
  relinearize_threshold: 0.1
  relinearize_skip: 10
loop:
  proximity: false
  classical: false
runtime:
  device: auto
  seed: 0
  # One thread: the classical frontend's per-frame work is many small torch/OpenCV calls, which run
  # several times faster single-threaded on a 2-core machine than with threads fighting for the cores.
  threads: 1
