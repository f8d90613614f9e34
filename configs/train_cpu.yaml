# The reduced network trained on this project's synthetic worlds on a CPU (what the shipped checkpoint uses):
# a tiny ViT + DPT (NetConfig backbone "tiny"), 32 matching and 128 context channels (the correlation and the
# update operator cost ~3x less than at 128/384: benchmarks/learning_ladder.py speed), short clips, few
# patches and update steps.
base: train
runtime:
  threads: 0
train:
  backbone: tiny
  freeze_backbone: false   # no pretrained weights exist for the tiny ViT: it learns with the heads
  init_weights: null
  match_dim: 32
  context_dim: 128
  # twelve drives: with three (driving_loop 11, 13, aliasing 12) the flow error on unseen drives stayed at 2x the
  # training drives' (3.82 against 1.77 px, RESULTS.md eleventh round); the city drives add intersections.
  # Seeds 201-203 (learning_ladder.py's unseen drives) are never trained on.
  synthetic: ["driving_loop:300:11", "aliasing:300:12", "driving_loop:300:13", "driving_loop:300:14",
              "driving_loop:300:15", "driving_loop:300:16", "driving_loop:300:17", "driving_loop:300:18",
              "driving_loop:300:19", "driving_loop:300:20", "city:300:21", "city:300:22"]
  synthetic_size: [320, 96]
  steps: 2500
  # auto: bfloat16 autocast where the CPU has it natively (an Intel Xeon with AVX512-BF16: 1.38x the steps per
  # hour of float32; at matched steps its training flow error was 3-10 % higher, its unseen-drive flow error
  # lower: 3.98 px at step 835 against 4.73 / 4.60 px at 800 / 900; RESULTS.md, fourteenth round), float32
  # elsewhere (an AMD EPYC with AVX2 only emulates bfloat16: 20 s a step against 2.4 s in float32)
  dtype: auto
  lr: 5.0e-4
  pose_weight: 0.0         # flow loss only: at 10 (the paper's) the pose loss stalled the flow error at ~2 px
                           # (benchmarks/RESULTS.md, eleventh round); the flow loss sees the estimated poses
  depth_weight: 1.0        # the tiny ViT has no Depth Anything head: without depth supervision it predicts none
  # the tiny ViT's matching features did not match (the true match was the best correlation of a 13x13 window
  # for 1.5 % of points, chance 5.3 %, the raw image's 3x3 patches 57 %: learning_ladder.py features, RESULTS.md
  # fifteenth round): a matching loss on the correlation, and a convolutional image stem added to the matching
  # and context maps (not in the paper, whose DINOv2 features come pretrained)
  match_weight: 1.0
  image_skip: 32
  clip_length: 7
  update_steps: 10
  init_iterations: 5       # the first 4 frames converge for 5 iterations, then 3 join, then 2 more
  patches_per_frame: 32
  edge_radius: 3
  init_frames: 4
  freeze_prior_head_steps: 300
  structure_only_steps: 100
  checkpoint_every: 100
  log_every: 10
