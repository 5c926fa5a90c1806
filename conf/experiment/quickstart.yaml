# @package _global_
# The main job (python3 dev.py run): LiMoSeg on the synthetic default, sized to train on a
# 2-core CPU in about 16 minutes. It differs from the paper's setup (experiment=limoseg) on
# purpose:
# - a 25.6 m x 19.2 m grid in front of the car at the paper's 0.1 m (256 x 192 cells), not
#   48 m x 32 m (480 x 320): 3.1x fewer cells; walkers beyond 25.6 m are not seen. (Until
#   2026-12 this job ran at 0.2 m with twice the layer widths: the same 1.5 GMAC, but a walker's
#   0.1-0.2 m per scan is below one cell there and the model found none on real scans.)
# - the default layer widths (1.49 GMAC at this grid; 4.6 GMAC at 480 x 320) and 4 epochs of
#   the 36 training sequences (864 steps): 4x the cells of the 0.2 m grid cost 2.4x the time per
#   step on a CPU (the 8-channel full-resolution layers). 4 epochs of 36 streets scored a little
#   higher on the synthetic validation than 8 epochs of 16 (the default before 2026-12-17); on
#   real scans the difference was within what the training seed alone moves. 8 epochs of the
#   36 (seed 0, 2026-12-23) scored 0.716 on the synthetic validation (0.688) but 0.320 real
#   moving IoU with 533 false positives per scan (0.431, 303): it fits the synthetic world;
# - no frame filter (min_moving_points=0): in the synthetic quiet stretches all traffic stops
#   at once, and filtering those windows out hides every car standing in a driving lane from
#   training, after which the network calls such cars moving;
# - Lovasz-softmax added to the weighted cross-entropy;
# - two more input channels that compare the scans of a window (bevmtl.data.visibility):
#   free_space, the share of scan t's points in a cell that lie where an earlier scan's laser went
#   through, and vacated, the share of an earlier scan's points that lie where scan t's laser goes
#   through. Seed 0 with both: 0.685 on the synthetic validation (0.705 with free_space alone,
#   0.665 with neither), and on real scans (the composite's labels before 2026-12-22, which
#   counted its background's road user as static) a walker IoU of 0.437 (0.356, 0.348) with
#   284 false positives per scan (393, 396); seed 1: 0.710 (0.725, 0.645), 0.326 (0.280, 0.207)
#   and 473 (619, 852). They cost about 35 ms more preprocessing per window on one core.
defaults:
  - override /data: synthetic
  - override /grid: near    # 25.6 m x 19.2 m at 0.1 m: 256 x 192 cells
  - override /task: [motion]
  - override /loss@tasks.motion.losses: wce_lovasz
  - override /backbone: none
  - _self_

task_name: quickstart
data:
  channels: [max_height, max_intensity, log_density, free_space, vacated]
  min_moving_points: 0
  batch_size: 4
  cache: true
trainer:
  max_epochs: 4
  log_every_n_steps: 10
