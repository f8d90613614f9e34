# The learned frontend (DINO-VO, full ViT-S) sized for a small CPU: >= 2 frames/s at 196x616 on 2 cores is
# the target (benchmarks/frontend_speed.py --config cpu). The update operator costs ~5 MFLOP per edge per
# iteration, so the edge count is what this preset controls: fewer, better-spread patches (the paper's point:
# the adaptive selector picks them), shorter patch lifetime and removal window, networks in bfloat16 where the CPU has it.
# Weights: --weights FILE with a ViT-S checkpoint. Without it the default, the shipped tiny network
# (weights/train_cpu_synthetic.pt), is loaded: it was trained at 320x96, which -c cpu_tiny runs.
base: default
frontend:
  kind: dinovo
  learned:
    net: vits14
    dtype: auto            # bfloat16 autocast for the networks and the correlation where the CPU has it
                           # natively (AVX512-BF16 / AMX; float32 elsewhere); bundle adjustment stays float64
  patches_per_frame: 32    # default 100
  selector_cell: 12        # larger cells spread the fewer patches over the image (49x154 map: 65 cells)
  patch_lifetime: 5        # default 13: edges per patch ~ 2 x lifetime
  removal_window: 8        # default 22: patches (and their edges) live this many keyframes
  optimization_window: 5   # default 10
  keyframe_index: 3        # default 4 (must stay inside the shorter window)
  init_iters: 8            # default 12
  update_iters: 1
runtime:
  threads: 0               # the ViT and the update operator are large matrix products: use every core
