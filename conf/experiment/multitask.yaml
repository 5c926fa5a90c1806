# @package _global_
# Detection and motion segmentation on one shared BEVDetNet backbone (experiment=bevdetnet's
# setup plus the motion task, stated here, not included): the synthetic default on the small
# grid (0.2 m, 128 x 96 cells), half of the backbone's default widths, batch 4, cached samples,
# 15 epochs. The motion head takes the backbone's enc1..enc3 as its current-frame encoder and
# keeps its own encoders for the past frames; its losses are weighted cross-entropy plus
# Lovasz-softmax. Loss = 1.0 x detection + 1.0 x motion.
#   bevmtl-train experiment=multitask data=mixed data.sources.kitti_object.root=/data/kitti
defaults:
  - override /data: synthetic
  - override /grid: small
  - override /backbone: bevdetnet
  - override /task: [detection, motion]
  - override /loss@tasks.motion.losses: wce_lovasz
  - _self_

task_name: multitask
optimized_metric: val/motion/bev_iou
backbone:
  widths: [16, 32, 64, 64, 128]
  stem_channels: 16
tasks:
  motion:
    head:
      # null: the past frames' encoders take the widths of the backbone's enc1..enc3, which
      # replace the current-frame encoder (no adapters)
      encoder_widths: null
data:
  # as experiment=bevdetnet: no frame filter (the detection samples need no moving points)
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
# bevmtl-bench multitask: the motion task alone (without the backbone) needs its own
# current-frame encoder widths (here the backbone's enc1..enc3 widths above)
bench:
  alone:
    tasks:
      motion:
        head:
          encoder_widths: [16, 32, 64]
