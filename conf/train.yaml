# bevmtl-train: compose a data source, tasks (each with its head and losses), an optimizer,
# a trainer, callbacks and loggers. Presets live in experiment/ (`experiment=limoseg`).
# _self_ comes first, so that the groups and above all experiment/ presets override the keys
# below (task_name, label, module.scheduler_interval, ...).
defaults:
  - _self_
  - paths: default
  - data: synthetic
  - grid: paper          # data.grid (conf/grid: paper 480 x 320, near 256 x 192, small 128 x 96)
  - augment: none
  - backbone: none
  - task: [motion]
  - optimizer: adamw
  - scheduler: cosine
  - trainer: cpu
  - callbacks: default
  - logger: default
  - hydra: default
  - experiment: null
  - hparams_search: null

task_name: train
# a human-readable name of the run (ablation rows set one; bevmtl-report shows it)
label: null
seed: 42
# true makes every op deterministic (Lightning sets torch.use_deterministic_algorithms);
# "warn" on GPU where some kernels have no deterministic version.
deterministic: false
# resume: a checkpoint path (e.g. outputs/train/<run>/checkpoints/last.ckpt); it is read with
# weights_only=True and its weights must fit the configured model
ckpt_path: null
# resuming from a URL (Lightning downloads it) must be asked for
ckpt_allow_url: false
# the metric a sweep optimises and the checkpoint callback monitors
optimized_metric: val/motion/bev_iou
# evaluate the best checkpoint on the test split after fitting
test_after_fit: true

model:
  _target_: bevmtl.models.multitask.MultiTaskModel
  backbone: ${backbone}
  tasks: ${tasks}

module:
  _target_: bevmtl.training.BEVMTLModule
  optimizer: ${optimizer}
  scheduler: ${scheduler}
  scheduler_interval: epoch
  task_weights: {}
