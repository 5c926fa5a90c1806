# bevmtl-export: turn a checkpoint into what a deployment target needs (ONNX + parity report,
# FP16 and INT8 QDQ variants, TensorRT engines where TensorRT runs, build_engine.sh for a Jetson,
# manifest.json, every variant scored on the validation split). The data config is composed as
# for training (data=..., data.root=...); the grid, channels, T and label rule are the checkpoint's.
#   bevmtl-export ckpt_path=outputs/train/<run>/checkpoints/best-epoch011.ckpt export=jetson_orin
defaults:
  - paths: default
  - data: synthetic
  - grid: paper          # data.grid (conf/grid: paper 480 x 320, near 256 x 192, small 128 x 96)
  - export: jetson_xavier
  - export_options@options: default   # conf/export_options: options.<key>=...
  - hydra: default
  - _self_

task_name: export
ckpt_path: ???
# extra _target_ names the checkpoint's stored model config may build, beyond bevmtl's own
# layers and installed plugins' declared ones (bevmtl.checkpoint): only for files you trust
trusted_targets: []
out_dir: ${paths.output_dir}
# operating point the manifest records and deployment applies: task -> decode option -> value
# (Task.decode_options, see conf/task/), e.g. +decode.<task>.threshold=0.8
decode: {}
# test-time augmentation built into the graph (the manifest records it): none, mirror (the
# window and its mirror image, y -> -y, averaged inside the graph: twice the network's time),
# shift (and the window moved by one cell in x and y: twice) or mirror_shift (four views)
tta: none
