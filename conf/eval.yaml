# bevmtl-eval: score a checkpoint on a split, write official .label predictions and a metrics
# table. The data config is composed as for training (pass the same data overrides); grid,
# channels and T must match the checkpoint's.
defaults:
  - paths: default
  - data: synthetic
  - trainer: cpu
  - hydra: default
  - _self_

task_name: eval
ckpt_path: ???
split: val            # a split of data.splits
write_predictions: true
predictions_dir: ${paths.output_dir}/predictions
batch_size: ${data.batch_size}
