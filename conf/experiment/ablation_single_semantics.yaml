# @package _global_
# Table 2 row: single encoder with semantics: three semantic class masks (vehicle, person,
# two-wheeler; moving and static ids together) from the labels as extra input channels of
# every frame, residual by multiplication. The masks are oracle inputs (bevmtl.data.bev).
defaults:
  - ablation
  - _self_

label: single encoder with semantics
data:
  channels: [max_height, max_intensity, log_density, semantic_vehicle, semantic_person,
             semantic_two_wheeler]
tasks:
  motion:
    head:
      single_encoder: true
      residual: mul
