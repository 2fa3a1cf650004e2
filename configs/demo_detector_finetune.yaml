# Stage 2 of the demo detector (docs/model_card_detector.md): from stage 1's best.pt (--init), a second,
# shorter flat-then-cosine cycle at half the learning rate.
network: {backbone: regnetx_002, output_stride: 8, neck_channels: 64, head_channels: 64}
data: {input_width: 320, input_height: 240, min_visib_fract: 0.1}
optim: {lr: 0.001, weight_decay: 0.0001, warmup_steps: 20, anneal_point: 0.3}
precision: bfloat16
channels_last: true
batch_size: 16
max_steps: 650
val_every: 130
checkpoint_every: 50
log_every: 10
val_scenes: 2
val_max_images: 50
num_workers: 1
threads: 1
time_limit_min: 11.5
