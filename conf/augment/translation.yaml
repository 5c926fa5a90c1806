# @package data
# The whole window shifted by one Gaussian vector (bevmtl.data.augment.RandomTranslation):
# by default up or down only (std 0.15 m in z), as a sensor mounted at another height or a road
# rising or falling under the car would put it; motion between the scans is unchanged.
#   bevmtl-train experiment=quickstart augment=translation
#   bevmtl-train augment=translation 'data.augment.transforms.translation.std=[0.2,0.2,0.15]'
augment:
  _target_: bevmtl.data.augment.Compose
  seed: ${seed}
  transforms:
    translation:
      _target_: bevmtl.data.augment.RandomTranslation
      std: [0.0, 0.0, 0.15]
      p: 1.0
