# @package _global_
# No shared backbone: the LiMoSeg motion task has its own per-frame encoders.
backbone: null
