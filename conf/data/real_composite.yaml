# The real-scan composite validation set (bevmtl.data.real_composite): real KITTI seq-00 scans
# with real SemanticKITTI persons pasted walking and cars parked. Evaluation only; build it first:
#   bevmtl-composite build data/real_composite
#   bevmtl-eval ckpt_path=X.ckpt data=real_composite split=val
# Splits come from ROOT/composite.json: val = test = every sequence, movers (with persons),
# static (the same scans without persons). The grid, channels, T and label rule are the
# checkpoint's (bevmtl-eval); only the location and the split are chosen here.
defaults:
  - synthetic
  - _self_

_target_: bevmtl.data.real_composite.composite_datamodule
root: ${paths.data_dir}/real_composite
synthetic: null
splits: null
train_split: val
val_split: val
test_split: val
min_moving_points: 0
# every scan is scored: the composite labels its movers 0 (ignored) in its warm-up scans itself
unseen_motion_splits: []
