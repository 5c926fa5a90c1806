# bevmtl-export: turn a checkpoint into what a deployment target needs (ONNX + parity report,
# FP16 and INT8 QDQ variants, TensorRT engines where TensorRT runs, build_engine.sh for a Jetson,
# manifest.json, every variant scored on the validation split). The data config is composed as
# for training (pass the same data overrides); grid, channels and T must match the checkpoint's.
#   bevmtl-export ckpt_path=outputs/train/<run>/checkpoints/best-epoch011.ckpt export=jetson_orin
defaults:
  - paths: default
  - data: synthetic
  - export: jetson_xavier
  - hydra: default
  - _self_

task_name: export
ckpt_path: ???
# extra _target_ names the checkpoint's stored model config may build, beyond bevmtl's own
# layers and installed plugins' declared ones (bevmtl.checkpoint): only for files you trust
trusted_targets: []
out_dir: ${paths.output_dir}

options:
  _target_: bevmtl.export.pipeline.ExportOptions
  opset: 17                 # TensorRT 8.5/8.6 parse up to opset 17
  ir_version: 8             # onnx IR of opset 17; older parsers reject newer IR versions
  exporter: torchscript     # or dynamo (needs the onnxscript package)
  parity_split: null        # null: data.val_split
  parity_windows: 8
  parity_atol: 1.0e-4       # max abs logit difference onnxruntime vs PyTorch; null: report only
  calibration_split: null   # null: data.train_split
  calibration_windows: 64
  calibrate_method: minmax  # minmax, entropy, percentile
  keep_float: [first, output]
  per_channel: true
  evaluate: true
  eval_split: null          # null: data.val_split
  eval_windows: null        # null: every window of the split
  latency_repeat: 20
  threads: 2
  build_engines: true       # where TensorRT and a CUDA GPU are present
