# @package _global_
# The main job (python3 dev.py run): LiMoSeg on the synthetic default, sized to train on a
# 2-core CPU in a few minutes. Smaller than the paper's setup in two ways, both on purpose:
# a 25.6 m x 16 m grid (256 x 160 cells at 0.1 m, in front of the car) and narrower layers.
defaults:
  - override /data: synthetic
  - override /task: [motion]
  - override /backbone: none
  - _self_

task_name: quickstart
data:
  grid:
    x_range: [0.0, 25.6]
    y_range: [-8.0, 8.0]
  batch_size: 4
  cache: true
trainer:
  max_epochs: 12
  log_every_n_steps: 10
