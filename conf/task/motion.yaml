# @package tasks.motion
# LiMoSeg motion segmentation. Losses: loss@tasks.motion.losses=wce_lovasz (see conf/loss/).
defaults:
  - /loss@losses: wce
  - _self_

_target_: bevmtl.tasks.MotionSegTask
# a factory (_partial_): with a shared backbone the task gives it the backbone's enc1..enc3 widths
head:
  _target_: bevmtl.heads.MotionSegHead
  _partial_: true
  in_channels: ${len:${data.channels}}
  num_frames: ${data.num_frames}
  encoder_widths: [8, 16, 32]
  joint_widths: [24, 48, 96, 128]
  decoder_widths: null
  num_classes: 2
  shared_encoders: false
  residual: mul
  single_encoder: false
  joint_features: true
  prior_prob: 0.02
  # CPU-speed variants (experiment=limoseg_fast); each changes the function, defaults = paper
  stem: pool          # strided: the per-frame encoders' first block at stride 2
  upsample: conv      # shuffle: decode to stride 2, pixel-shuffle the logits to full size
  kernel_size: 5      # 3: every DownBlock's first convolution 3x3
  # true: every DownBlock pools anti-aliased (a max at stride 1, a binomial blur at stride 2)
  # instead of the paper's 2x2 max-pool, so a scene moved by one cell looks more nearly the same
  # (main job, 2 seeds: better on the synthetic validation, worse on real scans; README)
  antialias: false
loss_weights: null
# auto: the backbone's enc1..enc3 are the current frame's encoder when there is a backbone
use_backbone_encoder: auto
metrics_on_train: true
# operating point: moving where the softmax moving probability exceeds it (0.5: argmax); a decode
# option, changeable after training (bevmtl-eval / bevmtl-export +decode.motion.threshold=0.8,
# bevmtl-infer --decode motion.threshold=0.8)
threshold: 0.5
# hysteresis: a connected region of cells above threshold is moving only where one of its cells
# exceeds seed_threshold (0: off, plain thresholding). 0.9 was chosen on the synthetic validation
# (main job, seeds 0 / 1: 0.699 / 0.709 against 0.688 / 0.713 plain); on real scans it drops the
# regions the network is nowhere sure of, most false positives (README: "Hysteresis")
seed_threshold: 0.9
# back-projection to the points: a point of a moving cell is moving only where it lies more than
# ground_clearance metres above the lowest point of frame t in the ground_window x ground_window
# cells about its cell, so the road under and beside a walker stays static (0: every point takes
# its cell's decision, as in checkpoints made before 2026-12-24). Decode options; BEV cells and
# bev_iou do not change. 0.05 m and 15 cells (1.5 m at 0.1 m) were the best of those tried on
# the synthetic validation's point_iou_in_grid (README: "The road under a mover")
ground_clearance: 0.05
ground_window: 15
# outside training, a window whose past frames all repeat frame t (a sequence or stream start)
# is decoded static: it shows no motion. In the network's forward pass, so in an export too.
static_without_past: true
