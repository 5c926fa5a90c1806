# Jetson AGX Xavier (SM 7.2): the paper's Table 3 device. Xavier ends at JetPack 5.1.x
# (L4T 35, CUDA 11.4, TensorRT 8.5.2): weakly typed builds, FP16 with --fp16, INT8 from the QDQ
# file with --int8 --fp16. dla_core adds an FP16 engine on that DLA core with GPU fallback
# (--useDLACore=0 --allowGPUFallback); set null for GPU engines only.
_target_: bevmtl.export.target.ExportTarget
name: jetson_xavier
description: Jetson AGX Xavier, JetPack 5.1 (CUDA 11.4, TensorRT 8.5)
jetpack: "5.1"
tensorrt: ["8.5"]
precisions: [fp32, fp16, int8]
engine: true
dla_core: 0
strongly_typed: false
workspace_mb: 1024
