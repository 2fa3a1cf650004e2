"""Shipped checkpoints (package data): ``demo_estimator.pt`` — see ``docs/model_card_estimator.md``."""
