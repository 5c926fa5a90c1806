# Weighted cross-entropy plus Lovász-softmax (as LMNet trains).
defaults:
  - wce
  - _self_
lovasz:
  _target_: bevmtl.losses.LovaszSoftmax
  ignore_index: 255
