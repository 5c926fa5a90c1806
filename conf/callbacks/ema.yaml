# An exponential moving average of the weights (bevmtl.callbacks.WeightEMA): from epoch
# start_epoch on, validation, every checkpoint and the model at the end of fit are the
# average. Select it beside the others: bevmtl-train 'callbacks=[default,ema]' (or
# '[export,ema]'); opt-in, the main job does not (README). decay 0.995 spans about 200
# optimizer steps, about one epoch of the main job; start_epoch 1 keeps the first epoch's
# fast-moving weights out of it. Needs pytorch-lightning >= 2.6.
weight_ema:
  _target_: bevmtl.callbacks.WeightEMA
  decay: 0.995
  start_epoch: 1
  update_every_n_steps: 1
