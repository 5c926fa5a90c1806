# @package _global_
# The CPU-speed LiMoSeg head (opt-in; a different function from the paper's layers, so weights
# do not carry over): no convolution at full resolution (stem=strided, upsample=shuffle) and
# 3x3 instead of 5x5 in the DownBlocks. At the paper's 480 x 320 grid: 2.56 GMAC instead of
# 4.64. The per-layer profile (bevmtl-bench model) shows why: the paper head's 8-channel
# full-resolution convolutions run at half the CPU's dense rate. It sets only the head, so it
# combines with any setup, listed after it:
#   bevmtl-train experiment=[quickstart,limoseg_fast]     # the main job with the fast head
#   bevmtl-train experiment=[limoseg,limoseg_fast] data.root=/path/to/semantickitti
tasks:
  motion:
    head:
      stem: strided
      upsample: shuffle
      kernel_size: 3
