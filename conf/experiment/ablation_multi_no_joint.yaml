# @package _global_
# Table 2 row: an encoder per frame with multiplication residuals, fused by concatenation only
# (no channel-wise products of the frames' features).
defaults:
  - ablation
  - _self_

label: multiple encoders + multiplication, no joint features
tasks:
  motion:
    head:
      single_encoder: false
      residual: mul
      joint_features: false
