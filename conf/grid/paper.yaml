# @package data.grid
# The paper's BEV grid (LiMoSeg, BEVDetNet): x 0..48 m forward, y -16..16 m, heights -2.73..1.27 m,
# 0.1 m cells: 480 x 320 (H x W). Every data config uses data.grid, which this group sets
# (grid=paper, the default; grid=small); single keys: data.grid.resolution=0.2.
_target_: bevmtl.geometry.BEVGrid
x_range: [0.0, 48.0]
y_range: [-16.0, 16.0]
z_range: [-2.73, 1.27]
resolution: 0.1
