# @package _global_
# The shared setup of the paper's Table 2 ablation rows (experiment=ablation_*, each of which
# includes this file and nothing else). What it takes from experiment=quickstart, stated here:
# LiMoSeg alone (no backbone) on the synthetic default on its grid (grid=near: 0.1 m, 256 x 192
# cells, where a walker's step is one or two cells), weighted cross-entropy plus Lovasz-softmax,
# no frame filter, batch 4, cached samples.
# Its own: the default (narrower) layer widths and a fixed budget of 400 optimizer steps with a
# step-wise cosine schedule, so every row gets the same.
#   bevmtl-train -m 'experiment=glob(ablation_*)'
#   bevmtl-report multirun/<date>/<time>            # the table (Markdown and CSV)
defaults:
  - override /data: synthetic
  - override /grid: near
  - override /task: [motion]
  - override /loss@tasks.motion.losses: wce_lovasz
  - override /backbone: none
  - _self_

task_name: ablation
tasks:
  motion:
    head:
      encoder_widths: [8, 16, 32]
      joint_widths: [24, 48, 96, 128]
data:
  min_moving_points: 0
  batch_size: 4
  cache: true
trainer:
  max_epochs: -1
  max_steps: 400
  check_val_every_n_epoch: null
  val_check_interval: 200
  log_every_n_steps: 10
module:
  scheduler_interval: step
scheduler:
  T_max: ${trainer.max_steps}
callbacks:
  bev_images: null
test_after_fit: false
