# A/B against configs/demo.yaml (docs/model_card_estimator.md) at equal training time: 192² crops (48²
# dense maps, a 6 x 6 stride-32 feature map) instead of 128² (32², 4 x 4), everything else the demo
# recipe. A 192² step costs about 1.9x a 128² one on this CPU (12.3 against 23.3 images/s, one thread),
# so the 41 minutes the demo recipe's 1 800 steps take buy about 950 steps here, with the whole schedule
# (warm-up, flat, cosine from 60 %) fitted to them. Run at a later stop it cost 2.3–2.5x (8.0–8.5
# against 20.0 images/s): its 950 steps took 1.3x the minutes, and ended level (the model card).
base: demo.yaml
network: {input_res: 192, output_res: 48}
phase1: {max_steps: 950}
