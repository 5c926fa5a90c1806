# @package _global_
# The paper's setup on SemanticKITTI: 480x320 at 0.1 m (x 0..48, y -16..16), T = 3, batch 12,
# 30 epochs, frames with >= 20 moving points for training, sequence 08 for validation.
#   bevmtl-train experiment=limoseg data.root=/path/to/dataset
defaults:
  - override /data: semantickitti
  - override /task: [motion]
  - override /backbone: none
  - _self_

task_name: limoseg
data:
  num_frames: 3
  batch_size: 12
  min_moving_points: 20
trainer:
  max_epochs: 30
