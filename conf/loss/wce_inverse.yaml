# LMNet's weighting, w_c = 1 / (f_c + 0.001).
defaults:
  - wce
  - _self_
ce:
  weighting: inverse
