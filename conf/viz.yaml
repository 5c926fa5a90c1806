# bevmtl-viz: pictures of windows (paper Fig. 1 and Fig. 3), optionally with a checkpoint's
# predictions and an animation of a sequence. Data is composed as for training.
#   bevmtl-viz ckpt_path=outputs/main/checkpoints/last.ckpt split=val windows=[0,10]
#   bevmtl-viz split=val animate=true sequence="16"
defaults:
  - paths: default
  - data: synthetic
  - grid: paper          # data.grid (conf/grid: paper 480 x 320, near 256 x 192, small 128 x 96)
  - augment: none
  - hydra: default
  - _self_

task_name: viz
ckpt_path: null       # without it: inputs, labels and residuals only
# extra _target_ names the checkpoint's stored model config may build, beyond bevmtl's own
# layers and installed plugins' declared ones (bevmtl.checkpoint): only for files you trust
trusted_targets: []
split: val
windows: [0]          # window indices within the split
animate: false        # also write an animated GIF of a whole sequence of the split
sequence: null        # which sequence to animate (default: that of the first window)
max_animation_frames: 100
# augmented=true: also write augment_<seq>_<frame>.png, each window before and after the
# augmentation chosen with augment=... (e.g. augment=cutpaste), drawn with seed (seed, window)
augmented: false
seed: 0
residual: mul         # residual of Fig. 3: mul or sub (the residual layer's modes)
out_dir: ${paths.output_dir}
