# bevmtl-eval: score a checkpoint on a split, write official .label predictions and a metrics
# table. The data config is composed as for training (data=..., data.root=...); the grid,
# channels, T and label rule are taken from the checkpoint.
defaults:
  - paths: default
  - data: synthetic
  - grid: paper          # data.grid (conf/grid: paper 480 x 320, near 256 x 192, small 128 x 96)
  - trainer: cpu
  - hydra: default
  - _self_

task_name: eval
deterministic: false   # read by the trainer config
# a checkpoint, or a list of them: one ensemble averaging their outputs ('ckpt_path=[a,b,c]')
ckpt_path: ???
# extra _target_ names the checkpoint's stored model config may build, beyond bevmtl's own
# layers and installed plugins' declared ones (bevmtl.checkpoint): only for files you trust
trusted_targets: []
split: val            # a split of data.splits
# operating point: task -> decode option -> value, changed from the checkpoint's; each task
# lists its own (Task.decode_options, see conf/task/), e.g. +decode.<task>.threshold=0.8
decode: {}
# operating-point sweep: task -> decode option -> values, each scored in the same pass as the
# evaluation (sweep.md, sweep.json), e.g. '+sweep.<task>.threshold=[0.5,0.7,0.9]'
sweep: {}
# test-time augmentation: none; mirror (each window and its mirror image across the grid's
# centre line, y -> -y, averaged by every task's rule; twice the network's time; needs a grid
# symmetric about y = 0); shift (each window and the window moved by one cell in x and y: the
# encoder's other stride phase; twice); mirror_shift (all four views; four times)
tta: none
write_predictions: true
predictions_dir: ${paths.output_dir}/predictions
batch_size: ${data.batch_size}
