# A/B against configs/demo.yaml (docs/model_card_estimator.md): the backbone's BatchNorm layers keep the
# ImageNet statistics and affine parameters (frozen), everything else the demo recipe.
base: demo.yaml
network: {batch_norm: frozen}
