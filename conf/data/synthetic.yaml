# The built-in synthetic default: generated on first use (bevmtl.data.synth) in the
# SemanticKITTI layout, 40 sequences of 24 scans (~2.3 GB): 16-19 validation (as they were when
# the default had 20 sequences), the other 36 train. 40 short sequences are 40 streets and 40 ego
# cars: more of what differs from street to street than 20 sequences seen twice as often.
_target_: bevmtl.data.datamodule.BEVDataModule
root: ${paths.data_dir}/synthetic
synthetic:
  num_sequences: 40
  num_frames: 24
  quiet_length: 8
  seed: 0
splits:
  train: ["00", "01", "02", "03", "04", "05", "06", "07", "08", "09", "10", "11", "12", "13", "14", "15",
          "20", "21", "22", "23", "24", "25", "26", "27", "28", "29",
          "30", "31", "32", "33", "34", "35", "36", "37", "38", "39"]
  val: ["16", "17", "18", "19"]
  test: ["16", "17", "18", "19"]
train_split: train
val_split: val
test_split: test
num_frames: 3
# grid: data.grid, set by the grid group (conf/grid: paper, small)
stride: 32
channels: [max_height, max_intensity, log_density]
label_rule: any
learning_map: null
min_moving_points: 20
poses_file: poses.txt
batch_size: 4
num_workers: 0
# the training order and augmentation draws are functions of (seed, epoch, sample)
seed: ${oc.select:seed,0}
pin_memory: false
cache: false
cache_dir: null
class_frequencies: null
# set by the augment group (conf/augment); applied to these stages' datasets
augment: null
augment_splits: [train]
# the frame filter counts moving points after augmentation (false: on the raw labels, before)
filter_after_augment: true
# stages whose windows with no real past scan (a sequence's first: its past slots repeat scan t)
# have their moving labels ignored (255): nothing in such a window shows motion, and a motion
# task decodes it static (tasks.motion.static_without_past). 1 window in 24 of the synthetic
# default; the composite (data=real_composite) likewise ignores movers in its warm-up scans.
# Add train to ignore them in training too (measured: no better, README "Training").
unseen_motion_splits: [val, test]
# detection labels: boxes of the classes a task asks for (Task.data_request; box_classes adds
# classes by hand), from the boxes files (synthetic), else fitted to instances
# (SemanticKITTI); objects with fewer points in frame t are left out
box_classes: null
box_source: auto
min_box_points: 5
