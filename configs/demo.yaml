# The demo model (docs/model_card_estimator.md): the six built-in objects, trained from scratch on a
# 2-core CPU. GDRNPP/EPRO-GDR's published settings except where a CPU forces smaller numbers: a small
# backbone and 128/32 crops instead of convnext_base at 256/64, batch 32 instead of 48/72, short
# warm-ups for a few thousand steps instead of 40 epochs.
network: {backbone: convnext_atto, input_res: 128, output_res: 32, head_channels: 128, pnp_channels: 128,
          backbone_kwargs: {ls_init_value: 1.0}}
phase1:
  batch_size: 32
  max_steps: 800
  optim: {warmup_steps: 100}
  val_every: 100
  patience: 4
  checkpoint_every: 50
  log_every: 10
phase2:
  batch_size: 32
  max_steps: 200
  optim: {warmup_steps: 40}
  val_every: 50
  patience: 4
  checkpoint_every: 25
  log_every: 5
val_scenes: 3
val_max_rois: 192
num_workers: 1
threads: 1
num_model_points: 1000
