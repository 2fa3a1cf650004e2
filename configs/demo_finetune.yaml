# Stage 2 of the demo model (docs/model_card_estimator.md): phase 1 again from stage 1's last.pt
# (--init), a second flat-then-cosine cycle run to its end (no early stopping: a 192-RoI validation is
# too noisy to stop on), then phase 2 from it. bfloat16 autocast with channels_last (AMX on this CPU:
# 1.5x the float32 speed of a training step).
network: {backbone: convnext_atto, input_res: 128, output_res: 32, head_channels: 128, pnp_channels: 128,
          backbone_kwargs: {ls_init_value: 1.0}}
phase1:
  batch_size: 32
  max_steps: 1300
  optim: {warmup_steps: 20, anneal_point: 0.5}
  val_every: 100
  patience: 0
  checkpoint_every: 50
  log_every: 10
phase2:
  batch_size: 32
  max_steps: 300
  optim: {warmup_steps: 20}
  val_every: 50
  patience: 0
  checkpoint_every: 25
  log_every: 5
val_scenes: 3
val_max_rois: 192
num_workers: 1
threads: 1
num_model_points: 1000
precision: bfloat16
channels_last: true
