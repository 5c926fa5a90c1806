# Jetson AGX Orin (SM 8.7): JetPack 6.0 ships TensorRT 8.6, JetPack 6.1/6.2 TensorRT 10.3.
# Weakly typed builds by default; strongly_typed: true builds each engine from the ONNX of its
# precision with --stronglyTyped on TensorRT 10. TensorRT 11 (JetPack 7) is always strongly
# typed and has no precision flags: build_engine.sh then uses the FP16 and INT8 ONNX files.
_target_: bevmtl.export.target.ExportTarget
name: jetson_orin
description: Jetson AGX Orin, JetPack 6 (TensorRT 8.6 / 10.x)
jetpack: "6"
tensorrt: ["8.6", "10.3"]
precisions: [fp32, fp16, int8]
engine: true
dla_core: null
strongly_typed: false
workspace_mb: 1024
