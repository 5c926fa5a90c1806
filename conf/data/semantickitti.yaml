# SemanticKITTI as published: data.root=/path/to/dataset (the folder holding sequences/).
# Official MOS splits: train 00-07, 09, 10; val 08; test 11-21 (no labels: use bevmtl-eval on val).
defaults:
  - synthetic
  - _self_

root: ???
synthetic: null
# every scan is scored, the first of a sequence too, as semantic-kitti-api does
unseen_motion_splits: []
splits: null
train_split: train
val_split: val
test_split: val
batch_size: 12
num_workers: 4
pin_memory: true
