# A few-step smoke configuration (the tests use it): the smallest network the code accepts.
network: {backbone: resnet18, input_res: 64, output_res: 16, head_channels: 32, pnp_channels: 32}
phase1: {batch_size: 4, max_steps: 4, val_every: 2, checkpoint_every: 2, log_every: 1}
phase2: {batch_size: 4, max_steps: 4, val_every: 2, checkpoint_every: 2, log_every: 1,
         optim: {warmup_steps: 2}}
val_scenes: 1
val_max_rois: 8
num_workers: 0
num_model_points: 200
