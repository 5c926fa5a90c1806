# Several datasets in one training (bevmtl.data.mixed.MixedDataModule): the synthetic default
# (motion labels and boxes) and a KITTI object dataset (boxes only), half of the training
# samples from each. Every task scores only the samples with its labels.
#   bevmtl-train experiment=multitask data=mixed data.sources.kitti_object.root=/data/kitti
defaults:
  - synthetic@sources.synthetic
  - kitti_object@sources.kitti_object
  - _self_

_target_: bevmtl.data.mixed.MixedDataModule
# grid: data.grid, set by the grid group (conf/grid: paper, small); every source takes it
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
seed: ${oc.select:seed,0}   # bevmtl-eval and bevmtl-export have no top-level seed
# given to the sources when set (presets set them): see MixedDataModule
augment: null
min_moving_points: null
cache: null
