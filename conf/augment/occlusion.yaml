# @package data
# Past occlusion (bevmtl.data.augment.PastOcclusion): with probability p, up to max_occluders
# unseen slabs hide static structure from the past scans only, as the view of a car driving
# past changes, so that cells only scan t occupies are not evidence of motion on their own.
# Scan t, every label and every moving point stay as they are. Opt-in: with the main job it
# raised the false positives on real scans, seeds 0 and 1 (README, Augmentations).
#   bevmtl-train experiment=quickstart augment=occlusion data.augment.transforms.occlusion.p=0.3
augment:
  _target_: bevmtl.data.augment.Compose
  seed: ${seed}
  transforms:
    occlusion:
      _target_: bevmtl.data.augment.PastOcclusion
      p: 0.5
      max_occluders: 3
      width: [0.5, 3.0]       # metres
      height: [0.5, 2.5]      # top above the ground [m]
      fraction: [0.3, 0.8]    # where on the ray from the oldest sensor to the hidden point
      sensor_height: 1.73     # metres above the ground (HDL-64E on KITTI)
      ground_ids: [40, 44, 48, 49, 60, 72]
      x_range: ${data.grid.x_range}   # the hidden point lies inside the BEV grid
      y_range: ${data.grid.y_range}
