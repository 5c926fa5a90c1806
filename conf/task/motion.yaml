# @package tasks.motion
# LiMoSeg motion segmentation. Losses: loss@tasks.motion.losses=wce_lovasz (see conf/loss/).
defaults:
  - /loss@losses: wce
  - _self_

_target_: bevmtl.tasks.MotionSegTask
head:
  _target_: bevmtl.heads.MotionSegHead
  in_channels: ${len:${data.channels}}
  num_frames: ${data.num_frames}
  encoder_widths: [8, 16, 32]
  joint_widths: [24, 48, 96, 128]
  decoder_widths: null
  num_classes: 2
  shared_encoders: false
  residual: mul
  single_encoder: false
  joint_features: true
  # with a shared backbone, its enc1..enc3 are the current frame's encoder (widths from it)
  current_channels: ${take:${oc.select:backbone.widths,null},3}
  prior_prob: 0.02
loss_weights: null
use_backbone_encoder: ${not_null:${backbone}}
metrics_on_train: true
