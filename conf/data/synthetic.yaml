# The built-in synthetic default: generated on first use (bevmtl.data.synth) in the
# SemanticKITTI layout, 20 sequences of 24 scans (~1.2 GB): 00-15 train, 16-19 validation.
_target_: bevmtl.data.datamodule.BEVDataModule
root: ${paths.data_dir}/synthetic
synthetic:
  num_sequences: 20
  num_frames: 24
  quiet_length: 8
  seed: 0
splits:
  train: ["00", "01", "02", "03", "04", "05", "06", "07", "08", "09", "10", "11", "12", "13", "14", "15"]
  val: ["16", "17", "18", "19"]
  test: ["16", "17", "18", "19"]
train_split: train
val_split: val
test_split: test
num_frames: 3
grid:
  _target_: bevmtl.geometry.BEVGrid
  x_range: [0.0, 48.0]
  y_range: [-16.0, 16.0]
  z_range: [-2.73, 1.27]
  resolution: 0.1
stride: 32
channels: [max_height, max_intensity, log_density]
label_rule: any
learning_map: null
min_moving_points: 20
poses_file: poses.txt
batch_size: 4
num_workers: 0
pin_memory: false
cache: false
cache_dir: null
class_frequencies: null
# set by the augment group (conf/augment); applied to these stages' datasets
augment: null
augment_splits: [train]
# the frame filter counts moving points after augmentation (false: on the raw labels, before)
filter_after_augment: true
# detection labels: the classes of the detection task when it is selected (else none), from
# the boxes files (synthetic), else fitted to instances (SemanticKITTI); objects with fewer
# points in frame t are left out
box_classes: ${oc.select:tasks.detection.classes,null}
box_source: auto
min_box_points: 5
