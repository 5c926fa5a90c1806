# @package _global_
# Detection and motion segmentation on one shared BEVDetNet backbone (experiment=bevdetnet plus
# the motion task): the motion head takes the backbone's enc1..enc3 as its current-frame
# encoder and keeps its own encoders for the past frames. Loss = 1.0 x detection + 1.0 x motion.
defaults:
  - bevdetnet
  - override /task: [detection, motion]
  - override /loss@tasks.motion.losses: wce_lovasz
  - _self_

task_name: multitask
optimized_metric: val/motion/bev_iou
tasks:
  motion:
    head:
      # the backbone's enc1..enc3 replace the current-frame encoder: same widths, no adapters
      encoder_widths: ${take:${backbone.widths},3}
module:
  task_weights:
    detection: 1.0
    motion: 1.0
