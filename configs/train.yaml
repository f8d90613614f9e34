# Training the DINO-VO frontend as the paper does: ViT-S/14 of Depth Anything v2 (frozen), 15-frame clips,
# 18 update steps, 240k iterations, batch 1, AdamW 8e-5 linear decay, loss 10 / 0.1 / 10, prior-weight head
# frozen for the first 5000 iterations, the first 1000 structure-only (ground-truth poses).
# Give the official weights and TartanAir sequences:
#   dinovo train -c train --set train.init_weights=depth_anything_v2_vits.pth \
#                --set 'train.data=[/data/tartanair/abandonedfactory/Easy/P000, ...]'
base: default
frontend:
  kind: dinovo
  selector: grid
train:
  backbone: vits14
  steps: 240000
  lr: 8.0e-5
  weight_decay: 1.0e-6
  grad_clip: 10.0
  clip_length: 15
  update_steps: 18
  patches_per_frame: 96
  edge_radius: 15   # every pair of frames in the clip, as DPVO's training graph
  init_frames: 8
  pose_weight: 10.0
  flow_weight: 0.1
  prior_weight_weight: 10.0
  freeze_prior_head_steps: 5000
  structure_only_steps: 1000
  checkpoint_every: 1000
