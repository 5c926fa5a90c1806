# The KITTI 3D object-detection layout as published: data.root=/path/to/kitti (the folder
# holding training/velodyne, training/label_2, training/calib). Boxes only, no motion labels;
# each frame is a window of one scan repeated T times. Validation: every 10th training frame,
# or split_files={train: .../ImageSets/train.txt, val: .../ImageSets/val.txt}.
# bevmtl.data.mixed.KITTIObjectDataModule; other arguments as data/synthetic (BEVDataModule).
_target_: bevmtl.data.mixed.KITTIObjectDataModule
root: ???
val_fraction: 0.1
split_files: null
num_frames: 3
# grid: data.grid, set by the grid group (conf/grid: paper, small)
stride: 32
channels: [max_height, max_intensity, log_density]
batch_size: 4
num_workers: 0
seed: ${oc.select:seed,0}
pin_memory: false
cache: false
cache_dir: null
augment: null
augment_splits: [train]
box_classes: null
box_source: files
min_box_points: 5
