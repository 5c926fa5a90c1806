# @package data
# Mirror only (bevmtl.data.augment.RandomFlip): with probability p a window is mirrored about
# the sensor's x axis (y -> -y, yaw -> -yaw), every frame, box and sensor origin alike. It
# teaches the network the symmetry that test-time mirroring (tta=mirror) averages over.
#   bevmtl-train experiment=quickstart augment=flip
augment:
  _target_: bevmtl.data.augment.Compose
  seed: ${seed}
  transforms:
    flip:
      _target_: bevmtl.data.augment.RandomFlip
      p: 0.5
