# @package _global_
# The measured effect of cut-and-paste motion (LiMoSeg §3.2) on data with few moving objects:
#   bevmtl-train -m experiment=cutpaste_effect augment=none,cutpaste
# Both runs get the same budget of optimizer steps (not epochs: the frame filter keeps more
# windows with cut-and-paste, so its epochs are longer) and the paper's frame filter (>= 20
# moving points, applied after augmentation). Grid and losses as experiment=quickstart, the
# default (narrower) layer widths.
defaults:
  - quickstart
  - override /data: synthetic_sparse
  - _self_

task_name: cutpaste_effect
tasks:
  motion:
    head:
      encoder_widths: [8, 16, 32]
      joint_widths: [24, 48, 96, 128]
data:
  min_moving_points: 20
  cache: true          # used where nothing is augmented (validation; training without augment)
trainer:
  max_epochs: -1
  max_steps: 600
  check_val_every_n_epoch: null
  val_check_interval: 200
module:
  scheduler_interval: step
scheduler:
  T_max: ${trainer.max_steps}
callbacks:
  bev_images: null
test_after_fit: false
