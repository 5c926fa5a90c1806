# onnxruntime on a CPU: no TensorRT engine and no build script. int8_cpu is the INT8 file with
# uint8 activations that onnxruntime's CPU kernels run fastest; int8 (the symmetric QDQ file
# TensorRT takes) is exported too, to compare.
_target_: bevmtl.export.target.ExportTarget
name: cpu
description: onnxruntime CPU execution provider
jetpack: null
tensorrt: []
precisions: [fp32, int8, int8_cpu]
engine: false
dla_core: null
strongly_typed: false
workspace_mb: 1024
