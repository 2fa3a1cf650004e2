# A/B against configs/demo.yaml (docs/model_card_estimator.md): the pretrained backbone fine-tuned at a
# tenth of the head's learning rate, everything else the demo recipe.
base: demo.yaml
phase1:
  optim: {backbone_lr_scale: 0.1}
