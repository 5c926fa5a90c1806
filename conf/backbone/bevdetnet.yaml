# @package _global_
backbone:
  _target_: bevmtl.models.backbone.BEVDetNetBackbone
  in_channels: ${len:${data.channels}}
