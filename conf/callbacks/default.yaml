# The best checkpoint by the optimised metric, and last.ckpt after every epoch (for resuming).
model_checkpoint:
  _target_: pytorch_lightning.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: best-epoch{epoch:03d}
  auto_insert_metric_name: false
  monitor: ${optimized_metric}
  mode: max
  save_top_k: 1
last_checkpoint:
  _target_: pytorch_lightning.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: last
  monitor: null
  save_top_k: 1
  enable_version_counter: false
progress_bar:
  _target_: pytorch_lightning.callbacks.TQDMProgressBar
  refresh_rate: 10
lr_monitor:
  _target_: pytorch_lightning.callbacks.LearningRateMonitor
  logging_interval: epoch
bev_images:
  _target_: bevmtl.callbacks.BEVImageLogger
  num_windows: 4
  every_n_epochs: 1
