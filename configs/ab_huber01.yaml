# A/B against configs/demo.yaml (docs/model_card_estimator.md): phase 2 trained, validated and shipped
# under EPro-PnP's own Huber threshold (relative_delta 0.1 of the mean weighted residual), everything else
# the demo recipe: the previous demo model's recipe. Its samples came out 1.6-1.7 times broader than its
# Laplace core, because the Huber cost's linear tails make the posterior fall off exponentially far from
# the mode, and no one temperature then calibrated both.
base: demo.yaml
pnp: {relative_delta: 0.1}
