# The default callbacks plus the export hook: at the end of fit, rank 0 exports the best
# checkpoint to <output_dir>/export (bevmtl-train callbacks=export). Pick the target with
# export@callbacks.export.target=jetson_orin; options mirror conf/export.yaml.
defaults:
  - default
  - /export@export.target: jetson_xavier
  - _self_

export:
  _target_: bevmtl.export.callback.ExportCallback
  out_dir: ${paths.output_dir}/export
  options:
    _target_: bevmtl.export.pipeline.ExportOptions
    opset: 17
    ir_version: 8
    exporter: torchscript
    parity_split: null
    parity_windows: 8
    parity_atol: 1.0e-4
    calibration_split: null
    calibration_windows: 64
    calibrate_method: minmax
    keep_float: [first, output]
    per_channel: true
    evaluate: true
    eval_split: null
    eval_windows: null
    latency_repeat: 20
    threads: 2
    build_engines: true
