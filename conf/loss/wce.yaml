# Weighted cross-entropy, w_c = 1 / ln(f_c + 1.02) from the training split's BEV frequencies.
ce:
  _target_: bevmtl.losses.WeightedCrossEntropy
  weighting: log
  eps: null
  class_weights: null
  ignore_index: 255
