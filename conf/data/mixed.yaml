# Several datasets in one training (bevmtl.data.mixed.MixedDataModule): the synthetic default
# (motion labels and boxes) and a KITTI object dataset (boxes only), half of the training
# samples from each. Every task scores only the samples with its labels.
#   bevmtl-train experiment=multitask data=mixed data.sources.kitti_object.root=/data/kitti
defaults:
  - synthetic@sources.synthetic
  - kitti_object@sources.kitti_object
  - _self_

_target_: bevmtl.data.mixed.MixedDataModule
grid:
  _target_: bevmtl.geometry.BEVGrid
  x_range: [0.0, 48.0]
  y_range: [-16.0, 16.0]
  z_range: [-2.73, 1.27]
  resolution: 0.1
channels: [max_height, max_intensity, log_density]
num_frames: 3
sources:
  synthetic:
    grid: ${data.grid}
    channels: ${data.channels}
    num_frames: ${data.num_frames}
  kitti_object:
    grid: ${data.grid}
    channels: ${data.channels}
    num_frames: ${data.num_frames}
ratios:
  synthetic: 0.5
  kitti_object: 0.5
epoch_size: null
batch_size: 4
num_workers: 0
pin_memory: false
seed: ${seed}
# given to the sources when set (presets set them): see MixedDataModule
augment: null
min_moving_points: null
cache: null
