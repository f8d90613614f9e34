# Training the DINO-VO frontend (paper: 240k iterations, batch 1, AdamW 8e-5 linear decay; loss 10/0.1/10).
base: default
frontend:
  kind: dinovo
  selector: grid
train:
  steps: 240000
  lr: 8.0e-5
  weight_decay: 1.0e-6
  grad_clip: 10.0
  clip_length: 15
  update_steps: 18
  pose_weight: 10.0
  flow_weight: 0.1
  prior_weight_weight: 10.0
  freeze_prior_head_steps: 5000
  structure_only_steps: 1000
