# @package _global_
# Table 2 row: single encoder (frames and residuals stacked as channels), residual by
# channel-wise multiplication.
defaults:
  - ablation
  - _self_

label: single encoder + multiplication
tasks:
  motion:
    head:
      single_encoder: true
      residual: mul
