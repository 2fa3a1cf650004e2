# A few-step smoke configuration of the detector (the tests use it): a small input and narrow heads.
network: {backbone: regnetx_002, output_stride: 8, neck_channels: 32, head_channels: 32}
data: {input_width: 128, input_height: 96}
optim: {warmup_steps: 2}
batch_size: 4
max_steps: 4
val_every: 2
checkpoint_every: 2
log_every: 1
val_scenes: 1
val_max_images: 3
num_workers: 0
