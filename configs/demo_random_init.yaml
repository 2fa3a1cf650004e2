# The A/B arm of the demo estimator's model card: the recipe of configs/demo.yaml (its base: every
# setting not named here) from random weights — convnext_atto, the backbone of the earlier demo models,
# with its layer scales started at 1 — trained for the same minutes beside it.
base: demo.yaml
network: {backbone: convnext_atto, pretrained: null, backbone_kwargs: {ls_init_value: 1.0}}
