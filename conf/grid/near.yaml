# @package data.grid
# The main job's grid (experiment=quickstart): the same 25.6 m x 19.2 m area in front of the
# car as grid=small (x 0..25.6 m, y -9.6..9.6 m, heights as the paper) at the paper's 0.1 m:
# 256 x 192 (H x W) cells. A walker moves 0.08-0.18 m a scan, 1-2 cells here and less than one
# at 0.2 m: the 0.2 m grid cannot see a pedestrian's displacement over three scans.
_target_: bevmtl.geometry.BEVGrid
x_range: [0.0, 25.6]
y_range: [-9.6, 9.6]
z_range: [-2.73, 1.27]
resolution: 0.1
