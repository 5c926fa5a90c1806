# @package data.grid
# A grid for a CPU (experiment=quickstart, bevdetnet, multitask, ablation_*): x 0..25.6 m
# forward, y -9.6..9.6 m, heights as the paper, 0.2 m cells: 128 x 96 (H x W), 12x fewer cells
# than grid=paper.
_target_: bevmtl.geometry.BEVGrid
x_range: [0.0, 25.6]
y_range: [-9.6, 9.6]
z_range: [-2.73, 1.27]
resolution: 0.2
