# @package _global_
# Table 2 row: LiMoSeg, an encoder per frame, multiplication residuals and joint features
# (concatenation plus channel-wise products at every stage).
defaults:
  - ablation
  - _self_

label: multiple encoders with joint features (LiMoSeg)
tasks:
  motion:
    head:
      single_encoder: false
      residual: mul
      joint_features: true
