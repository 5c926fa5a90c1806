# @package _global_
# BEVDetNet's shared backbone on the current frame: enc1..enc5 at strides 2..32 and a stride-1
# map "out" (last decoder width, by default stem_channels).
backbone:
  _target_: bevmtl.models.backbone.BEVDetNetBackbone
  in_channels: ${len:${data.channels}}
  widths: [32, 64, 128, 128, 256]
  decoder_widths: null
  stem_channels: 16
