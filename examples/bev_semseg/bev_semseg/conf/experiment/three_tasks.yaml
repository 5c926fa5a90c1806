# @package _global_
# Detection, motion segmentation and BEV semantic segmentation on one shared BEVDetNet backbone:
# experiment=multitask's setup (stated here, not included: keep the two in step) plus the
# bev_semseg task on the backbone's stride-1 features. The synthetic default on the small grid
# (0.2 m, 128 x 96 cells), half of the backbone's default widths, batch 4, cached samples,
# 15 epochs; the motion head takes the backbone's enc1..enc3 as its current-frame encoder.
# Loss = 1.0 x detection + 1.0 x motion + 1.0 x bev_semseg.
#   bevmtl-train experiment=three_tasks
#   bevmtl-train experiment=three_tasks data=semantickitti data.root=/data/semantickitti
defaults:
  - override /data: synthetic
  - override /grid: small
  - override /backbone: bevdetnet
  - override /task: [detection, motion, bev_semseg]
  - override /loss@tasks.motion.losses: wce_lovasz
  - _self_

task_name: three_tasks
optimized_metric: val/motion/bev_iou
backbone:
  widths: [16, 32, 64, 64, 128]
  stem_channels: 16
tasks:
  motion:
    head:
      # null: the past frames' encoders take the widths of the backbone's enc1..enc3
      encoder_widths: null
data:
  # no frame filter (the detection and semantic samples need no moving points)
  min_moving_points: 0
  batch_size: 4
  cache: true
trainer:
  max_epochs: 15
  log_every_n_steps: 10
module:
  task_weights:
    detection: 1.0
    motion: 1.0
    bev_semseg: 1.0
