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
# outside training, a window whose past frames all repeat frame t (a sequence or stream start)
# is decoded static: it shows no motion. In the network's forward pass, so in an export too.
static_without_past: true
