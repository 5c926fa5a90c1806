# The default callbacks plus the export hook: at the end of fit, rank 0 exports the best
# checkpoint to <output_dir>/export (bevmtl-train callbacks=export). Pick the target with
# export@callbacks.export.target=jetson_orin; the options are bevmtl-export's
# (conf/export_options/default.yaml): callbacks.export.options.calibration_windows=128.
defaults:
  - default
  - /export@export.target: jetson_xavier
  - /export_options@export.options: default
  - _self_

export:
  _target_: bevmtl.export.callback.ExportCallback
  out_dir: ${paths.output_dir}/export
