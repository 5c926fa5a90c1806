_target_: pytorch_lightning.Trainer
default_root_dir: ${paths.output_dir}
accelerator: cpu
devices: 1
precision: 32-true
max_epochs: 10
max_steps: -1          # > 0 stops after that many optimizer steps (then set max_epochs: -1)
log_every_n_steps: 5
deterministic: ${deterministic}
num_sanity_val_steps: 0
enable_progress_bar: true
fast_dev_run: false
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
check_val_every_n_epoch: 1
# validate every N training batches (int; counted across epochs when
# check_val_every_n_epoch is null) or a fraction of an epoch (float); null = once per epoch
val_check_interval: null
accumulate_grad_batches: 1
gradient_clip_val: null
