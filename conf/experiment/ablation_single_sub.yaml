# @package _global_
# Table 2 row: single encoder, residual by subtraction.
defaults:
  - ablation
  - _self_

label: single encoder + subtraction
tasks:
  motion:
    head:
      single_encoder: true
      residual: sub
