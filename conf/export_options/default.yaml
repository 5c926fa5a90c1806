# How to export (bevmtl.export.pipeline.ExportOptions): the one copy of the export settings.
# bevmtl-export reads it as `options` (conf/export.yaml: options.calibration_windows=128), the
# export callback as `callbacks.export.options` (conf/callbacks/export.yaml).
_target_: bevmtl.export.pipeline.ExportOptions
opset: 17                 # TensorRT 8.5/8.6 parse up to opset 17
ir_version: 8             # onnx IR of opset 17; older parsers reject newer IR versions
exporter: torchscript     # or dynamo (needs the onnxscript package)
parity_split: null        # null: data.val_split
parity_windows: 8
parity_atol: 1.0e-4       # max abs logit difference onnxruntime vs PyTorch; null: report only
calibration_split: null   # null: data.train_split
calibration_windows: 64
calibrate_method: null    # minmax, entropy, percentile; null: percentile for the TensorRT int8
                          # file (which quantizes convolutions, pooling, concatenations only),
                          # minmax for int8_cpu
keep_float: [first, output]
per_channel: true
evaluate: true
eval_split: null          # null: data.val_split
eval_windows: null        # null: every window of the split
latency_repeat: 20
threads: 2
build_engines: true       # where TensorRT and a CUDA GPU are present
