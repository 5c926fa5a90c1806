# @package data
# Synthetic motion by cut-and-paste of static cars (LiMoSeg §3.2), bevmtl.data.augment.
# Applied to windows without moving points: copies of static cars move along x over the
# num_frames most recent scans and are labelled moving-car (252); the originals stay.
#   bevmtl-train augment=cutpaste data.augment.transforms.cutpaste.num_frames=3
augment:
  _target_: bevmtl.data.augment.Compose
  seed: ${seed}
  transforms:
    cutpaste:
      _target_: bevmtl.data.augment.CutPasteMotion
      num_frames: 4
      p: 1.0
      max_objects: 3
      min_points: 30
      offset_x: [-8.0, 8.0]
      offset_y: [-4.0, 4.0]
      speed: [0.3, 1.5]          # metres per frame (3-15 m/s at 10 Hz)
      reverse_prob: 0.0
      car_ids: [10]              # car
      moving_id: 252             # moving-car
      ground_ids: [40, 44, 48, 49, 60, 72]
      keep_original: true
      resolution: 0.2
      margin: 1
      ego_half_size: [2.7, 1.2]
      extent: 80.0
      x_range: ${data.grid.x_range}   # keep the copy in scan t inside the BEV grid
      y_range: ${data.grid.y_range}
      max_tries: 10
