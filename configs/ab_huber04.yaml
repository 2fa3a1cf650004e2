# A/B against configs/demo.yaml (docs/model_card_estimator.md): phase 2 trained, validated and shipped
# under a Huber threshold four times EPro-PnP's (relative_delta 0.4 of the mean weighted residual
# instead of 0.1), everything else the demo recipe. A probe of the calibration lever the model card
# names: the shipped model's samples are broader than its errors because the Huber cost's linear tails
# make the posterior fall off exponentially far from the mode.
base: demo.yaml
pnp: {relative_delta: 0.4}
