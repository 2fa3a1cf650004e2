# A/B against configs/demo.yaml (docs/model_card_estimator.md): 192² crops (48² dense maps, a 6 x 6
# stride-32 feature map) instead of 128² (32², 4 x 4), everything else the demo recipe, the same 1 800
# steps. About 2.3x the cost of a 128² step on this CPU (9 against about 20 images/s, one thread).
base: demo.yaml
network: {input_res: 192, output_res: 48}
