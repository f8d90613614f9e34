# The small learned frontend that `dinovo train -c train_cpu` trains on this project's synthetic worlds (a tiny
# ViT + DPT, 32 matching / 128 context channels), run the way it was trained: 320x96 synthetic drives, 32
# patches a frame, float32. Its weights: the shipped weights/train_cpu_synthetic.pt (the default),
# or --weights FILE for another network of that architecture.
# Thresholds in 1/4-resolution pixels are halved against the defaults (DPVO's, for ~640-px-wide images): the
# same camera motion moves these 320-px-wide images half as many pixels.
base: cpu                # its short windows: training's edges span at most 3 clip members (edge_radius)
frontend:
  kind: dinovo
  patches_per_frame: 32
  selector_cell: 8
  # three update iterations a frame (cpu: one): with the fifteenth round's network, unseen seed 201 scored
  # 13.9 / 8.0 / 6.4 / 7.0 % of the path at 1 / 2 / 3 / 4 (benchmarks/RESULTS.md)
  update_iters: 3
  learned:
    net: tiny
    dtype: float32
    keyframe_thresh: 7.5   # default 15
    # DPVO's motion probe (median |delta| of one update with no motion) keeps a keyframe before initialisation
    # only above this; with this network it reads ~0.6-1.2 px whatever the frame gap (it does not measure
    # motion yet), so it is off: every frame counts (the drives move from their first frame)
    init_min_flow: 0.0     # default 2
runtime:
  threads: 1               # a small network: one thread, the other core for the map worker
