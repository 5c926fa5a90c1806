# @package data
# Frozen windows (bevmtl.data.augment.FrozenWindow): with probability p, the past scans of a
# training window become resampled copies of scan t (dropout, range noise, a pose error of a few
# centimetres) and every label static, so that what an object looks like is never evidence of
# motion on its own. Opt-in: with the main job it lowered every figure (README, Augmentations).
#   bevmtl-train experiment=quickstart augment=frozen data.augment.transforms.frozen.p=0.2
augment:
  _target_: bevmtl.data.augment.Compose
  seed: ${seed}
  transforms:
    frozen:
      _target_: bevmtl.data.augment.FrozenWindow
      p: 0.15
      max_dropout: 0.3
      point_noise: 0.01    # metres per axis, per point
      pose_noise: 0.02     # metres per horizontal axis, per copy
