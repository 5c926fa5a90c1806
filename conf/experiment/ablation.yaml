# @package _global_
# The shared setup of the paper's Table 2 ablation rows (experiment=ablation_*): quickstart's
# grid and data (the synthetic default at 0.2 m, 128 x 96 cells), the default layer widths and a
# fixed budget of optimizer steps with a step-wise cosine schedule, so every row gets the same.
#   bevmtl-train -m 'experiment=glob(ablation_*)'
#   bevmtl-report multirun/<date>/<time>            # the table (Markdown and CSV)
defaults:
  - quickstart
  - _self_

task_name: ablation
tasks:
  motion:
    head:
      encoder_widths: [8, 16, 32]
      joint_widths: [24, 48, 96, 128]
trainer:
  max_epochs: -1
  max_steps: 400
  check_val_every_n_epoch: null
  val_check_interval: 200
module:
  scheduler_interval: step
scheduler:
  T_max: ${trainer.max_steps}
callbacks:
  bev_images: null
test_after_fit: false
