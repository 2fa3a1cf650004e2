# The A/B arm of the demo estimator's model card: the same recipe as configs/demo.yaml from random
# weights (convnext_atto, the backbone of the earlier demo models, layer scales started at 1), trained
# for the same minutes beside it.
network: {backbone: convnext_atto, head_init: torch, backbone_kwargs: {ls_init_value: 1.0},
          input_res: 128, output_res: 32, head_channels: 128, pnp_channels: 128}
phase1:
  optimizer: adamw
  batch_size: 32
  max_steps: 1800
  optim: {lr: 0.001, warmup_steps: 50, anneal_point: 0.6}
  val_every: 200
  patience: 0
  checkpoint_every: 50
  log_every: 10
phase2:
  optimizer: adamw
  batch_size: 32
  max_steps: 200
  optim: {lr: 0.0002, warmup_steps: 20, anneal_point: 0.5}
  val_every: 50
  patience: 0
  checkpoint_every: 25
  log_every: 5
val_scenes: 3
val_max_rois: 192
num_workers: 1
threads: 1
num_model_points: 1000
channels_last: true
