# GDRNPP's published recipe (GPU): convnext_base at 256/64 from timm's ImageNet hub weights (the hub must
# be reachable or the weights cached), head width 256, Ranger with GDRNPP's initialisation, batch 48
# in phase 1 and 72 in phase 2 — the library's defaults, so this file only names the network.
# `eprogdr train --config configs/gdrnpp_gpu.yaml ...`; with several GPUs under torchrun (docs/training.md).
network: {backbone: convnext_base, pretrained: timm, input_res: 256, output_res: 64, head_channels: 256,
          pnp_channels: 128}
