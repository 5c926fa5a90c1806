# @package tasks.detection
# BEVDetNet keypoint detection on the shared backbone's stride-1 features (needs a backbone:
# backbone=bevdetnet, set by experiment=bevdetnet / multitask). The task asks the data module
# for boxes of these classes (Task.data_request).
_target_: bevmtl.tasks.KeypointDetectionTask
# a factory (_partial_): the task gives it the backbone's stride-1 width and len(classes)
head:
  _target_: bevmtl.heads.KeypointHead
  _partial_: true
  hidden_channels: 64
  num_yaw_bins: 8
  prior_prob: 0.01
grid: ${data.grid}
classes: [car, pedestrian, cyclist]
loss_weights: null
min_radius: 1
gaussian_overlap: 0.1
top_k: 50
score_threshold: 0.1   # a decode option: +decode.detection.score_threshold=0.3 at eval/export
nms_kernel: 3
feature_key: out
center_thresholds: [0.5, 1.0, 2.0, 4.0]
iou_classes: [car]
iou_thresholds: [0.5, 0.7]
metrics_on_train: false
