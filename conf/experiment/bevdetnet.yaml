# @package _global_
# BEVDetNet keypoint detection alone on the synthetic default (cars, pedestrians, cyclists from
# its boxes files), sized for a CPU like experiment=quickstart: a 25.6 m x 19.2 m grid at 0.2 m
# (128 x 96 cells) and half of the backbone's default widths. The paper's grid:
#   bevmtl-train experiment=bevdetnet grid=paper backbone.widths=[32,64,128,128,256]
# Add motion segmentation to this training with one override (data with motion labels):
#   bevmtl-train experiment=bevdetnet 'task=[detection,motion]'
defaults:
  - override /data: synthetic
  - override /grid: small   # 25.6 m x 19.2 m at 0.2 m: 128 x 96 cells
  - override /backbone: bevdetnet
  - override /task: [detection]
  - _self_

task_name: bevdetnet
optimized_metric: val/detection/ap_car_2.0m
backbone:
  widths: [16, 32, 64, 64, 128]
  stem_channels: 16
data:
  min_moving_points: 0   # the motion frame filter has no business in a detection training
  batch_size: 4
  cache: true
trainer:
  max_epochs: 15
  log_every_n_steps: 10
