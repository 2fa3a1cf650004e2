# Stage 2 of the demo detector (docs/model_card_detector.md): the recipe of configs/demo_detector.yaml
# continued from stage 1's best checkpoint (`eprogdr train-detector --init`), at half the learning rate
# and for twice the steps, because stage 1's validation recall was still rising at its last step.
base: demo_detector.yaml
optim: {lr: 0.0005, warmup_steps: 20}
max_steps: 960
val_every: 160
time_limit_min: 60
