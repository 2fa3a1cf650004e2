# The demo detector (docs/model_card_detector.md): the six built-in objects, trained from scratch in
# about half an hour on one thread of a 2-core CPU shared with other work. CenterNet's losses and
# decoding; a small RegNet backbone at stride 8, a 320x240 input, bfloat16 autocast with channels_last
# (AMX), AdamW with a flat-then-cosine schedule.
network: {backbone: regnetx_002, output_stride: 8, neck_channels: 64, head_channels: 64}
data: {input_width: 320, input_height: 240, min_visib_fract: 0.1}
optim: {lr: 0.002, weight_decay: 0.0001, warmup_steps: 50, anneal_point: 0.5}
precision: bfloat16
channels_last: true
batch_size: 16
max_steps: 1400
val_every: 200
checkpoint_every: 50
log_every: 10
val_scenes: 2
val_max_images: 50
num_workers: 1
threads: 1
time_limit_min: 33
