"""Shipped checkpoints (package data): ``demo_estimator.pt`` — see ``docs/model_card_estimator.md``;
``demo_detector.pt`` — see ``docs/model_card_detector.md``."""
