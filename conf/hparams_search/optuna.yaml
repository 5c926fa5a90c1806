# @package _global_
# Hyperparameter search with the Optuna sweeper (pip install "bevmtl[optuna]"): bevmtl-train
# returns the best validation value of optimized_metric, which Optuna maximises.
#   bevmtl-train hparams_search=optuna experiment=quickstart hydra.sweeper.n_trials=20
# Studies live in memory; set hydra.sweeper.storage=sqlite:///optuna.db to resume one.
defaults:
  - override /hydra/sweeper: optuna

optimized_metric: val/motion/bev_iou

hydra:
  mode: MULTIRUN
  sweeper:
    storage: null
    study_name: bevmtl
    n_jobs: 1
    direction: maximize
    n_trials: 20
    sampler:
      _target_: optuna.samplers.TPESampler
      seed: ${seed}
      n_startup_trials: 5
    params:
      optimizer.lr: interval(0.0001, 0.01)
      optimizer.weight_decay: interval(0.00001, 0.01)
      data.batch_size: choice(2, 4, 8)
      tasks.motion.head.residual: choice(mul, sub)
