# @package data
# Geometric augmentations, each drawn once per window and applied to every frame, the boxes
# and the sensor origins (bevmtl.data.augment). Switch one off with e.g.
#   data.augment.transforms.rotation=null
augment:
  _target_: bevmtl.data.augment.Compose
  seed: ${seed}
  transforms:
    flip:
      _target_: bevmtl.data.augment.RandomFlip
      p: 0.5
    rotation:
      _target_: bevmtl.data.augment.RandomRotation
      max_angle_deg: 5.0
      p: 1.0
    scaling:
      _target_: bevmtl.data.augment.RandomScaling
      low: 0.95
      high: 1.05
      p: 1.0
    dropout:
      _target_: bevmtl.data.augment.RandomPointDropout
      max_rate: 0.1
      p: 0.5
