# The synthetic default with few moving objects (experiment=cutpaste_effect): per 24-scan
# sequence one moving car at most, few walking pedestrians and moving cyclists, and a quiet
# stretch of 12 scans in which nothing moves. 20 sequences, 00-15 train, 16-19 validation.
defaults:
  - synthetic
  - _self_

root: ${paths.data_dir}/synthetic_sparse
synthetic:
  num_sequences: 20
  num_frames: 24
  num_moving_cars: 1
  num_pedestrians: 6
  walking_fraction: 0.2
  num_cyclists: 2
  moving_cyclist_fraction: 0.25
  stop_probability: 0.5
  quiet_length: 12
  seed: 1
splits:
  train: ["00", "01", "02", "03", "04", "05", "06", "07", "08", "09", "10", "11", "12", "13", "14", "15"]
  val: ["16", "17", "18", "19"]
  test: ["16", "17", "18", "19"]
