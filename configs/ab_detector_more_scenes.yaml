# A/B for the demo detector (docs/model_card_detector.md, "Tried: a third stage on more scenes"; not
# shipped): the shipped stage-2 weights (`--init`) trained on 40 more training scenes (DATA100: the 60 of
# DATA and 40 more of the same seed), at half stage 2's learning rate, for the 15 minutes of training
# that the 150-minute budget of both demo models had left.
base: demo_detector.yaml
optim: {lr: 0.00025, warmup_steps: 20}
max_steps: 480
val_every: 120
time_limit_min: 15
