# @package _global_
# The main job (python3 dev.py run): LiMoSeg on the synthetic default, sized to train on a
# 2-core CPU in about eight minutes. It differs from the paper's setup (experiment=limoseg) on
# purpose:
# - a 25.6 m x 19.2 m grid in front of the car at 0.2 m (128 x 96 cells), not 48 m x 32 m at
#   0.1 m (480 x 320): 12x fewer cells;
# - twice the default layer widths (1.5 GMAC at this grid; the default head is 4.6 GMAC at
#   480 x 320): with the default widths validation IoU stops at 0.74, with these it reaches 0.80;
# - no frame filter (min_moving_points=0): in the synthetic quiet stretches all traffic stops
#   at once, and filtering those windows out hides every car standing in a driving lane from
#   training, after which the network calls such cars moving;
# - Lovasz-softmax added to the weighted cross-entropy.
defaults:
  - override /data: synthetic
  - override /grid: small   # 25.6 m x 19.2 m at 0.2 m: 128 x 96 cells
  - override /task: [motion]
  - override /loss@tasks.motion.losses: wce_lovasz
  - override /backbone: none
  - _self_

task_name: quickstart
tasks:
  motion:
    head:
      encoder_widths: [16, 32, 64]
      joint_widths: [48, 96, 128, 192]
data:
  min_moving_points: 0
  batch_size: 4
  cache: true
trainer:
  max_epochs: 15
  log_every_n_steps: 10
