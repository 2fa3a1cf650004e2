"""Training EPRO-GDR: configuration, losses, schedule, checkpoints, the (distributed) training loop."""
